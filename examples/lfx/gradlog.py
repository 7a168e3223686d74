"""Per-epoch gradient norms of a training run: what explains FoP-ASM gamma's dynamics (``metrics.jsonl``)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from torch import Tensor, nn

__all__ = ["GradientLog"]

#: ``torch.nn.utils.get_total_norm`` (PyTorch 2.6 and later), else None.
_TOTAL_NORM = getattr(torch.nn.utils, "get_total_norm", None)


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
        # sums kept on the device in float64 and read once per epoch: no host sync per step
        device = self.params[0].device if self.params else torch.device("cpu")
        self.keys = ["grad_norm", *(f"{k}.{i}" for i in self.blocks for k in ("block", "gamma"))]
        self.sums = torch.zeros(len(self.keys), dtype=torch.float64, device=device)
        self.n = 0

    @staticmethod
    def _norm(params: Sequence[nn.Parameter]) -> Tensor:
        """The 2-norm of the parameters' gradients together (0 without any), float64.

        One foreach kernel over the gradients where PyTorch has ``get_total_norm`` (2.6 and later): per tensor
        and in float64 the 541 gradients of LFX-B0 took 13.6 ms a step here, 4% of its training step.
        """
        grads = [p.grad.detach() for p in params if p.grad is not None]
        if not grads:
            return torch.zeros((), dtype=torch.float64)
        if _TOTAL_NORM is not None:
            return _TOTAL_NORM(grads).double()
        return torch.linalg.vector_norm(torch.stack([g.double().norm() for g in grads]))

    def add(self, scale: float) -> None:
        """Record this step's gradients (call after ``backward``; ``scale`` is the AMP loss scale)."""
        self.n += 1
        values = [self._norm(self.params)]
        for block in self.blocks.values():
            gamma = block.gamma
            values.append(self._norm([p for p in block.parameters() if p is not gamma]))
            values.append(gamma.grad.detach().double().abs() if gamma.grad is not None
                          else torch.zeros((), dtype=torch.float64))
        self.sums += torch.stack([v.to(self.sums.device) for v in values]) / scale

    def summary(self) -> dict[str, Any]:
        if self.n == 0:
            return {}
        mean = dict(zip(self.keys, (self.sums / self.n).tolist()))
        if not self.blocks:
            return {"grad_norm": mean["grad_norm"]}
        return {"grad_norm": mean["grad_norm"],
                **{key: [mean[f"{part}.{i}"] if i in self.blocks else None for i in range(4)]
                   for key, part in (("fopasm_grad_norm", "block"), ("gamma_grad", "gamma"))}}
