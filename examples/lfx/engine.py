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
import contextlib
import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from torch import Tensor, nn
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import DataLoader, Dataset
from tqdm.auto import tqdm

from .checkpoint import (
    _check_resume_config,
    _rng_state,
    _run_config,
    _set_rng_state,
    atomic_save,
    inference_config,
    load_checkpoint,
)
from .cli import add_common_args, check_args
from .errors import NonFiniteLossError
from .figures import (
    read_metrics,
    save_curves_figure,
    save_model_markers,
    save_prediction_figure,
    view_difference,
)
from .gradlog import GradientLog
from .optim import _PolyFactor, build_optimizer, warmup_poly
from .outputs import _scalars, figure_view, format_metrics, report, tag_title, write_summary
from .runtime import (
    ResumableSampler,
    Runtime,
    ShardSampler,
    broadcast_buffers,
    setup_runtime,
    start_epoch,
    train_loader,
)
from .synthetic_cache import scene_tag, synthetic_root

# The scripts' helpers live in small modules (cli, runtime, optim, checkpoint, outputs, gradlog,
# synthetic_cache); they are re-exported here so ``from lfx import engine`` reaches all of them.
__all__ = [
    "NonFiniteLossError",
    "ResumableSampler",
    "Runtime",
    "ShardSampler",
    "Task",
    "TrainState",
    "add_common_args",
    "atomic_save",
    "build_model",
    "build_optimizer",
    "check_args",
    "figure_view",
    "fit",
    "format_metrics",
    "inference_config",
    "load_checkpoint",
    "report",
    "scene_tag",
    "setup_runtime",
    "start_epoch",
    "steps_per_epoch",
    "synthetic_root",
    "tag_title",
    "train_loader",
    "warmup_poly",
    "write_summary",
]

# ---------------------------------------------------------------------------------------------------
# The loop
# ---------------------------------------------------------------------------------------------------


class Task:
    """What a script supplies to :func:`fit`: the loss, an evaluation pass and the figures.

    Attributes:
        monitor: the metric that picks ``best.pt`` (e.g. ``"mIoU"``), and ``higher_is_better``.
        curve_metrics: the validation metrics drawn in ``figures/curves.png``; ``eval_split`` names the
            evaluated split there.
        chance: ``{"chance_<metric>": value}``, the all-background level, once the first evaluation ran.
    """

    monitor: str = "loss"
    higher_is_better: bool = False
    curve_metrics: tuple[str, ...] = ()
    eval_split: str = "validation"
    chance: dict[str, float] | None = None

    def loss(self, logits: Tensor, batch: dict[str, Any]) -> Tensor:
        """The task loss of one batch; logits ``(b, k, H, W)`` in float32."""
        raise NotImplementedError

    def evaluate(self, model: nn.Module, loader: DataLoader, runtime: Runtime) -> dict[str, Any]:
        """Metrics over this process's shard, reduced over all processes (every rank gets them)."""
        raise NotImplementedError

    #: for the default :meth:`save_figures`: the samples' ground-truth key, ``"seg"`` or ``"sod"``, and how many
    target_key: str = "label"
    figure_task: str = "seg"
    num_figures: int = 4

    def figure_prediction(self, logits: Tensor) -> np.ndarray:
        """One sample's logits ``(k, H, W)`` as the map the prediction figure draws ``(H, W)``."""
        raise NotImplementedError

    def figure_options(self) -> dict[str, Any]:
        """Extra :func:`lfx.figures.save_prediction_figure` options (e.g. the class names)."""
        return {}

    @torch.no_grad()
    def save_figures(self, model: nn.Module, dataset: Dataset, out_dir: Path, tag: str) -> list[Path]:
        """Write the prediction and marker figures of the first ``num_figures`` samples (rank 0 only)."""
        model.eval()
        device = next(model.parameters()).device
        samples = [dataset[i] for i in range(min(self.num_figures, len(dataset)))]
        preds = [self.figure_prediction(model(s["views"][None].to(device), need_loss=False).logits[0]) for s in samples]
        targets = [s[self.target_key].numpy() for s in samples]
        aux, view_name = figure_view(dataset)
        paths = [save_prediction_figure(
            out_dir / f"predictions_{tag}.png", [s["views"][0] for s in samples], targets, preds,
            task=self.figure_task, diffs=[view_difference(s["views"][0], s["views"][aux]) for s in samples],
            diff_title=f"|{view_name} - center|", names=[s["name"] for s in samples],
            title=f"{self.eval_split} predictions, {tag_title(tag)}", **self.figure_options())]
        markers = save_model_markers(model, samples[0]["views"].to(device), out_dir / f"markers_{tag}.png",
                                     targets[0], view=aux - 1, view_name=view_name)
        return paths + ([markers] if markers else [])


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


def fit(
    args: argparse.Namespace,
    model: nn.Module,
    train_set: Dataset,
    val_set: Dataset,
    task: Task,
    runtime: Runtime,
    inference: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Train ``model`` on ``train_set``, evaluating on ``val_set``; the whole run of a script.

    Args:
        args: parsed flags (see :func:`add_common_args`), with the recipe filled in: ``epochs``,
            ``batch_size``, ``lr``, ``warmup`` and ``out`` set; ``accumulate`` (default 1) and ``compile``
            (default None) where present.
        model: the unwrapped model, on CPU; it is moved and, with several processes, wrapped in DDP.
        train_set, val_set: datasets of dicts with ``views (S, 3, H, W)`` and the task's targets.
        task: the loss, evaluation and figures.
        runtime: from :func:`setup_runtime`.
        inference: what the model takes (:func:`inference_config`), stored in the checkpoints' config
            under ``"inference"`` for ``predict_lfx.py``; not compared on ``--resume``.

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
    # the gradients as views of DDP's all-reduce buckets: one copy of them per process, not two
    net = (DistributedDataParallel(model, device_ids=[runtime.device.index] if runtime.device.type == "cuda" else None,
                                   gradient_as_bucket_view=True)
           if runtime.distributed else model)
    if getattr(args, "compile", None):  # the training steps only; evaluation, figures and checkpoints use `model`
        net = torch.compile(net, backend=args.compile)
        if runtime.is_main:
            print(f"training through torch.compile (backend {args.compile}): the first step compiles the model")

    train = train_loader(train_set, runtime, args.seed, args.batch_size, args.workers)
    sampler = train.sampler
    val_loader = DataLoader(val_set, batch_size=1, sampler=ShardSampler(len(val_set), runtime),
                            num_workers=args.workers, generator=torch.Generator())
    accumulate = _accumulate(args)
    per_step = args.batch_size * accumulate  # samples per optimizer step per rank
    iters = len(sampler.base) // per_step  # optimizer steps per epoch; DistributedSampler pads to ceil(N / world)
    if iters == 0:
        raise ValueError(f"the training split has {len(train_set)} samples, fewer than --batch-size "
                         f"{args.batch_size} x --accumulate {accumulate} x {runtime.world_size} processes; lower "
                         "--batch-size or --accumulate")
    total = args.epochs * iters
    stop = min(total, args.max_steps) if args.max_steps else total

    optimizer = build_optimizer(model, lr=args.lr, weight_decay=args.weight_decay, gamma_lr_mult=args.gamma_lr_mult)
    hold = getattr(args, "gamma_warmup", 0) or 0
    scheduler = torch.optim.lr_scheduler.LambdaLR(
        optimizer, [_PolyFactor(total, args.warmup, hold if g["name"] == "gamma" else 0) for g in optimizer.param_groups])
    scaler = torch.amp.GradScaler(runtime.device.type, enabled=runtime.amp_dtype == torch.float16)
    state = TrainState()
    config = _run_config(args, runtime)
    if inference is not None:
        config["inference"] = inference

    if args.resume:
        path = out / "last.pt" if args.resume == "auto" else Path(args.resume)
        ckpt = load_checkpoint(path, runtime.device)
        _check_resume_config(ckpt["config"], _run_config(args, runtime), path)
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
        start_epoch(train, runtime, args.seed, state.epoch, skip=state.epoch_step * per_step)
        net.train()
        sums = {"loss": 0.0, "task": 0.0, "reg": 0.0}
        grads = GradientLog(model)
        n, t0 = 0, time.time()
        bar = tqdm(total=iters, initial=state.epoch_step, desc=f"epoch {state.epoch + 1}/{args.epochs}",
                   disable=not runtime.is_main, dynamic_ncols=True, leave=False)
        for micro, batch in enumerate(train):
            first_micro, last_micro = micro % accumulate == 0, micro % accumulate == accumulate - 1
            if first_micro and state.epoch_step >= iters:
                break  # the epoch's last batches, fewer than --accumulate: no step of their own
            batch = _move(batch, runtime.device)
            # DDP averages the gradients once per step, in the backward of its last batch (under --compile the
            # compiled DDP module synchronises in every batch's backward: the same sum, more communication)
            sync = contextlib.nullcontext() if last_micro or not isinstance(net, DistributedDataParallel) else net.no_sync()
            with sync:
                with runtime.autocast():
                    output = net(batch["views"])
                task_loss = task.loss(output.logits.float(), batch)
                loss = task_loss + output.reg_loss.float()
                _check_finite(loss, state, iters, out, runtime)
                if first_micro:
                    optimizer.zero_grad(set_to_none=True)
                # the mean of the step's batch losses: what one batch --accumulate times as large gives (but for
                # BatchNorm's statistics and a loss averaged over unequal numbers of labelled pixels)
                scaler.scale(loss / accumulate if accumulate > 1 else loss).backward()
            n += 1
            sums["loss"] += float(loss.detach())
            sums["task"] += float(task_loss.detach())
            sums["reg"] += float(output.reg_loss.detach())
            if not last_micro:
                continue
            grads.add(scaler.get_scale() if scaler.is_enabled() else 1.0)
            if args.clip_grad > 0:
                scaler.unscale_(optimizer)
                nn.utils.clip_grad_norm_(model.parameters(), args.clip_grad)
            scaler.step(optimizer)
            scaler.update()
            scheduler.step()
            state.step += 1
            state.epoch_step += 1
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
            if runtime.distributed:
                broadcast_buffers(model)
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
                    task.chance, split=task.eval_split)]
            shown = {k: round(v, 4) for k, v in record.items() if isinstance(v, float)}
            tqdm.write(f"epoch {record['epoch']} step {state.step}: {shown}")
        runtime.barrier()
    return {"metrics": state.last_metrics, "best": state.best, "step": state.step, "out": out,
            "figures": figures, "record": record}


def steps_per_epoch(num_samples: int, args: argparse.Namespace, runtime: Runtime) -> int:
    """Optimizer steps per process in an epoch of ``num_samples`` (at least 1): a recipe's warm-up in epochs, in steps."""
    return max(1, num_samples // runtime.world_size // (args.batch_size * _accumulate(args)))


def _accumulate(args: argparse.Namespace) -> int:
    """Batches per optimizer step: ``--accumulate``, 1 where a caller's flags have none."""
    return getattr(args, "accumulate", 1) or 1


def _check_finite(loss: Tensor, state: TrainState, iters: int, out: Path, runtime: Runtime) -> None:
    bad = (~torch.isfinite(loss.detach())).to(torch.float32).reshape(1)
    if runtime.distributed:  # every rank must stop together, or the others hang in the next all-reduce
        dist.all_reduce(bad, op=dist.ReduceOp.MAX)
    if bad.item() > 0:
        raise NonFiniteLossError(
            f"non-finite loss ({float(loss.detach())}) at step {state.step + 1} (epoch {state.epoch + 1}, "
            f"its step {state.epoch_step + 1} of {iters}); the step was not applied and {out / 'last.pt'} "
            "was left as it was. Lower --lr, add --clip-grad, or turn --amp off")


def _mean(total: float, n: int, runtime: Runtime) -> float:
    pair = torch.tensor([total, float(n)], dtype=torch.float64)
    if runtime.distributed:
        dist.all_reduce(pair)
    return float(pair[0] / pair[1].clamp_min(1))


# ---------------------------------------------------------------------------------------------------
# Pieces both scripts use around fit()
# ---------------------------------------------------------------------------------------------------


def build_model(args: argparse.Namespace, task: str, num_views: int, num_classes: int | None,
                **fopasm_options: Any) -> nn.Module:
    """LFX, CMNeXt (``--model cmnext``: FoP-ASM off) or MiT alone (``--model center``) from the flags.

    ``--released-cmnext`` builds DELIVER's released code (``bug_compat=True, camera_norm_eps=1e-5``);
    ``fopasm_options`` (e.g. ``marker=False``, ``fopasm_stages=...``: the ablations) go to ``build_lfx``
    with ``--model lfx``, and ``--checkpoint-blocks`` builds its blocks with ``checkpoint=True``.

    Raises:
        FileNotFoundError: ``--pretrained`` names no file.
    """
    from .models import build_lfx

    options = ({"gamma_init": args.gamma_init, "reg_weight": args.reg_weight, **fopasm_options}
               if args.model == "lfx" else {})
    if args.model == "lfx" and getattr(args, "checkpoint_blocks", False):
        options["checkpoint"] = True
    released = bool(getattr(args, "released_cmnext", False))
    return build_lfx(task, args.variant, num_views=num_views, num_classes=num_classes, fopasm=args.model == "lfx",
                     center_only=args.model == "center", bug_compat=released,
                     camera_norm_eps=1e-5 if released else None,
                     pretrained=None if args.pretrained is None else str(args.pretrained), **options)
