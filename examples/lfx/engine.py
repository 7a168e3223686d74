"""Training machinery shared by ``train_lfx_urbanlf.py`` and ``train_lfx_dutlf.py``.

One process or many (``torchrun``: gloo on CPU, NCCL on GPU) with no code change; AdamW without
weight decay on 1-D parameters and a per-iteration warm-up poly schedule (architecture.md §3.4, §4.3);
AMP (bf16 on CPU, fp16 + GradScaler or bf16 on GPU); a guard that stops on a non-finite loss before
anything is written; atomic ``last.pt`` / ``best.pt`` checkpoints that load with
``torch.load(..., weights_only=True)``; ``--resume`` that continues exactly where a run stopped
(counters, model, optimizer, scheduler, scaler, RNG states and the data order); per-epoch records
in ``<out>/metrics.jsonl``.

A script supplies a :class:`Task` (loss, evaluation, figures) and calls :func:`fit`.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import random
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from torch import Tensor, nn
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import DataLoader, Dataset, DistributedSampler, Sampler
from tqdm.auto import tqdm

from .figures import read_metrics, save_curves_figure
from .synthetic import RENDER_VERSION

__all__ = [
    "NonFiniteLossError",
    "ResumableSampler",
    "Runtime",
    "ShardSampler",
    "Task",
    "TrainState",
    "add_common_args",
    "atomic_save",
    "build_optimizer",
    "fit",
    "load_checkpoint",
    "setup_runtime",
    "warmup_poly",
]

# Arguments that define a run: resuming with a different value would not continue the same run.
RUN_KEYS = (
    "model", "variant", "views", "epochs", "batch_size", "lr", "weight_decay", "warmup", "seed",
    "size", "gamma_init", "gamma_lr_mult", "reg_weight", "amp", "synthetic", "num_samples",
    "data_seed", "representation", "world_size", "data_root", "pretrained", "released_cmnext", "gamma_warmup",
)


class NonFiniteLossError(RuntimeError):
    """The loss became NaN or inf; the message names the step and epoch. Nothing was saved over ``last.pt``."""


# ---------------------------------------------------------------------------------------------------
# Command line
# ---------------------------------------------------------------------------------------------------


def add_common_args(parser: argparse.ArgumentParser) -> None:
    """Add the flags both scripts share. Defaults left as None are filled per recipe by the script."""
    g = parser.add_argument_group("data")
    g.add_argument("--data-root", type=Path, default=None,
                   help="root of the real dataset; without it (or with --synthetic) a synthetic set is rendered")
    g.add_argument("--synthetic", action="store_true", help="train on the rendered synthetic set even with --data-root")
    g.add_argument("--num-samples", type=int, default=None,
                   help="synthetic training samples (the evaluation split gets a quarter, at least 4)")
    g.add_argument("--data-seed", type=int, default=0, help="seed of the synthetic scenes (kept apart from --seed)")
    g.add_argument("--data-cache", type=Path, default=None,
                   help="where rendered synthetic sets are cached (default <out>/../data)")
    g.add_argument("--size", type=int, nargs=2, default=None, metavar=("H", "W"),
                   help="training crop (real data) or rendered size (synthetic)")
    g.add_argument("--workers", type=int, default=0, help="DataLoader worker processes per rank")

    g = parser.add_argument_group("model")
    g.add_argument("--model", choices=("lfx", "cmnext", "center"), default="lfx",
                   help="lfx: CMNeXt + FoP-ASM; cmnext: FoP-ASM off; center: MiT alone on the center view")
    g.add_argument("--variant", default=None, help="MiT size b0..b5 (default b2 on real data, b0 on synthetic)")
    g.add_argument("--pretrained", type=Path, default=None, help="MiT weights for the camera branch: SegFormer's mit_bX.pth, a transformers "
                   "nvidia/mit-bX file or save_pretrained folder")
    g.add_argument("--released-cmnext", action="store_true",
                   help="reproduce DELIVER's released CMNeXt, on which the paper's LFX numbers were most likely "
                        "trained: its restore step reshapes the channels-first view maps as channels-last "
                        "(bug_compat) and every camera LayerNorm has eps 1e-5. Default: the restore step fixed "
                        "and official SegFormer's/timm's camera eps (1e-6 in blocks and stage norms)")
    g.add_argument("--gamma-init", type=float, default=0.0, help="FoP-ASM gamma's initial value (0: identity at init)")
    g.add_argument("--gamma-lr-mult", type=float, default=1.0, help="learning-rate multiplier of the FoP-ASM gammas")
    g.add_argument("--gamma-warmup", type=int, default=0, metavar="STEPS",
                   help="hold the FoP-ASM gammas at --gamma-init for the first STEPS steps (their learning rate 0), "
                        "so the blocks train before gamma can turn them down")
    g.add_argument("--reg-weight", type=float, default=1.0, help="lambda of the FoP-ASM subspace regularization")

    g = parser.add_argument_group("optimisation")
    g.add_argument("--epochs", type=int, default=None, help="training epochs (the schedule spans all of them)")
    g.add_argument("--max-steps", type=int, default=None,
                   help="stop after this many optimizer steps in all (smoke tests; the schedule still spans --epochs)")
    g.add_argument("--batch-size", type=int, default=None, help="samples per step per process")
    g.add_argument("--lr", type=float, default=None, help="AdamW learning rate")
    g.add_argument("--weight-decay", type=float, default=0.01, help="AdamW weight decay (never on 1-D parameters)")
    g.add_argument("--warmup", type=int, default=None, help="linear warm-up iterations before the poly decay")
    g.add_argument("--clip-grad", type=float, default=0.0, help="gradient-norm clipping (0: off)")
    g.add_argument("--amp", nargs="?", const="auto", default="off", choices=("off", "auto", "bf16", "fp16"),
                   help="mixed precision: bare --amp = bf16 on CPU, bf16 (or fp16 + GradScaler) on GPU")

    g = parser.add_argument_group("run")
    g.add_argument("--out", type=Path, default=None, help="output folder: checkpoints, metrics.jsonl, figures")
    g.add_argument("--resume", nargs="?", const="auto", default=None, metavar="CKPT",
                   help="continue from CKPT (bare --resume: <out>/last.pt)")
    g.add_argument("--device", default="auto", help="auto, cpu, cuda or cuda:N (under torchrun: LOCAL_RANK's GPU)")
    g.add_argument("--seed", type=int, default=0, help="seed of initialisation, dropout and data order")
    g.add_argument("--threads", type=int, default=1,
                   help="CPU threads per process (default 1: stable on small shared machines; 0 = torch's default)")
    g.add_argument("--eval-every", type=int, default=None, help="evaluate every N epochs (and after the last step)")
    g.add_argument("--num-figures", type=int, default=4, help="validation samples drawn in the prediction figure (0: no prediction/marker figures)")
    g.add_argument("--debug", action="store_true", help="show the traceback of an error instead of one line")


# ---------------------------------------------------------------------------------------------------
# Devices, processes, sampling
# ---------------------------------------------------------------------------------------------------


@dataclass
class Runtime:
    """Where this process runs: its device, rank and world size, and the AMP settings."""

    device: torch.device
    rank: int = 0
    world_size: int = 1
    amp_dtype: torch.dtype | None = None

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world_size > 1

    def autocast(self) -> torch.autocast:
        return torch.autocast(self.device.type, dtype=self.amp_dtype or torch.float32, enabled=self.amp_dtype is not None)

    def barrier(self) -> None:
        if self.distributed:
            dist.barrier()


def setup_runtime(device: str = "auto", amp: str = "off") -> Runtime:
    """Pick the device and, under ``torchrun`` (``WORLD_SIZE`` > 1), join the process group.

    Args:
        device: ``"auto"`` (CUDA when available), ``"cpu"``, ``"cuda"`` or ``"cuda:N"``; under torchrun
            a CUDA process takes the GPU of its ``LOCAL_RANK``.
        amp: ``"off"``, ``"auto"``, ``"bf16"`` or ``"fp16"`` (fp16 only on CUDA).

    Returns:
        A :class:`Runtime`.

    Raises:
        ValueError: an unknown device or AMP mode, CUDA asked for but missing, or fp16 on CPU.
    """
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank, local_rank = int(os.environ.get("RANK", "0")), int(os.environ.get("LOCAL_RANK", "0"))
    name = ("cuda" if torch.cuda.is_available() else "cpu") if device == "auto" else device
    try:
        dev = torch.device(name)
    except RuntimeError:
        raise ValueError(f"--device must be auto, cpu, cuda or cuda:N, got {device!r}") from None
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise ValueError(f"--device {device} asks for CUDA, but torch.cuda.is_available() is False; use --device cpu")
        dev = torch.device("cuda", local_rank if world > 1 else (dev.index or 0))
        torch.cuda.set_device(dev)
    elif dev.type != "cpu":
        raise ValueError(f"--device must be auto, cpu, cuda or cuda:N, got {device!r}")
    if world > 1 and not dist.is_initialized():
        dist.init_process_group("nccl" if dev.type == "cuda" else "gloo")
    dtype = {"off": None, "bf16": torch.bfloat16, "fp16": torch.float16}.get(amp, "auto")
    if amp not in ("off", "auto", "bf16", "fp16"):
        raise ValueError(f"--amp must be off, auto, bf16 or fp16, got {amp!r}")
    if dtype == "auto":
        dtype = torch.float16 if dev.type == "cuda" and not torch.cuda.is_bf16_supported() else torch.bfloat16
    if dtype == torch.float16 and dev.type == "cpu":
        raise ValueError("--amp fp16 needs a GPU; on CPU use --amp bf16 (or bare --amp)")
    return Runtime(dev, rank, world, dtype)


class ResumableSampler(Sampler[int]):
    """A :class:`DistributedSampler` (shuffled by ``seed + epoch``) that can start part-way into an epoch.

    Setting ``skip`` drops the first ``skip`` indices of this epoch's order, so a resumed run sees the
    same batches as an uninterrupted one.
    """

    def __init__(self, dataset: Dataset, runtime: Runtime, seed: int) -> None:
        self.base = DistributedSampler(dataset, num_replicas=runtime.world_size, rank=runtime.rank,
                                       shuffle=True, seed=seed, drop_last=False)
        self.skip = 0

    def set_epoch(self, epoch: int, skip: int = 0) -> None:
        self.base.set_epoch(epoch)
        self.skip = skip

    def __iter__(self) -> Iterator[int]:
        return iter(list(self.base)[self.skip:])

    def __len__(self) -> int:
        return len(self.base) - self.skip


class ShardSampler(Sampler[int]):
    """Every ``world_size``-th index from ``rank``: each evaluation sample on exactly one process, none twice."""

    def __init__(self, length: int, runtime: Runtime) -> None:
        self.indices = list(range(runtime.rank, length, runtime.world_size))

    def __iter__(self) -> Iterator[int]:
        return iter(self.indices)

    def __len__(self) -> int:
        return len(self.indices)


# ---------------------------------------------------------------------------------------------------
# Optimizer and schedule
# ---------------------------------------------------------------------------------------------------


def build_optimizer(
    model: nn.Module, *, lr: float, weight_decay: float, gamma_lr_mult: float = 1.0
) -> torch.optim.AdamW:
    """AdamW with three groups: weights (decayed), 1-D parameters (biases, norms, layer scales: no decay)
    and FoP-ASM's gammas (no decay, ``lr * gamma_lr_mult``).

    Args:
        model: the (unwrapped) model.
        lr: base learning rate.
        weight_decay: decay of the weights with two or more dimensions.
        gamma_lr_mult: learning-rate multiplier of parameters named ``*.gamma`` inside ``fopasm``.

    Returns:
        The optimizer; each group carries ``lr_mult`` for the schedule.
    """
    groups: dict[str, list[nn.Parameter]] = {"decay": [], "no_decay": [], "gamma": []}
    for name, p in model.named_parameters():
        if not p.requires_grad:
            continue
        if name.startswith("fopasm.") and name.endswith("gamma"):
            groups["gamma"].append(p)
        elif p.ndim <= 1:
            groups["no_decay"].append(p)
        else:
            groups["decay"].append(p)
    spec = {"decay": (weight_decay, 1.0), "no_decay": (0.0, 1.0), "gamma": (0.0, gamma_lr_mult)}
    param_groups = [
        {"params": ps, "weight_decay": spec[key][0], "lr": lr * spec[key][1], "lr_mult": spec[key][1], "name": key}
        for key, ps in groups.items() if ps
    ]
    return torch.optim.AdamW(param_groups, lr=lr, betas=(0.9, 0.999), eps=1e-8)


def warmup_poly(step: int, *, total: int, warmup: int, power: float = 0.9, warmup_ratio: float = 1e-6) -> float:
    """The learning-rate factor at iteration ``step``: linear from ``warmup_ratio`` to 1 over ``warmup``
    iterations, then ``(1 - step / total) ** power`` (CMX's WarmUpPolyLR; ``total`` includes the warm-up)."""
    if step < warmup:
        return warmup_ratio + (1 - warmup_ratio) * step / warmup
    return max(0.0, 1 - step / max(total, 1)) ** power


class _PolyFactor:
    """The schedule as a callable object: LambdaLR's state dict then holds its two numbers, not code."""

    def __init__(self, total: int, warmup: int, hold: int = 0) -> None:
        self.total, self.warmup, self.hold = total, warmup, hold

    def __call__(self, step: int) -> float:
        if step < self.hold:  # the gammas' group under --gamma-warmup: held at their initial value
            return 0.0
        return warmup_poly(step, total=self.total, warmup=self.warmup)


# ---------------------------------------------------------------------------------------------------
# Checkpoints
# ---------------------------------------------------------------------------------------------------


def atomic_save(obj: dict[str, Any], path: Path) -> None:
    """``torch.save`` to a temporary file in the same folder, fsync, then ``os.replace``: a crash at any
    moment leaves either the old file or the new one, never a torn one."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "wb") as f:
            torch.save(obj, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    if hasattr(os, "O_DIRECTORY"):  # make the rename itself durable
        fd = os.open(path.parent, os.O_RDONLY | os.O_DIRECTORY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def _rng_state() -> dict[str, Any]:
    """Python, numpy and torch RNG states as tensors and numbers (weights_only-loadable)."""
    version, internal, gauss = random.getstate()
    kind, keys, pos, has_gauss, cached = np.random.get_state()
    state = {
        "python": torch.tensor(internal, dtype=torch.int64), "python_version": version,
        "python_gauss": gauss if gauss is not None else float("nan"),
        "numpy": torch.from_numpy(keys.astype(np.int64)), "numpy_pos": int(pos),
        "numpy_has_gauss": int(has_gauss), "numpy_cached": float(cached), "numpy_kind": kind,
        "torch": torch.get_rng_state(),
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def _set_rng_state(state: dict[str, Any]) -> None:
    gauss = state["python_gauss"]
    random.setstate((state["python_version"], tuple(int(v) for v in state["python"].tolist()),
                     None if math.isnan(gauss) else gauss))
    np.random.set_state((state["numpy_kind"], state["numpy"].numpy().astype(np.uint32), state["numpy_pos"],
                         state["numpy_has_gauss"], state["numpy_cached"]))
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def load_checkpoint(path: Path, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """Load a checkpoint of :func:`fit` safely (``weights_only=True``).

    Raises:
        FileNotFoundError: no file at ``path``.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no checkpoint at {path}; train first or pass --resume PATH to an existing last.pt")
    return torch.load(path, map_location=map_location, weights_only=True)


def _jsonable(value: Any) -> Any:
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, (tuple, list)):
        return [_jsonable(v) for v in value]
    return value


# ---------------------------------------------------------------------------------------------------
# The loop
# ---------------------------------------------------------------------------------------------------


class Task:
    """What a script supplies to :func:`fit`: the loss, an evaluation pass and the figures.

    Attributes:
        monitor: the metric that picks ``best.pt`` (e.g. ``"mIoU"``), and ``higher_is_better``.
        curve_metrics: the validation metrics drawn in ``figures/curves.png``.
        chance: ``{"chance_<metric>": value}``, the all-background level, once the first evaluation ran.
    """

    monitor: str = "loss"
    higher_is_better: bool = False
    curve_metrics: tuple[str, ...] = ()
    chance: dict[str, float] | None = None

    def loss(self, logits: Tensor, batch: dict[str, Any]) -> Tensor:
        """The task loss of one batch; logits ``(b, k, H, W)`` in float32."""
        raise NotImplementedError

    def evaluate(self, model: nn.Module, loader: DataLoader, runtime: Runtime) -> dict[str, Any]:
        """Metrics over this process's shard, reduced over all processes (every rank gets them)."""
        raise NotImplementedError

    def save_figures(self, model: nn.Module, dataset: Dataset, out_dir: Path, tag: str) -> list[Path]:
        """Write PNG figures (rank 0 only); return their paths."""
        return []


@dataclass
class TrainState:
    """Counters of a run: ``epoch`` (0-based, current), ``step`` (optimizer steps done), ``epoch_step``
    (steps done in the current epoch), the best monitored value and the last evaluation."""

    epoch: int = 0
    step: int = 0
    epoch_step: int = 0
    best: float | None = None
    last_metrics: dict[str, Any] = field(default_factory=dict)


def _move(batch: dict[str, Any], device: torch.device) -> dict[str, Any]:
    return {k: v.to(device, non_blocking=True) if isinstance(v, Tensor) else v for k, v in batch.items()}


def _run_config(args: argparse.Namespace, runtime: Runtime) -> dict[str, Any]:
    cfg = {k: _jsonable(getattr(args, k, None)) for k in RUN_KEYS}
    cfg["world_size"] = runtime.world_size
    return cfg


def _check_resume_config(saved: dict[str, Any], current: dict[str, Any], path: Path) -> None:
    diff = {k: (saved.get(k), v) for k, v in current.items() if saved.get(k) != v}
    if diff:
        listed = ", ".join(f"{k}: saved {a!r} vs now {b!r}" for k, (a, b) in diff.items())
        raise ValueError(f"--resume {path} was written by a different run ({listed}); pass the same flags "
                         "(only --max-steps, --out, --device, --workers and --eval-every may change)")


def fit(
    args: argparse.Namespace,
    model: nn.Module,
    train_set: Dataset,
    val_set: Dataset,
    task: Task,
    runtime: Runtime,
) -> dict[str, Any]:
    """Train ``model`` on ``train_set``, evaluating on ``val_set``; the whole run of a script.

    Args:
        args: parsed flags (see :func:`add_common_args`), with the recipe filled in: ``epochs``,
            ``batch_size``, ``lr``, ``warmup`` and ``out`` set.
        model: the unwrapped model, on CPU; it is moved and, with several processes, wrapped in DDP.
        train_set, val_set: datasets of dicts with ``views (S, 3, H, W)`` and the task's targets.
        task: the loss, evaluation and figures.
        runtime: from :func:`setup_runtime`.

    Returns:
        ``{"metrics": last evaluation, "best": best monitored value, "step": steps done, "out": folder,
        "figures": list of PNG paths}``.

    Raises:
        NonFiniteLossError: a NaN/inf loss; raised before the step is applied or anything is saved.
        ValueError: an empty training split or a ``--resume`` from a different run.
        FileNotFoundError: ``--resume`` names no file.
    """
    out = Path(args.out)
    if runtime.is_main:
        out.mkdir(parents=True, exist_ok=True)
        (out / "figures").mkdir(exist_ok=True)
    model = model.to(runtime.device)
    if runtime.distributed and runtime.device.type == "cuda":
        model = nn.SyncBatchNorm.convert_sync_batchnorm(model)
    net = (DistributedDataParallel(model, device_ids=[runtime.device.index] if runtime.device.type == "cuda" else None)
           if runtime.distributed else model)

    sampler = ResumableSampler(train_set, runtime, args.seed)
    loader_gen = torch.Generator()  # DataLoader draws worker seeds from here, not from the global RNG
    train_loader = DataLoader(train_set, batch_size=args.batch_size, sampler=sampler, num_workers=args.workers,
                              drop_last=True, generator=loader_gen, pin_memory=runtime.device.type == "cuda",
                              persistent_workers=False)
    val_loader = DataLoader(val_set, batch_size=1, sampler=ShardSampler(len(val_set), runtime),
                            num_workers=args.workers, generator=torch.Generator())
    iters = len(sampler.base) // args.batch_size  # per rank: DistributedSampler pads to ceil(N / world)
    if iters == 0:
        raise ValueError(f"the training split has {len(train_set)} samples, fewer than --batch-size "
                         f"{args.batch_size} x {runtime.world_size} processes; lower --batch-size")
    total = args.epochs * iters
    stop = min(total, args.max_steps) if args.max_steps else total

    optimizer = build_optimizer(model, lr=args.lr, weight_decay=args.weight_decay, gamma_lr_mult=args.gamma_lr_mult)
    hold = getattr(args, "gamma_warmup", 0) or 0
    scheduler = torch.optim.lr_scheduler.LambdaLR(
        optimizer, [_PolyFactor(total, args.warmup, hold if g["name"] == "gamma" else 0) for g in optimizer.param_groups])
    scaler = torch.amp.GradScaler(runtime.device.type, enabled=runtime.amp_dtype == torch.float16)
    state = TrainState()
    config = _run_config(args, runtime)

    if args.resume:
        path = out / "last.pt" if args.resume == "auto" else Path(args.resume)
        ckpt = load_checkpoint(path, runtime.device)
        _check_resume_config(ckpt["config"], config, path)
        model.load_state_dict(ckpt["model"])
        optimizer.load_state_dict(ckpt["optimizer"])
        scheduler.load_state_dict(ckpt["scheduler"])
        scaler.load_state_dict(ckpt["scaler"])
        _set_rng_state(ckpt["rng"])
        if runtime.rank > 0:  # ranks differ in dropout; rank 0's state was saved
            torch.manual_seed(args.seed * 1000 + runtime.rank + ckpt["step"])
        state = TrainState(ckpt["epoch"], ckpt["step"], ckpt["epoch_step"], ckpt.get("best"), ckpt.get("metrics", {}))
        if runtime.is_main:
            print(f"resumed from {path}: epoch {state.epoch + 1}, step {state.step}/{total}")
    elif runtime.rank > 0:
        torch.manual_seed(args.seed * 1000 + runtime.rank)

    def checkpoint() -> dict[str, Any]:
        return {
            "model": model.state_dict(), "optimizer": optimizer.state_dict(), "scheduler": scheduler.state_dict(),
            "scaler": scaler.state_dict(), "rng": _rng_state(), "epoch": state.epoch, "step": state.step,
            "epoch_step": state.epoch_step, "best": state.best, "metrics": _scalars(state.last_metrics),
            "config": config, "monitor": task.monitor,
        }

    figures: list[Path] = []
    record: dict[str, Any] = {}
    while state.step < stop:
        sampler.set_epoch(state.epoch, skip=state.epoch_step * args.batch_size)
        loader_gen.manual_seed(args.seed * 100003 + state.epoch)
        net.train()
        sums = {"loss": 0.0, "task": 0.0, "reg": 0.0}
        grads = GradientLog(model)
        n, t0 = 0, time.time()
        bar = tqdm(total=iters, initial=state.epoch_step, desc=f"epoch {state.epoch + 1}/{args.epochs}",
                   disable=not runtime.is_main, dynamic_ncols=True, leave=False)
        for batch in train_loader:
            batch = _move(batch, runtime.device)
            with runtime.autocast():
                output = net(batch["views"])
            task_loss = task.loss(output.logits.float(), batch)
            loss = task_loss + output.reg_loss.float()
            _check_finite(loss, state, iters, out, runtime)
            optimizer.zero_grad(set_to_none=True)
            scaler.scale(loss).backward()
            grads.add(scaler.get_scale() if scaler.is_enabled() else 1.0)
            if args.clip_grad > 0:
                scaler.unscale_(optimizer)
                nn.utils.clip_grad_norm_(model.parameters(), args.clip_grad)
            scaler.step(optimizer)
            scaler.update()
            scheduler.step()
            state.step += 1
            state.epoch_step += 1
            n += 1
            sums["loss"] += float(loss.detach())
            sums["task"] += float(task_loss.detach())
            sums["reg"] += float(output.reg_loss.detach())
            bar.update(1)
            bar.set_postfix(loss=f"{sums['loss'] / n:.4f}", lr=f"{optimizer.param_groups[0]['lr']:.2e}")
            if state.step >= stop:
                break
        bar.close()
        epoch_done = state.epoch_step >= iters
        last = state.step >= stop
        record = {"epoch": state.epoch + 1, "step": state.step, "complete_epoch": epoch_done,
                  "lr": optimizer.param_groups[0]["lr"], "train_loss": _mean(sums["loss"], n, runtime),
                  "task_loss": _mean(sums["task"], n, runtime), "reg_loss": _mean(sums["reg"], n, runtime),
                  "gammas": model.gammas() if hasattr(model, "gammas") else None, **grads.summary(),
                  "epoch_time_s": round(time.time() - t0, 2)}
        if last or (epoch_done and (state.epoch + 1) % args.eval_every == 0):
            state.last_metrics = task.evaluate(model, val_loader, runtime)
            record.update(_scalars(state.last_metrics))
            if runtime.is_main and getattr(args, "num_figures", 1) > 0:
                figures = task.save_figures(model, val_set, out / "figures", f"epoch{state.epoch + 1:03d}")
        if epoch_done:
            state.epoch += 1
            state.epoch_step = 0
        if runtime.is_main:
            value = record.get(task.monitor)
            improved = value is not None and (state.best is None or (
                value > state.best if task.higher_is_better else value < state.best))
            if improved:
                state.best = float(value)
            ckpt = checkpoint()
            atomic_save(ckpt, out / "last.pt")
            if improved:
                atomic_save(ckpt, out / "best.pt")
            with open(out / "metrics.jsonl", "a") as f:
                f.write(json.dumps(record) + "\n")
            if "epoch" in record and any(k in record for k in task.curve_metrics):
                figures = [p for p in figures if p.name != "curves.png"] + [save_curves_figure(
                    out / "figures" / "curves.png", read_metrics(out / "metrics.jsonl"), task.curve_metrics,
                    task.chance)]
            shown = {k: round(v, 4) for k, v in record.items() if isinstance(v, float)}
            tqdm.write(f"epoch {record['epoch']} step {state.step}: {shown}")
        runtime.barrier()
    return {"metrics": state.last_metrics, "best": state.best, "step": state.step, "out": out,
            "figures": figures, "record": record}


class GradientLog:
    """Per-epoch means of the gradient norms that explain gamma's dynamics.

    ``summary()`` gives ``grad_norm`` (all parameters), ``fopasm_grad_norm`` (per stage: the FoP-ASM
    block's parameters other than gamma; with gamma = 0 they get no gradient at all) and ``gamma_grad``
    (per stage: |dL/d gamma|), unscaled by the AMP loss scale, measured before any clipping; stages
    without a block give None; only ``grad_norm`` for a model without ``fopasm`` blocks.
    """

    def __init__(self, model: nn.Module) -> None:
        blocks = getattr(model, "fopasm", None)
        self.params = [p for p in model.parameters() if p.requires_grad]
        self.blocks = {int(k): b for k, b in blocks.items()} if isinstance(blocks, nn.ModuleDict) else {}
        self.sums = {"grad_norm": 0.0, **{f"{k}.{i}": 0.0 for i in self.blocks for k in ("block", "gamma")}}
        self.n = 0

    @staticmethod
    def _norm(params: Sequence[nn.Parameter]) -> float:
        norms = [p.grad.detach().float().norm() for p in params if p.grad is not None]
        return float(torch.linalg.vector_norm(torch.stack(norms))) if norms else 0.0

    def add(self, scale: float) -> None:
        """Record this step's gradients (call after ``backward``; ``scale`` is the AMP loss scale)."""
        self.n += 1
        self.sums["grad_norm"] += self._norm(self.params) / scale
        for i, block in self.blocks.items():
            gamma = block.gamma
            self.sums[f"block.{i}"] += self._norm([p for p in block.parameters() if p is not gamma]) / scale
            self.sums[f"gamma.{i}"] += (abs(float(gamma.grad)) if gamma.grad is not None else 0.0) / scale

    def summary(self) -> dict[str, Any]:
        if self.n == 0:
            return {}
        mean = {k: v / self.n for k, v in self.sums.items()}
        if not self.blocks:
            return {"grad_norm": mean["grad_norm"]}
        return {"grad_norm": mean["grad_norm"],
                **{key: [mean[f"{part}.{i}"] if i in self.blocks else None for i in range(4)]
                   for key, part in (("fopasm_grad_norm", "block"), ("gamma_grad", "gamma"))}}


def _check_finite(loss: Tensor, state: TrainState, iters: int, out: Path, runtime: Runtime) -> None:
    bad = (~torch.isfinite(loss.detach())).to(torch.float32).reshape(1)
    if runtime.distributed:  # every rank must stop together, or the others hang in the next all-reduce
        dist.all_reduce(bad, op=dist.ReduceOp.MAX)
    if bad.item() > 0:
        raise NonFiniteLossError(
            f"non-finite loss ({float(loss.detach())}) at step {state.step + 1} (epoch {state.epoch + 1}, "
            f"batch {state.epoch_step + 1} of {iters}); the step was not applied and {out / 'last.pt'} "
            "was left as it was. Lower --lr, add --clip-grad, or turn --amp off")


def _mean(total: float, n: int, runtime: Runtime) -> float:
    pair = torch.tensor([total, float(n)], dtype=torch.float64)
    if runtime.distributed:
        dist.all_reduce(pair)
    return float(pair[0] / pair[1].clamp_min(1))


def _scalars(metrics: dict[str, Any]) -> dict[str, Any]:
    """The JSON- and weights_only-friendly part of a metrics dict (numbers and lists of numbers); NaN
    (an absent class) becomes None so metrics.jsonl stays strict JSON."""

    def clean(v: Any) -> Any:
        if isinstance(v, float) and not math.isfinite(v):
            return None
        return [clean(x) for x in v] if isinstance(v, list) else v

    return {k: clean(v) for k, v in metrics.items() if isinstance(v, (int, float, str, list))}


def format_metrics(metrics: dict[str, Any], keys: Sequence[str]) -> str:
    """``"mIoU 71.20 | mAcc 80.12"`` for the keys present."""
    return " | ".join(f"{k} {metrics[k]:.4g}" for k in keys if k in metrics)


# ---------------------------------------------------------------------------------------------------
# Pieces both scripts use around fit()
# ---------------------------------------------------------------------------------------------------


def build_model(args: argparse.Namespace, task: str, num_views: int, num_classes: int | None,
                **fopasm_options: Any) -> nn.Module:
    """LFX, CMNeXt (``--model cmnext``: FoP-ASM off) or MiT alone (``--model center``) from the flags.

    ``--released-cmnext`` builds DELIVER's released code (``bug_compat=True, camera_norm_eps=1e-5``);
    ``fopasm_options`` (e.g. ``marker=False``, ``fopasm_stages=...``: the ablations) go to ``build_lfx``
    with ``--model lfx``.

    Raises:
        FileNotFoundError: ``--pretrained`` names no file.
    """
    from .models import build_lfx

    options = ({"gamma_init": args.gamma_init, "reg_weight": args.reg_weight, **fopasm_options}
               if args.model == "lfx" else {})
    released = bool(getattr(args, "released_cmnext", False))
    return build_lfx(task, args.variant, num_views=num_views, num_classes=num_classes, fopasm=args.model == "lfx",
                     center_only=args.model == "center", bug_compat=released,
                     camera_norm_eps=1e-5 if released else None,
                     pretrained=None if args.pretrained is None else str(args.pretrained), **options)


def synthetic_root(args: argparse.Namespace, runtime: Runtime, layout: str, splits: dict[str, int],
                   size: tuple[int, int], writer: Any, tag: str = "") -> Path:
    """A rendered synthetic set, cached under ``--data-cache`` (default ``<out>/../data``) by its parameters.

    Rank 0 renders into a temporary folder and renames it into place, so an interrupted render is never
    mistaken for a finished one; the other ranks wait at a barrier.

    Args:
        layout: ``"urbanlf"`` or ``"dutlf"``, part of the cache key.
        splits: samples per split.
        size: ``(H, W)`` of the views.
        writer: ``lfx.synthetic.write_urbanlf`` or ``write_dutlf``, called as ``writer(root, splits, size, seed)``.
        tag: the writer's other settings (e.g. ``"types2"``), part of the cache key with the renderer's
            ``RENDER_VERSION``, so a changed setting never reuses a stale set.

    Returns:
        The dataset root.
    """
    cache = Path(args.data_cache) if args.data_cache else Path(args.out).resolve().parent / "data"
    counts = "-".join(f"{k}{v}" for k, v in splits.items())
    extra = f"-{tag}" if tag else ""
    root = cache / f"{layout}-syn-v{RENDER_VERSION}-{size[0]}x{size[1]}-{counts}{extra}-seed{args.data_seed}"
    if runtime.is_main and not root.is_dir():
        cache.mkdir(parents=True, exist_ok=True)
        tmp = cache / f".{root.name}.{os.getpid()}.tmp"
        t0 = time.time()
        print(f"rendering a synthetic {layout} set ({counts}, {size[0]}x{size[1]}) to {root} ...", flush=True)
        writer(tmp, splits, size, args.data_seed)
        os.replace(tmp, root)
        print(f"rendered in {time.time() - t0:.1f} s", flush=True)
    runtime.barrier()
    return root


def scene_tag(scene: dict[str, Any]) -> str:
    """A short, stable cache-key part for a synthetic scene's settings (a hash of their repr)."""
    return "s" + hashlib.sha1(repr(sorted(scene.items())).encode()).hexdigest()[:8]


def check_args(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """Flag checks both scripts share, before anything is read or written (``parser.error``: exit 2)."""
    if args.data_root is not None and not Path(args.data_root).is_dir():
        what = "is a file" if Path(args.data_root).exists() else "does not exist"
        parser.error(f"--data-root {args.data_root} {what}; expected the dataset's root folder")
    if args.pretrained is not None and not Path(args.pretrained).exists():
        parser.error(f"--pretrained {args.pretrained} does not exist; expected a MiT checkpoint (mit_b2.pth, a "
                     "transformers file or save_pretrained folder)")
    if args.resume not in (None, "auto") and not Path(args.resume).is_file():
        parser.error(f"--resume {args.resume} is not a file; expected a last.pt/best.pt of an earlier run")
    for name in ("epochs", "batch_size", "eval_every", "num_samples", "max_steps"):
        value = getattr(args, name, None)
        if value is not None and value < 1:
            parser.error(f"--{name.replace('_', '-')} must be >= 1, got {value}")
    if args.lr is not None and not args.lr > 0:
        parser.error(f"--lr must be > 0, got {args.lr}")
    if args.model != "lfx" and (args.gamma_init != 0.0 or args.reg_weight != 1.0):
        parser.error(f"--gamma-init and --reg-weight set FoP-ASM, which --model {args.model} does not have")


def tag_title(tag: str) -> str:
    """``"epoch007"`` -> ``"after epoch 7"`` (figure titles); other tags as they are."""
    return f"after epoch {int(tag[5:])}" if tag.startswith("epoch") and tag[5:].isdigit() else tag


def figure_view(dataset: Dataset) -> tuple[int, str]:
    """Which auxiliary input the figures show (its index among the views, >= 1) and its name: the view
    farthest from the center (largest parallax), or the first focal slice."""
    base = getattr(dataset, "dataset", dataset)  # through wrappers such as NativeMasks
    coords = getattr(base, "coords", None)
    if getattr(base, "representation", "sai") == "fs" or not coords or len(coords) < 2:
        return 1, "focal slice 1" if getattr(base, "representation", "sai") == "fs" else "aux view 1"
    (cu, cv) = coords[0]
    far = max(range(1, len(coords)), key=lambda i: (abs(coords[i][0] - cu) + abs(coords[i][1] - cv), -i))
    u, v = coords[far]
    return far, f"view ({u + 1},{v + 1})"


def write_summary(result: dict[str, Any], keys: Sequence[str], chance: dict[str, Any] | None,
                  seconds: float, **extra: Any) -> dict[str, Any]:
    """Write ``<out>/summary.json``: the final metrics ``keys``, the all-background ``chance_*`` levels on
    the same split, ``steps`` and ``seconds`` (the whole run), and ``extra`` (e.g. the model); return it."""
    metrics = result["metrics"]
    summary = {k: metrics.get(k) for k in keys}
    summary.update(chance or {})
    summary.update({"steps": result["step"], "seconds": round(seconds, 1), "best": result["best"], **extra})
    summary = _scalars(summary)
    path = Path(result["out"]) / "summary.json"
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(summary, indent=2) + "\n")
    os.replace(tmp, path)
    return summary


def report(result: dict[str, Any], keys: Sequence[str], chance: dict[str, Any] | None = None) -> str:
    """The closing lines a script prints: final metrics, the chance level and where the files are."""
    out = Path(result["out"])
    lines = [f"final ({result['step']} steps): {format_metrics(result['metrics'], keys)}"]
    if chance:
        lines.append("chance level: " + format_metrics(chance, list(chance)))
    lines.append(f"checkpoints: {out / 'last.pt'}, {out / 'best.pt'} (best {result['best']})")
    lines.append(f"metrics: {out / 'metrics.jsonl'}, summary: {out / 'summary.json'}")
    lines.append("figures: " + (", ".join(str(p) for p in result["figures"]) or "none"))
    return "\n".join(lines)
