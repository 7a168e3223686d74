"""The training scripts end to end on tiny synthetic light fields: resume, checkpoints, metrics, figures,
the NaN guard, both SOD representations and a two-process torchrun (gloo) run."""

from __future__ import annotations

import copy
import hashlib
import json
import os
import socket
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch
import train_lfx_dutlf
import train_lfx_urbanlf
from lfx import engine
from lfx.engine import NonFiniteLossError, build_optimizer, warmup_poly

from fopasm import FoPASM

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
# 6 training samples at batch 2: 3 steps per epoch, so a 2-step run stops mid-epoch.
TINY = ["--size", "32", "32", "--num-samples", "6", "--batch-size", "2", "--epochs", "2", "--num-figures", "1"]


@pytest.fixture(scope="module")
def cache(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("data")


def seg(out: Path, cache: Path, *extra: str) -> dict:
    return train_lfx_urbanlf.main([*TINY, "--out", str(out), "--data-cache", str(cache), *extra])


def digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_resume_continues_exactly_like_an_uninterrupted_run(tmp_path, cache):
    seg(tmp_path / "full", cache, "--max-steps", "4")
    seg(tmp_path / "split", cache, "--max-steps", "2")
    first = torch.load(tmp_path / "split" / "last.pt", weights_only=True)
    assert (first["step"], first["epoch"], first["epoch_step"]) == (2, 0, 2)
    seg(tmp_path / "split", cache, "--max-steps", "4", "--resume")

    full = torch.load(tmp_path / "full" / "last.pt", weights_only=True)
    resumed = torch.load(tmp_path / "split" / "last.pt", weights_only=True)
    assert (resumed["step"], resumed["epoch"], resumed["epoch_step"]) == (4, 1, 1)
    assert resumed["scheduler"]["last_epoch"] == 4
    for name, value in full["model"].items():  # bitwise on CPU: same data order, dropout and flips
        assert torch.equal(value, resumed["model"][name]), name
    steps = {s["step"] for s in resumed["optimizer"]["state"].values()}
    assert steps == {torch.tensor(4.0)} or all(float(s) == 4 for s in steps)
    for key, state in full["optimizer"]["state"].items():
        assert torch.equal(state["exp_avg"], resumed["optimizer"]["state"][key]["exp_avg"])
    # the partial run differs from the full one, so the comparison above can fail
    assert any(not torch.equal(v, first["model"][k]) for k, v in full["model"].items())


def test_checkpoints_metrics_and_figures(tmp_path, cache):
    seg(tmp_path, cache, "--max-steps", "3")  # one full epoch: evaluated, best.pt written
    for name in ("last.pt", "best.pt"):
        ckpt = torch.load(tmp_path / name, weights_only=True)
        assert {"model", "optimizer", "scheduler", "scaler", "rng", "epoch", "step", "config"} <= set(ckpt)
        assert isinstance(ckpt["rng"]["torch"], torch.Tensor)
    records = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert records and {"mIoU", "mAcc", "Acc", "train_loss", "gammas"} <= set(records[-1])
    assert 0 <= records[-1]["mIoU"] <= 100
    assert len(records[-1]["gammas"]) == 4 and all(isinstance(g, float) for g in records[-1]["gammas"])
    pngs = sorted((tmp_path / "figures").glob("*.png"))
    assert {p.name.split("_")[0].removesuffix(".png") for p in pngs} == {"predictions", "markers", "curves"}
    assert all(p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for p in pngs)
    from PIL import Image  # every panel at least 96 px a side: 4 columns of the prediction figure, 5 of the markers'
    assert Image.open(tmp_path / "figures" / "predictions_epoch001.png").size[0] >= 4 * 96
    assert Image.open(tmp_path / "figures" / "markers_epoch001.png").size[0] >= 5 * 96

    summary = json.loads((tmp_path / "summary.json").read_text())
    assert {"mIoU", "chance_mIoU", "steps", "seconds"} <= set(summary)
    assert summary["steps"] == 3 and summary["seconds"] > 0
    assert summary["mIoU"] == pytest.approx(records[-1]["mIoU"])
    assert 0 < summary["chance_mIoU"] < 100


def test_accumulate_steps_once_per_n_batches_and_resumes_exactly(tmp_path, cache):
    """``--accumulate 2`` at batch 1: 3 optimizer steps an epoch of 6 samples (AdamW's step count and the
    schedule count them), and a run stopped after 2 steps resumes to the same weights as one that ran on.
    At 64x64 (32x32 leaves one pixel at stage 4, where BatchNorm cannot train on one sample)."""
    flags = ["--batch-size", "1", "--accumulate", "2", "--size", "64", "64"]
    seg(tmp_path / "full", cache, *flags, "--max-steps", "4")
    seg(tmp_path / "split", cache, *flags, "--max-steps", "2")
    seg(tmp_path / "split", cache, *flags, "--max-steps", "4", "--resume")
    full = torch.load(tmp_path / "full" / "last.pt", weights_only=True)
    resumed = torch.load(tmp_path / "split" / "last.pt", weights_only=True)
    assert (full["step"], full["epoch"], full["epoch_step"]) == (4, 1, 1)
    assert full["scheduler"]["last_epoch"] == 4 and full["config"]["accumulate"] == 2
    assert {float(s["step"]) for s in full["optimizer"]["state"].values()} == {4.0}
    for name, value in full["model"].items():
        assert torch.equal(value, resumed["model"][name]), name
    # a different --accumulate is a different run
    with pytest.raises(ValueError, match="accumulate: saved 2 vs now 1"):
        seg(tmp_path / "split", cache, "--batch-size", "1", "--size", "64", "64", "--max-steps", "5", "--resume")


class _PixelClassifier(torch.nn.Module):
    """A 1x1 convolution on the center view: no BatchNorm and no dropout, so what a sample adds to the
    gradient does not depend on the batch it comes in."""

    def __init__(self) -> None:
        super().__init__()
        torch.manual_seed(0)
        self.conv = torch.nn.Conv2d(3, 2, 1)

    def forward(self, views, need_loss=True):
        return SimpleNamespace(logits=self.conv(views[:, 0]), reg_loss=views.new_zeros(()))


def test_accumulated_gradients_are_those_of_the_whole_batch(tmp_path, cache):
    """Two batches of 1 accumulated give the gradient of one batch of 2 (the mean of the losses, every
    pixel labelled here), so the same gradient norms and the same weights after two AdamW steps."""
    runs = {}
    for name, flags in {"batch2": ["--batch-size", "2"], "accum2": ["--batch-size", "1", "--accumulate", "2"]}.items():
        args = train_lfx_urbanlf.parse_args([*TINY, *flags, "--max-steps", "2", "--warmup", "0", "--num-figures", "0",
                                             "--out", str(tmp_path / name), "--data-cache", str(cache)])
        runtime = engine.setup_runtime("cpu", "off")
        train_set, val_set, _ = train_lfx_urbanlf.build_datasets(args, runtime)
        model = _PixelClassifier()
        engine.fit(args, model, train_set, val_set, train_lfx_urbanlf.SegTask(2, 0), runtime)
        record = json.loads((tmp_path / name / "metrics.jsonl").read_text().splitlines()[-1])
        runs[name] = record, model.conv.weight.detach().clone()
    (rec_b, w_b), (rec_a, w_a) = runs["batch2"], runs["accum2"]
    assert rec_a["step"] == rec_b["step"] == 2
    assert rec_a["grad_norm"] == pytest.approx(rec_b["grad_norm"], rel=1e-5)
    assert (w_b - _PixelClassifier().conv.weight).abs().max() > 1e-3  # the steps moved the weights
    torch.testing.assert_close(w_a, w_b, rtol=0, atol=1e-6)


@pytest.mark.parametrize("foreach", [True, False], ids=["get_total_norm", "per-tensor"])
def test_gradient_log_means_are_the_gradients_norms(monkeypatch, foreach):
    """``metrics.jsonl``'s gradient norms: the 2-norm of every gradient together, of each FoP-ASM block's
    but gamma's, and |dL/dgamma|, each step's divided by its loss scale, averaged over the steps; through
    ``get_total_norm``'s foreach kernels and the per-tensor float64 fallback of PyTorch before 2.6."""
    import lfx.gradlog
    import torch.nn.functional as F
    from lfx.models import build_lfx

    if not foreach:
        monkeypatch.setattr(lfx.gradlog, "_TOTAL_NORM", None)
    torch.manual_seed(0)
    model = build_lfx("seg", "b0", num_views=5, num_classes=2)
    for block in model.modules():
        if isinstance(block, FoPASM):
            with torch.no_grad():
                block.gamma.fill_(0.5)  # the blocks' other weights get gradients
    log = lfx.gradlog.GradientLog(model)
    want = []
    for step, scale in enumerate((1.0, 4.0)):
        x, t = torch.randn(2, 5, 3, 64, 64), torch.randint(0, 2, (2, 64, 64))
        model.zero_grad(set_to_none=True)
        out = model(x)
        ((F.cross_entropy(out.logits, t) + out.reg_loss) * scale).backward()
        log.add(scale)

        def norm(params):
            return sum(float(p.grad.double().pow(2).sum()) for p in params if p.grad is not None) ** 0.5 / scale

        blocks = [model.fopasm[str(k)] for k in range(4)]
        want.append([norm(model.parameters()), *(norm([p for p in b.parameters() if p is not b.gamma]) for b in blocks),
                     *(abs(float(b.gamma.grad)) / scale for b in blocks)])
    got = log.summary()
    mean = [sum(col) / 2 for col in zip(*want)]
    assert got["grad_norm"] == pytest.approx(mean[0], rel=1e-5)
    assert got["fopasm_grad_norm"] == pytest.approx(mean[1:5], rel=1e-5)
    assert got["gamma_grad"] == pytest.approx(mean[5:9], rel=1e-5)
    assert min(mean[1:5]) > 0


def test_nan_loss_stops_naming_the_step_and_keeps_the_last_checkpoint(tmp_path, cache, monkeypatch):
    seg(tmp_path, cache, "--max-steps", "2")
    before = digest(tmp_path / "last.pt")
    monkeypatch.setattr(train_lfx_urbanlf.SegTask, "loss", lambda self, logits, batch: logits.sum() * float("nan"))
    with pytest.raises(NonFiniteLossError, match=r"step 3 \(epoch 1"):
        seg(tmp_path, cache, "--max-steps", "4", "--resume")
    assert digest(tmp_path / "last.pt") == before
    assert torch.load(tmp_path / "last.pt", weights_only=True)["step"] == 2


def test_resume_refuses_a_different_run(tmp_path, cache):
    seg(tmp_path, cache, "--max-steps", "1")
    with pytest.raises(ValueError, match="lr"):
        seg(tmp_path, cache, "--max-steps", "2", "--resume", "--lr", "0.5")
    with pytest.raises(FileNotFoundError, match="no checkpoint"):
        seg(tmp_path / "empty", cache, "--resume")


@pytest.mark.parametrize("representation", ["sai", "fs"])
def test_sod_script_runs(tmp_path, cache, representation):
    result = train_lfx_dutlf.main([*TINY, "--max-steps", "1", "--representation", representation,
                                   "--out", str(tmp_path), "--data-cache", str(cache)])
    assert {"MAE", "Sm", "maxE", "meanE", "adpE", "maxF", "meanF", "adpF"} <= set(result["metrics"])
    ckpt = torch.load(tmp_path / "last.pt", weights_only=True)
    assert ckpt["config"]["representation"] == representation
    assert (tmp_path / "metrics.jsonl").is_file()
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert {"MAE", "maxF", "chance_MAE", "chance_maxF", "steps", "seconds"} <= set(summary)
    assert summary["chance_maxF"] >= 0 and summary["chance_MAE"] > 0
    assert (tmp_path / "figures" / "curves.png").is_file()


class _Draws(torch.utils.data.Dataset):
    """Each sample one draw of torch's global RNG: what the augmentation draws its scale, crop and flip from."""

    def __len__(self) -> int:
        return 8

    def __getitem__(self, i: int) -> torch.Tensor:
        return torch.rand(())


def _epoch_draws(rank: int, epoch: int, seed: int = 0) -> list[float]:
    runtime = engine.Runtime(torch.device("cpu"), rank, 2)
    loader = engine.train_loader(_Draws(), runtime, seed, batch_size=2, workers=2)
    engine.start_epoch(loader, runtime, seed, epoch)
    return [round(float(v), 6) for batch in loader for v in batch]


def test_workers_draw_each_ranks_own_augmentation_the_same_in_every_run():
    """With DataLoader workers the augmentation comes from the workers' seeds: the same for a run's seed and
    epoch, other for another epoch or seed, and each rank its own (seeded by run and epoch alone, worker k of
    every rank drew the same scales, crops and flips)."""
    first = _epoch_draws(rank=0, epoch=0)
    assert len(first) == 4 and len(set(first)) == 4  # 4 samples a rank, two workers with seeds of their own
    assert _epoch_draws(rank=0, epoch=0) == first
    other_rank = _epoch_draws(rank=1, epoch=0)
    assert not set(other_rank) & set(first)
    assert not set(_epoch_draws(rank=0, epoch=1)) & set(first)
    assert not set(_epoch_draws(rank=0, epoch=0, seed=1)) & set(first)


def test_optimizer_groups_and_schedule():
    model = train_lfx_urbanlf.engine.build_model(
        train_lfx_urbanlf.parse_args(["--gamma-lr-mult", "10"]), "seg", num_views=3, num_classes=3)
    opt = build_optimizer(model, lr=1e-3, weight_decay=0.01, gamma_lr_mult=10)
    groups = {g["name"]: g for g in opt.param_groups}
    assert all(p.ndim <= 1 for p in groups["no_decay"]["params"]) and groups["no_decay"]["weight_decay"] == 0
    assert all(p.ndim >= 2 for p in groups["decay"]["params"]) and groups["decay"]["weight_decay"] == 0.01
    assert len(groups["gamma"]["params"]) == 4 and groups["gamma"]["lr"] == pytest.approx(1e-2)
    assert warmup_poly(0, total=100, warmup=10) == pytest.approx(1e-6)
    assert warmup_poly(10, total=100, warmup=10) == pytest.approx(0.9**0.9)
    assert warmup_poly(100, total=100, warmup=10) == 0.0


def test_optimizer_fused_where_available_and_same_steps(fused_cpu_adamw):
    """The default picks AdamW's fused kernel where this PyTorch has one for the CPU, and it takes the steps
    the loop implementation takes, with each group's decay and learning rate."""
    torch.manual_seed(0)
    model = train_lfx_urbanlf.engine.build_model(
        train_lfx_urbanlf.parse_args([]), "seg", num_views=3, num_classes=3)
    twin, start = copy.deepcopy(model), copy.deepcopy(model.state_dict())
    auto = build_optimizer(model, lr=1e-2, weight_decay=0.05, gamma_lr_mult=10)
    loop = build_optimizer(twin, lr=1e-2, weight_decay=0.05, gamma_lr_mult=10, fused=False)
    assert all(g["fused"] is fused_cpu_adamw for g in auto.param_groups)
    assert not any(g["fused"] for g in loop.param_groups)
    for _ in range(3):
        for m, opt in ((model, auto), (twin, loop)):
            torch.manual_seed(1)
            for p in m.parameters():
                p.grad = torch.randn_like(p)
            opt.step()
    for name, p in model.named_parameters():
        assert not torch.equal(p, start[name]), name
    for (name, p), q in zip(model.named_parameters(), twin.parameters()):
        torch.testing.assert_close(p, q, rtol=1e-5, atol=1e-6, msg=name)


@pytest.mark.parametrize("script", ["train_lfx_urbanlf.py", "train_lfx_dutlf.py"])
def test_help(script):
    out = subprocess.run([sys.executable, str(EXAMPLES / script), "--help"], capture_output=True, text=True,
                         timeout=120, check=True).stdout
    for flag in ("--data-root", "--synthetic", "--variant", "--views", "--epochs", "--batch-size", "--lr", "--out",
                 "--resume", "--amp", "--device", "--seed", "--workers", "--model", "--gamma-init",
                 "--gamma-lr-mult", "--reg-weight", "--max-steps", "--num-samples", "--size"):
        assert flag in out, flag
    assert "synthetic" in out and "recipes" in out


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.parametrize("mode", ["eager", "compile", "accumulate", "workers"])
def test_torchrun_two_processes_gloo(tmp_path, cache, mode):
    """Two processes (gloo) train one model; with ``--compile`` (aot_eager) the DDP module goes through
    torch.compile (Dynamo splits its graph at DDP's gradient buckets); with ``--accumulate 2`` DDP averages
    the gradients in the second batch's backward only (``no_sync`` in the first), 2 epochs of one step; with
    ``--workers 1`` each rank loads its batches in a worker process of its own."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "CUDA_VISIBLE_DEVICES": ""}
    extra = {"eager": [], "compile": ["--compile", "aot_eager"], "accumulate": ["--accumulate", "2", "--epochs", "2"],
             "workers": ["--workers", "1"]}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node=2", f"--master_port={free_port()}",
           str(EXAMPLES / "train_lfx_urbanlf.py"), "--size", "32", "32", "--num-samples", "8", "--batch-size", "2",
           "--epochs", "1", "--max-steps", "2", "--num-figures", "1", "--device", "cpu",
           "--out", str(tmp_path / "ddp"), "--data-cache", str(cache), *extra[mode]]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=env, check=False)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert ("training through torch.compile (backend aot_eager)" in proc.stdout) == (mode == "compile")
    ckpt = torch.load(tmp_path / "ddp" / "last.pt", weights_only=True)
    assert ckpt["config"]["world_size"] == 2 and ckpt["step"] == 2
    assert "mIoU" in json.loads((tmp_path / "ddp" / "metrics.jsonl").read_text().splitlines()[-1])


_BUFFERS_SCRIPT = """
import sys
import torch
import train_lfx_urbanlf
from lfx import engine

args = train_lfx_urbanlf.parse_args(sys.argv[2:])
runtime = engine.setup_runtime("cpu", "off")
train_set, val_set, k = train_lfx_urbanlf.build_datasets(args, runtime)
torch.manual_seed(0)
model = engine.build_model(args, "seg", num_views=len(train_set.coords), num_classes=k)
engine.fit(args, model, train_set, val_set, train_lfx_urbanlf.SegTask(k, 0), runtime)
torch.save(dict(model.named_buffers()), f"{sys.argv[1]}/buffers{runtime.rank}.pt")
"""


def test_torchrun_ranks_evaluate_the_batchnorm_statistics_rank_0_saves(tmp_path, cache):
    """Each rank updates BatchNorm's running statistics from its own batches (no SyncBatchNorm on the CPU):
    before the ranks evaluate their shards, rank 0's are broadcast, so the metrics are those of the saved model."""
    script = tmp_path / "fit_and_dump.py"
    script.write_text(_BUFFERS_SCRIPT)
    env = {**os.environ, "OMP_NUM_THREADS": "1", "CUDA_VISIBLE_DEVICES": "",
           "PYTHONPATH": os.pathsep.join([str(EXAMPLES), os.environ.get("PYTHONPATH", "")])}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node=2", f"--master_port={free_port()}",
           str(script), str(tmp_path), "--size", "32", "32", "--num-samples", "8", "--batch-size", "2",
           "--epochs", "1", "--max-steps", "2", "--warmup", "0", "--num-figures", "0", "--device", "cpu",
           "--out", str(tmp_path / "ddp"), "--data-cache", str(cache)]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=env, check=False)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    rank0, rank1 = (torch.load(tmp_path / f"buffers{r}.pt", weights_only=True) for r in (0, 1))
    means = [k for k in rank0 if k.endswith("running_mean")]
    assert means and rank0.keys() == rank1.keys()
    for key in rank0:
        torch.testing.assert_close(rank1[key], rank0[key], rtol=0, atol=0, msg=key)
    saved = torch.load(tmp_path / "ddp" / "last.pt", weights_only=True)["model"]
    assert all(torch.equal(saved[k], rank0[k]) for k in means)  # and they are the checkpoint's


def test_compile_trains_through_torch_compile_and_its_checkpoint_resumes_eagerly(tmp_path, cache, fresh_dynamo):
    """``--compile`` (backend aot_eager: Dynamo and AOT autograd, eager kernels; inductor's C++ builds take
    minutes here) runs the training steps through torch.compile: Dynamo captures the model, the first step's
    loss is eager's to rounding, the checkpoint has the plain module's keys, and an eager run resumes it.
    (That a compiled LFX's gradients equal eager's is tests/test_compile_lfx.py's; two steps of this tiny
    model do not show it: batch 2 at 32x32 leaves BatchNorm one pixel a sample at stage 4, which blows
    rounding up.)"""
    from torch._dynamo.utils import counters

    counters.clear()
    seg(tmp_path / "eager", cache, "--max-steps", "1")
    assert not counters["stats"]["unique_graphs"]
    seg(tmp_path / "compiled", cache, "--max-steps", "1", "--compile", "aot_eager")
    assert counters["stats"]["unique_graphs"] >= 1
    losses = [json.loads((tmp_path / run / "metrics.jsonl").read_text().splitlines()[-1])["train_loss"]
              for run in ("eager", "compiled")]
    assert losses[1] == pytest.approx(losses[0], rel=1e-4)
    eager = torch.load(tmp_path / "eager" / "last.pt", weights_only=True)
    compiled = torch.load(tmp_path / "compiled" / "last.pt", weights_only=True)
    assert compiled["model"].keys() == eager["model"].keys() and compiled["step"] == 1
    seg(tmp_path / "compiled", cache, "--max-steps", "2", "--resume")
    assert torch.load(tmp_path / "compiled" / "last.pt", weights_only=True)["step"] == 2


def test_bf16_autocast_trains_without_nans(tmp_path, cache):
    seg(tmp_path, cache, "--max-steps", "3", "--amp", "bf16")
    records = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert all(torch.isfinite(torch.tensor(r["train_loss"])) for r in records)
    ckpt = torch.load(tmp_path / "last.pt", weights_only=True)
    assert ckpt["step"] == 3 and all(torch.isfinite(v).all() for v in ckpt["model"].values() if v.is_floating_point())


def test_checkpoint_blocks_recompute_the_blocks_and_train_the_same_weights(tmp_path, cache):
    args = train_lfx_urbanlf.parse_args(["--checkpoint-blocks"])
    blocks = [m for m in engine.build_model(args, "seg", num_views=5, num_classes=3).modules() if isinstance(m, FoPASM)]
    assert len(blocks) == 4 and all(b.checkpoint for b in blocks)
    seg(tmp_path / "kept", cache, "--max-steps", "2", "--num-figures", "0")
    seg(tmp_path / "recomputed", cache, "--max-steps", "2", "--num-figures", "0", "--checkpoint-blocks")
    seg(tmp_path / "one", cache, "--max-steps", "1", "--num-figures", "0", "--checkpoint-blocks")
    kept, recomputed, one = (torch.load(tmp_path / r / "last.pt", weights_only=True)["model"]
                             for r in ("kept", "recomputed", "one"))
    assert any(not torch.equal(v, one[k]) for k, v in recomputed.items() if ".fopasm." in f".{k}")  # blocks trained
    for name, value in kept.items():  # the same dropout draws in the recomputation
        torch.testing.assert_close(recomputed[name], value, rtol=1e-5, atol=1e-6, msg=name)


def run_script(script: str, *args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(EXAMPLES / script), *args], capture_output=True, text=True,
                          timeout=300, cwd=cwd)


def assert_one_line_error(proc: subprocess.CompletedProcess, *needles: str) -> None:
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2, proc.stderr
    assert len(lines) == 1 and lines[0].startswith("error: "), proc.stderr
    assert "Traceback" not in proc.stderr
    for needle in needles:
        assert needle in lines[0], (needle, lines[0])


def test_command_line_errors_are_one_line_with_exit_status_2(tmp_path):
    missing = tmp_path / "no_such_root"
    assert_one_line_error(run_script("train_lfx_urbanlf.py", "--data-root", str(missing), "--out", str(tmp_path / "a")),
                          "--data-root", str(missing))
    wrong = tmp_path / "wrong_layout"
    (wrong / "train" / "Image1").mkdir(parents=True)
    (wrong / "train" / "Image1" / "photo.jpg").write_bytes(b"not an image")
    proc = run_script("train_lfx_urbanlf.py", "--data-root", str(wrong), "--out", str(tmp_path / "b"))
    assert_one_line_error(proc, str(wrong))
    assert_one_line_error(run_script("train_lfx_dutlf.py", "--data-root", str(wrong), "--out", str(tmp_path / "c")),
                          str(wrong))
    # a bad flag combination, and a bad value: argparse's errors in the same one-line form
    assert_one_line_error(run_script("train_lfx_dutlf.py", "--model", "center", "--gamma-init", "0.5"), "--model center")
    assert_one_line_error(run_script("train_lfx_urbanlf.py", "--model", "cmnext", "--checkpoint-blocks"),
                          "--checkpoint-blocks", "--model cmnext")
    assert_one_line_error(run_script("train_lfx_urbanlf.py", "--fit-memory", "8"), "--fit-memory 8.0 without --dry-run")
    assert_one_line_error(run_script("train_lfx_urbanlf.py", "--epochs", "0"), "--epochs")
    assert_one_line_error(run_script("train_lfx_urbanlf.py", "--compile", "no_such_backend"), "--compile no_such_backend",
                          "inductor")
    # --debug shows the traceback instead
    proc = run_script("train_lfx_urbanlf.py", "--data-root", str(wrong), "--out", str(tmp_path / "d"), "--debug")
    assert proc.returncode != 0 and "Traceback" in proc.stderr


def test_a_corrupt_file_is_one_line_naming_it(tmp_path, cache, capsys):
    from lfx.cli import run_main
    from lfx.synthetic import write_urbanlf

    root = write_urbanlf(tmp_path / "ulf", {"train": 2, "val": 1}, size=(32, 32), num_types=2)
    bad = root / "val" / "Image1" / "5_5.png"
    bad.write_bytes(b"\x89PNG truncated")
    status = run_main(train_lfx_urbanlf.main, ["--data-root", str(root), "--size", "32", "32", "--batch-size", "2",
                                               "--epochs", "1", "--variant", "b0", "--out", str(tmp_path / "run"),
                                               "--num-figures", "1"])
    err = capsys.readouterr().err.replace("\r", "\n").strip().splitlines()  # progress bars went to stderr too
    assert status == 2 and err[-1].startswith("error: ") and str(bad) in err[-1], err
    assert sum(line.startswith("error:") for line in err) == 1 and not any("Traceback" in line for line in err)
