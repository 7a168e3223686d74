"""``--dry-run`` and ``--fit-memory`` of the training scripts: the memory a training step needs, before any data.

``--dry-run [auto|cuda|cpu]`` prints :func:`lfx.memory.estimate_training_memory` for the model, views, batch
and crop the other flags give, with what it does not model; ``--fit-memory GIB`` with it searches for what fits
in ``GIB`` per process: the largest ``--batch-size`` at these views, and each ``--views`` set's
(``train_lfx_urbanlf.py``) or view count's (``train_lfx_dutlf.py``) peak at this batch. Each estimate runs two training steps on the meta device (seconds each).
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
from typing import Any

import torch
from torch import Tensor

from fopasm import FoPASM

from .memory import MemoryEstimate, estimate_training_memory, gib

__all__ = ["dry_run", "largest_batch"]


def largest_batch(peak_of: Callable[[int], int], budget: int) -> int:
    """The largest batch ``b >= 1`` with ``peak_of(b) <= budget``, 0 if none; ``peak_of`` non-decreasing.

    Memory grows with the batch as a straight line to within the allocator's rounding, so the line through
    batches 1 and 2 predicts the answer: ``peak_of`` there and one above tells, in four calls. Otherwise a
    doubling search from the last batch that fits finds one that does not, and bisection the boundary.
    """
    p1 = peak_of(1)
    if p1 > budget:
        return 0
    slope = max(peak_of(2) - p1, 1)
    guess = max(1, 1 + (budget - p1) // slope)
    lo, hi = (guess, None) if peak_of(guess) <= budget else (1, guess)  # peak_of(lo) fits, peak_of(hi) does not
    step = 1
    while hi is None:
        if peak_of(lo + step) <= budget:
            lo, step = lo + step, 2 * step
        else:
            hi = lo + step
    while hi - lo > 1:
        mid = (lo + hi) // 2
        lo, hi = (mid, hi) if peak_of(mid) <= budget else (lo, mid)
    return lo


class _Estimates:
    """Estimates of one script's training step at any view count, batch and block checkpointing, each once."""

    def __init__(self, args: argparse.Namespace, task: str, num_classes: int | None,
                 loss: Callable[[Tensor, dict], Tensor], target_key: str, target_dtype: torch.dtype, device: str):
        self.args, self.task, self.num_classes, self.device = args, task, num_classes, device
        self.loss = lambda out, y: loss(out.logits.float(), {target_key: y}) + out.reg_loss.float()
        self.target_dtype = target_dtype
        self._models: dict[int, torch.nn.Module] = {}
        self._cache: dict[tuple[int, int, bool], MemoryEstimate] = {}

    def model(self, num_views: int) -> torch.nn.Module:
        if num_views not in self._models:
            from .engine import build_model

            # --pretrained is not read: the weights' values do not change the memory
            self._models[num_views] = build_model(argparse.Namespace(**{**vars(self.args), "pretrained": None}),
                                                  self.task, num_views=num_views, num_classes=self.num_classes)
        return self._models[num_views]

    def __call__(self, num_views: int, batch: int, checkpoint: bool | None = None) -> MemoryEstimate:
        from .optim import build_optimizer

        args, model = self.args, self.model(num_views)
        checkpoint = bool(args.checkpoint_blocks) if checkpoint is None else checkpoint
        key = (num_views, batch, checkpoint)
        if key not in self._cache:
            for block in (m for m in model.modules() if isinstance(m, FoPASM)):
                block.checkpoint = checkpoint
            self._cache[key] = estimate_training_memory(
                model, (batch, num_views, 3, *args.size), self.loss, target_dtype=self.target_dtype,
                device=self.device,
                # AdamW's loop on the meta device, which has no fused kernel: the step comes after backward has
                # freed the activations, so its per-parameter temporaries are not at the peak
                optimizer=lambda m: build_optimizer(m, lr=args.lr, weight_decay=args.weight_decay,
                                                    gamma_lr_mult=args.gamma_lr_mult, fused=False))
        return self._cache[key]


def dry_run(args: argparse.Namespace, task: str, num_views: int, num_classes: int | None,
            loss: Callable[[Tensor, dict], Tensor], target_key: str, target_dtype: torch.dtype,
            view_sets: dict[str, int] | None = None) -> dict[str, Any]:
    """A training script's ``--dry-run`` (and ``--fit-memory``): the estimate for its flags, printed.

    ``loss(logits, batch)`` is the task's loss on float32 logits and a batch holding ``target_key`` (of
    ``target_dtype``); the step adds the model's ``reg_loss``, as training does. ``view_sets``: the script's
    ``--views`` choices and their view counts, for ``--fit-memory``.

    Returns ``{"estimate": MemoryEstimate, "max_batch": int or None, "view_sets": {name: peak bytes} or None}``
    (the last two with ``--fit-memory``).
    """
    device = args.dry_run
    if device == "auto":
        device = "cuda" if args.device.startswith("cuda") or (args.device == "auto" and torch.cuda.is_available()) else "cpu"
    estimate = _Estimates(args, task, num_classes, loss, target_key, target_dtype, device)
    (h, w), batch = args.size, args.batch_size
    est = estimate(num_views, batch)
    print(f"dry run: {args.model} MiT-{args.variant}, {num_views} views, batch {batch} of {h}x{w} per "
          f"process, estimated on the meta device for {device} (lfx/memory.py):")
    print(est.report())
    notes = []
    if device == "cuda" and args.model == "lfx" and not args.checkpoint_blocks:  # (the CPU's Functions keep less)
        saved = est.peak - estimate(num_views, batch, checkpoint=True).peak
        notes.append(f"--checkpoint-blocks would keep {gib(saved)} less ({saved / est.peak:.1%}; the blocks "
                     "recomputed in backward)")
    if device == "cpu" and args.model == "lfx":
        notes.append("on the CPU the fused FoP-ASM Functions keep the views' residuals factored, a little less "
                     "(2% less for MiT-B0 at 64x64): the estimate is an upper bound there")
    if args.amp != "off":
        notes.append(f"--amp {args.amp} is not modelled: the estimate is for float32 (autocast keeps lower-precision "
                     "activations and cast copies of the weights)")
    if getattr(args, "compile", None):
        notes.append("--compile is not modelled: the estimate is for eager mode")
    if getattr(args, "accumulate", 1) > 1:
        notes.append(f"--accumulate {args.accumulate} does not change it: each batch's activations are freed in its backward")
    notes.append("under torchrun each process holds this, and up to the gradients' size more: DDP's all-reduce buckets, "
                 "which hold the gradients (as views) through the whole step")
    print("\n".join(f"  note: {n}" for n in notes), flush=True)
    result: dict[str, Any] = {"estimate": est, "max_batch": None, "view_sets": None}
    if args.fit_memory is None:
        return result
    budget = int(args.fit_memory * 2**30)
    print(f"fit in {gib(budget)} per process (what max_memory_allocated counts: leave room for the CUDA context, "
          "about 0.5 GiB, and fragmentation):", flush=True)
    best = result["max_batch"] = largest_batch(lambda b: estimate(num_views, b).peak, budget)
    if best:
        over = estimate(num_views, best + 1).peak
        print(f"  largest --batch-size at {num_views} views: {best} ({gib(estimate(num_views, best).peak)}; "
              f"{best + 1}: {gib(over)})", flush=True)
    else:
        print(f"  no --batch-size fits at {num_views} views: 1 needs {gib(estimate(num_views, 1).peak)}", flush=True)
    if view_sets and args.model != "center":  # (MiT alone reads the center view only)
        view_sets = {name: count for name, count in view_sets.items() if count >= 2}  # a light field: 2 or more
        result["view_sets"] = {}
        print(f"  --views choices at batch {batch}:", flush=True)
        ordered = sorted(view_sets.items(), key=lambda kv: kv[1])
        for i, (name, count) in enumerate(ordered):
            peak = result["view_sets"][name] = estimate(count, batch).peak
            print(f"    {name:<10} {count:>3} views  {gib(peak):>10}  {'fits' if peak <= budget else 'does not fit'}",
                  flush=True)
            if peak > budget and i + 1 < len(ordered):  # more views need more
                print(f"    (not estimated: {', '.join(n for n, _ in ordered[i + 1:])}, with more views)", flush=True)
                break
    return result
