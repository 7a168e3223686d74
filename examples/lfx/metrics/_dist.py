"""Summing metric state over ``torch.distributed`` processes (shared by the segmentation and SOD metrics)."""

from __future__ import annotations

import torch.distributed as dist
from torch import Tensor


def all_reduce_sum(state: Tensor) -> Tensor:
    """Sum ``state`` over all processes of the default group; NCCL needs a CUDA copy."""
    if dist.get_backend() == "nccl" and state.device.type != "cuda":
        reduced = state.cuda()
        dist.all_reduce(reduced, op=dist.ReduceOp.SUM)
        return reduced.to(state.device)
    dist.all_reduce(state, op=dist.ReduceOp.SUM)
    return state


def distributed() -> bool:
    """Whether more than one process of an initialised default group takes part."""
    return dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1
