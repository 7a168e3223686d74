"""The training-memory estimate on the meta device (``lfx.memory``, ``--dry-run``) against the CPU allocator's count."""

from __future__ import annotations

import gc

import pytest
import torch
import torch.nn.functional as F
import train_lfx_dutlf
import train_lfx_urbanlf
from lfx.dry_run import largest_batch
from lfx.memory import CUDA_BLOCK, LiveBytes, estimate_training_memory, fused_attention
from lfx.models import build_lfx
from torch._C._profiler import _EventType

import fopasm
from fopasm._flat import cpu_steps

VIEWS = (2, 3, 3, 64, 64)


def _loss(out, y):
    return F.cross_entropy(out.logits, y) + out.reg_loss


def _allocator_peak_of_second_step(fopasm_on: bool, **options) -> int:
    """Bytes the CPU allocator holds at the peak of a second training step, the model built under the profiler.

    The profiler's allocation events carry the allocator's running total of what is allocated and not yet
    freed; less what was held before the first one (earlier tests' tensors), with the model, its optimizer and
    the batch made inside, that is all of the step's.
    """
    gc.collect()
    with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU], profile_memory=True) as prof:
        torch.manual_seed(0)
        model = build_lfx("seg", "b0", num_views=VIEWS[1], num_classes=5, fopasm=fopasm_on, **options).train()
        x, y = torch.randn(VIEWS), torch.randint(0, 5, (VIEWS[0], *VIEWS[-2:]))
        opt = torch.optim.AdamW(model.parameters())
        for step in range(2):
            with torch.profiler.record_function(f"step{step}"):
                out = model(x)
                loss = _loss(out, y)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                del out, loss
    totals, window = [], {}

    def walk(event):
        if event.tag == _EventType.Allocation:
            fields = event.extra_fields
            totals.append((event.start_time_ns, fields.total_allocated, fields.alloc_size))
        elif event.name == "step1":
            window["step1"] = (event.start_time_ns, event.end_time_ns)
        for child in event.children:
            walk(child)

    for root in prof.profiler.kineto_results.experimental_event_tree():
        walk(root)
    totals.sort()
    _, first_total, first_size = totals[0]
    before = first_total - first_size
    start, end = window["step1"]
    return max(total for t, total, _ in totals if start <= t <= end) - before


@pytest.mark.parametrize(("fopasm_on", "options"), [(True, {}), (False, {}), (True, {"checkpoint": True})],
                         ids=["lfx", "cmnext", "lfx-checkpointed-blocks"])
def test_estimate_matches_the_cpu_allocator_on_the_path_cuda_takes(fopasm_on, options):
    # the CPU running every other device's steps (the flat path, native dropout) runs what the meta device does;
    # the estimate for "cpu" runs attention through the CPU's flash kernel, as the real step does
    with cpu_steps(False), fopasm.impl("flat"):
        measured = _allocator_peak_of_second_step(fopasm_on, **options)
    model = build_lfx("seg", "b0", num_views=VIEWS[1], num_classes=5, fopasm=fopasm_on, **options)
    est = estimate_training_memory(model, VIEWS, _loss, device="cpu")
    assert est.peak == pytest.approx(measured, rel=0.01)
    params = sum(p.numel() for p in model.parameters())
    assert est.num_parameters == params
    assert est.gradients == 4 * params and est.optimizer >= 8 * params  # float32, AdamW's two moments (and steps)
    assert est.parameters >= 4 * params and est.activations > 0
    assert est.batch == 4 * VIEWS[0] * 3 * 3 * 64 * 64 + 8 * VIEWS[0] * 64 * 64  # float32 views, int64 labels
    assert 0 < est.step == est.peak - est.parameters - est.gradients - est.optimizer - est.batch
    assert next(model.parameters()).device.type == "cpu"  # a copy ran on the meta device


def test_the_cpus_own_block_keeps_no_more_than_the_estimate():
    measured = _allocator_peak_of_second_step(True)  # the fused CPU Functions (residuals factored)
    model = build_lfx("seg", "b0", num_views=VIEWS[1], num_classes=5)
    est = estimate_training_memory(model, VIEWS, _loss, device="cpu")
    assert measured <= est.peak * 1.001


def test_attention_runs_fused_not_as_the_meta_fallback():
    q = torch.empty(2, 1, 4096, 32, device="meta", requires_grad=True)
    kv = torch.empty(2, 1, 64, 32, device="meta", requires_grad=True)
    peaks = {}
    for device in ("fallback", "cpu", "cuda"):
        with LiveBytes() as tracker:
            if device == "fallback":
                out = F.scaled_dot_product_attention(q, kv, kv)
            else:
                with fused_attention(device):
                    out = F.scaled_dot_product_attention(q, kv, kv)
            assert out.shape == q.shape and out.requires_grad
        peaks[device] = tracker.peak
    matrix = 2 * 4096 * 64 * 4  # the (b, h, N, M) attention matrix the fallback keeps for backward
    assert peaks["fallback"] >= peaks["cpu"] + matrix and peaks["fallback"] >= peaks["cuda"] + matrix


def test_storages_round_up_to_cuda_blocks_and_free():
    with LiveBytes(CUDA_BLOCK) as tracker:
        a = torch.empty(3, dtype=torch.uint8, device="meta")
        b = a.view(3, 1)  # a view: the same storage, counted once
        c = torch.empty(1000, device="meta")
        assert tracker.live == CUDA_BLOCK + 4096
        del a, b
        assert tracker.live == 4096
        del c
    assert tracker.live == 0 and tracker.peak == CUDA_BLOCK + 4096


def test_estimate_refuses_bad_arguments():
    model = build_lfx("seg", "b0", num_views=3, num_classes=5)
    with pytest.raises(ValueError, match="device must be one of"):
        estimate_training_memory(model, VIEWS, _loss, device="tpu")
    with pytest.raises(ValueError, match=r"views must be the batch's shape .*got \(2, 3, 64, 64\)"):
        estimate_training_memory(model, (2, 3, 64, 64), _loss)


@pytest.mark.parametrize("script", [train_lfx_urbanlf, train_lfx_dutlf], ids=["urbanlf", "dutlf"])
def test_dry_run_prints_the_estimate_and_writes_nothing(script, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    out = tmp_path / "run"
    result = script.main(["--dry-run", "cuda", "--size", "64", "64", "--batch-size", "2", "--out", str(out),
                          "--data-cache", str(tmp_path / "cache")])
    text = capsys.readouterr().out
    est = result["dry_run"]["estimate"]
    assert est.device == "cuda" and est.peak > est.parameters + est.optimizer
    assert "training step, peak" in text and "batch 2 of 64x64 per process" in text and "for cuda" in text
    assert "--checkpoint-blocks would keep" in text
    recomputed = script.main(["--dry-run", "cuda", "--size", "64", "64", "--batch-size", "2", "--checkpoint-blocks"])
    assert "--checkpoint-blocks would keep" not in capsys.readouterr().out
    assert est.peak > recomputed["dry_run"]["estimate"].peak > est.parameters + est.optimizer
    assert result["dry_run"]["max_batch"] is None  # no --fit-memory
    assert list(tmp_path.iterdir()) == []  # no data rendered, no run folder


@pytest.mark.parametrize("peaks", [
    lambda b: 100 + 30 * b,  # a straight line
    lambda b: 100 + 30 * b + (b * b if b > 5 else 0),  # bends upward: the line through 1 and 2 overshoots
    lambda b: 100 + 30 * b - (5 * b if b > 3 else 0),  # bends down: it undershoots
    lambda b: 100 + 64 * -(-b // 4),  # steps of 4 (the slope from 1 to 2 is 0)
], ids=["line", "convex", "concave", "steps"])
@pytest.mark.parametrize("budget", [99, 130, 131, 400, 1000])
def test_largest_batch_is_the_largest_that_fits(peaks, budget):
    calls = []
    got = largest_batch(lambda b: calls.append(b) or peaks(b), budget)
    want = max((b for b in range(1, 2000) if peaks(b) <= budget), default=0)
    assert got == want and len(calls) <= 20


def test_fit_memory_finds_the_batch_and_the_view_sets_that_fit(capsys):
    argv = ["--dry-run", "cpu", "--size", "64", "64", "--batch-size", "2", "--variant", "b0"]
    one = train_lfx_urbanlf.main([*argv, "--batch-size", "1"])["dry_run"]["estimate"].peak
    budget = 3 * one  # (GiB on the command line)
    result = train_lfx_urbanlf.main([*argv, "--fit-memory", str(budget / 2**30)])["dry_run"]
    text = capsys.readouterr().out
    best = result["max_batch"]
    peak = {b: train_lfx_urbanlf.main([*argv, "--batch-size", str(b)])["dry_run"]["estimate"].peak for b in (best, best + 1)}
    assert best > 3 and peak[best] <= budget < peak[best + 1]  # parameters and optimizer state do not grow with it
    assert f"largest --batch-size at 5 views: {best}" in text
    sets = result["view_sets"]
    assert "center" not in sets and sets["3x3"] == sets["lf8"] > sets["cross5"]  # 9 views against 5
    assert list(sets)[-1] == "lf80" or sets[list(sets)[-1]] > budget  # stops at the first that does not fit


@pytest.mark.parametrize("path", ["gpu-steps", "autograd"])
def test_the_blocks_loss_holds_no_elementwise_buffer(path):
    """On the path GPUs take (and under impl("autograd")), the 0-dim reg_loss owns a few bytes: mse_loss's own
    0-dim result would hold its (tokens, C) buffer for as long as a caller keeps the stages' losses."""
    block = fopasm.FoPASM(16).train()
    center, aux = torch.randn(2, 16, 12, 12), torch.randn(2, 4, 16, 12, 12)
    steps = (cpu_steps(False), fopasm.impl("flat")) if path == "gpu-steps" else (cpu_steps(True), fopasm.impl("autograd"))
    with steps[0], steps[1]:
        loss = block(center, aux).reg_loss
    assert loss.dim() == 0 and loss.untyped_storage().nbytes() <= 8


def test_what_a_block_keeps_for_backward():
    """benchmarks/bench_saved.py at a small shape: the blocked path keeps no copy of the views, checkpointing only
    the inputs, and the path GPUs take about seven times the views' size (five CPU-fused)."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    from bench_saved import kept

    units = {path: kept((32, 24, 32), 5, path)["total_units"] for path in ("flat, CUDA steps", "flat", "blocked",
                                                                             "checkpoint")}
    assert units["checkpoint"] == pytest.approx(1.0, abs=0.01)  # the input, nothing else
    assert units["blocked"] < 1.5 and not kept((32, 24, 32), 5, "blocked")["keeps_input"]
    assert 6.0 < units["flat, CUDA steps"] < 7.5, units  # 8.25 while mse_loss's 0-dim loss held its buffer
    assert units["flat"] < units["flat, CUDA steps"] - 1, units
