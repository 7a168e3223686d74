"""AdamW without weight decay on 1-D parameters (FoP-ASM's gammas in a group of their own) and the
per-iteration warm-up poly schedule of CMX/CMNeXt (architecture.md §3.4, §4.3)."""

from __future__ import annotations

import torch
from torch import nn

__all__ = ["build_optimizer", "warmup_poly"]


def build_optimizer(
    model: nn.Module, *, lr: float, weight_decay: float, gamma_lr_mult: float = 1.0, fused: bool | None = None
) -> torch.optim.AdamW:
    """AdamW with three groups: weights (decayed), 1-D parameters (biases, norms, layer scales: no decay)
    and FoP-ASM's gammas (no decay, ``lr * gamma_lr_mult``).

    Args:
        model: the (unwrapped) model.
        lr: base learning rate.
        weight_decay: decay of the weights with two or more dimensions.
        gamma_lr_mult: learning-rate multiplier of parameters named ``*.gamma`` inside ``fopasm``.
        fused: AdamW's fused kernel (one pass over each parameter and its state). ``None`` (the default):
            fused where this PyTorch has it for the parameters' device (CUDA; the CPU from PyTorch 2.4),
            else PyTorch's default implementation. On the CPU, whose default is a loop of a dozen
            operators per parameter, the main job's training step takes 7-8% less with it
            (``benchmarks/bench_optimizer.py``, ``benchmarks/results/optimizer_cpu_b0_main_job.md``).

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
    options = {"lr": lr, "betas": (0.9, 0.999), "eps": 1e-8}
    if fused is None:
        try:  # PyTorch checks the devices here, in the constructor
            return torch.optim.AdamW(param_groups, fused=True, **options)
        except RuntimeError:  # no fused kernel for these parameters' device in this PyTorch
            return torch.optim.AdamW(param_groups, **options)
    return torch.optim.AdamW(param_groups, fused=fused, **options)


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
