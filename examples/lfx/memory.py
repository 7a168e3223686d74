"""Peak memory of a training step, estimated on the meta device: no data, no GPU, no memory of its own.

    >>> from lfx.memory import estimate_training_memory
    >>> est = estimate_training_memory(model, views=(2, 5, 3, 480, 640), loss=seg_loss, device="cuda")
    >>> print(est.report())

The model is copied onto PyTorch's meta device (tensors with shapes, dtypes and strides but no data) and two
training steps are run there as the training scripts run them (forward, loss, ``zero_grad(set_to_none=True)``,
backward, AdamW), while a ``TorchDispatchMode`` follows every tensor storage from the operator that makes it to
the moment it is freed (:class:`LiveBytes`). The second step's peak, with the parameters, the gradients and
the optimizer's state, is what a device would have to hold at once. For ``device="cuda"`` each storage is
rounded up to 512 bytes, as the CUDA caching allocator does in what ``torch.cuda.max_memory_allocated``
counts, and attention runs as ``scaled_dot_product_attention`` runs it on CUDA in float32 (the memory-efficient
kernel, which keeps no attention matrix); for ``"cpu"`` as on the CPU (its flash kernel). On the meta device
FoP-ASM takes the flat path, the one CUDA takes.

What it does not count: memory outside PyTorch's allocator (the CUDA context and the libraries' handles),
the workspaces cuBLAS and cuDNN kernels take from the caching allocator (which ``max_memory_allocated`` does
count), fragmentation (``memory_reserved`` is higher than ``max_memory_allocated``), autocast (the estimate is
for float32: meta tensors do not autocast, and autocast keeps lower-precision activations and cast copies of
the weights), DDP's all-reduce buckets (which the training scripts' gradients are views of: up to the
gradients' size more, held through the whole step), and, on the CPU, the fused FoP-ASM Functions (which keep
the views' residuals factored). Checked against the CPU allocator's own count (``tests/test_memory.py``);
against ``max_memory_allocated`` by ``benchmarks/gpu_suite.py`` on the first GPU it runs on.
"""

from __future__ import annotations

import copy
import weakref
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import torch
from torch import Tensor, nn
from torch.nn import functional as F
from torch.overrides import TorchFunctionMode
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils._pytree import tree_leaves

__all__ = ["LiveBytes", "MemoryEstimate", "estimate_training_memory", "fused_attention", "gib"]

#: CUDA's caching allocator hands out blocks in multiples of this many bytes (what ``max_memory_allocated`` counts).
CUDA_BLOCK = 512
_DEVICES = ("cuda", "cpu")


class LiveBytes(TorchDispatchMode):
    """Bytes held by the tensor storages the operators run inside it make, and their high-water mark.

    A storage counts from the operator that first returns it until it is freed (a weak reference to its
    Python object, which PyTorch keeps as long as the storage lives). Tensors made before, such as parameters,
    count once passed to :meth:`track`. ``block``: each storage rounded up to a multiple of it.
    """

    def __init__(self, block: int = 1) -> None:
        super().__init__()
        self.block = block
        self.live = self.peak = 0
        self._refs: dict[int, weakref.ref] = {}

    def track(self, *tensors: Any) -> None:
        """Count the storages of ``tensors`` (any nesting of lists, tuples and dicts) from now on."""
        for t in tree_leaves(tensors):
            if isinstance(t, Tensor):
                self._add(t)

    def reset_peak(self) -> None:
        self.peak = self.live

    def _add(self, t: Tensor) -> None:
        storage = t.untyped_storage()
        key = id(storage)
        if key in self._refs:
            return
        size = -(-storage.nbytes() // self.block) * self.block
        self._refs[key] = weakref.ref(storage, lambda _, key=key, size=size: self._free(key, size))
        self.live += size
        self.peak = max(self.peak, self.live)

    def _free(self, key: int, size: int) -> None:
        if self._refs.pop(key, None) is not None:
            self.live -= size

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        out = func(*args, **(kwargs or {}))
        self.track(out)
        return out


class fused_attention(TorchFunctionMode):  # a context manager, named as one (torch.no_grad)
    """``F.scaled_dot_product_attention`` through the fused kernel ``device`` would pick in float32.

    On the meta device PyTorch runs attention as its math fallback, which keeps the attention matrix for
    backward; CUDA (in float32: the memory-efficient kernel) and the CPU (its flash kernel) keep only a row's
    log-sum-exp. Calls with a mask, dropout or grouped heads keep the fallback.
    """

    def __init__(self, device: str) -> None:
        super().__init__()
        self.device = device

    def __torch_function__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        if func is F.scaled_dot_product_attention:
            q, k, v, *rest = args
            named = dict(zip(("attn_mask", "dropout_p", "is_causal"), rest), **kwargs)
            if named.get("attn_mask") is None and not named.get("dropout_p") and not named.get("enable_gqa"):
                causal, scale = bool(named.get("is_causal", False)), named.get("scale")
                if self.device == "cuda":
                    grad = torch.is_grad_enabled() and any(t.requires_grad for t in (q, k, v))
                    return torch.ops.aten._scaled_dot_product_efficient_attention(
                        q, k, v, None, grad, 0.0, causal, scale=scale)[0]
                return torch.ops.aten._scaled_dot_product_flash_attention_for_cpu(
                    q, k, v, 0.0, causal, scale=scale)[0]
        return func(*args, **kwargs)


class MemoryEstimate(NamedTuple):
    """Bytes of one training step at its peak, and what the step keeps from one to the next."""

    device: str  #: the device the estimate is for: "cuda" or "cpu"
    parameters: int  #: the parameters and buffers
    gradients: int  #: the parameters' gradients, as kept between steps
    optimizer: int  #: the optimizer's state (AdamW: two tensors a parameter, and its steps)
    peak: int  #: everything at once at the second step's peak
    num_parameters: int
    batch: int = 0  #: the batch's views and target

    @property
    def step(self) -> int:
        """The peak above what is held between steps (parameters, gradients, optimizer state, the batch): what
        ``torch.cuda.max_memory_allocated`` counts above ``memory_allocated`` before a step of the steady state."""
        return self.peak - self.parameters - self.gradients - self.optimizer - self.batch

    @property
    def activations(self) -> int:
        """The peak above the parameters, gradients and optimizer state: activations kept for backward and
        temporaries (the gradients are freed at each step's ``zero_grad``, so they may not all add)."""
        return self.peak - self.parameters - self.optimizer

    def report(self) -> str:
        rows = [("parameters and buffers", self.parameters, f"{self.num_parameters / 1e6:.2f}M parameters"),
                ("gradients", self.gradients, "kept between steps"),
                ("optimizer state", self.optimizer, "AdamW: two per parameter"),
                ("activations and temporaries", self.activations, "at the peak, above the two rows before"),
                ("training step, peak", self.peak, f"estimated for {self.device}, float32")]
        return "\n".join(f"  {name:<28} {gib(size):>10}  {note}" for name, size, note in rows)


def gib(size: int) -> str:
    """``size`` bytes as GiB, or MiB under 1 GiB."""
    return f"{size / 2**30:.2f} GiB" if size >= 2**30 else f"{size / 2**20:.1f} MiB"


def _state_tensors(optimizer: torch.optim.Optimizer) -> list[Tensor]:
    return [t for state in optimizer.state.values() for t in state.values() if isinstance(t, Tensor)]


def _size(tensors: Sequence[Tensor], block: int) -> int:
    storages = {id(s): s for s in (t.untyped_storage() for t in tensors)}
    return sum(-(-s.nbytes() // block) * block for s in storages.values())


def estimate_training_memory(
    model: nn.Module,
    views: Sequence[int],
    loss: Callable[[Any, Tensor], Tensor],
    target: Sequence[int] | None = None,
    target_dtype: torch.dtype = torch.int64,
    device: str = "cuda",
    optimizer: Callable[[nn.Module], torch.optim.Optimizer] | None = None,
) -> MemoryEstimate:
    """The peak memory of a training step of ``model`` on a batch of ``views``, estimated on the meta device.

    Args:
        model: the model (left as it is: a copy runs); its forward takes the ``(b, S, 3, H, W)`` views.
        views: the batch's shape, ``(b, S, 3, H, W)`` per process.
        loss: ``loss(output, target)``, the 0-dim training loss (for LFX: the task's loss plus ``reg_loss``).
        target: the target's shape (default ``(b, H, W)``), of ``target_dtype`` (zeros, as meta tensors hold none).
        device: "cuda" or "cpu": the device whose kernels and allocator the estimate follows.
        optimizer: ``optimizer(model)``, default ``torch.optim.AdamW(model.parameters())``.

    Raises:
        ValueError: ``device`` is neither "cuda" nor "cpu", or ``views`` is not 5 positive sizes.
    """
    if device not in _DEVICES:
        raise ValueError(f"device must be one of {_DEVICES}, got {device!r}")
    if len(views) != 5 or any(int(n) < 1 for n in views):
        raise ValueError(f"views must be the batch's shape (b, S, 3, H, W), 5 positive sizes; got {tuple(views)}")
    b, _, _, h, w = (int(n) for n in views)
    block = CUDA_BLOCK if device == "cuda" else 1
    make_opt = optimizer or (lambda m: torch.optim.AdamW(m.parameters()))
    net = copy.deepcopy(model).to("meta").train()
    x = torch.empty(tuple(views), device="meta")
    y = torch.zeros(tuple(target) if target is not None else (b, h, w), dtype=target_dtype, device="meta")
    opt = make_opt(net)
    tracker = LiveBytes(block)
    tracker.track(list(net.parameters()), list(net.buffers()), x, y)
    with tracker, fused_attention(device):
        for step in range(2):
            if step == 1:  # the steady state: parameters, last step's gradients, optimizer state
                tracker.reset_peak()
            out = net(x)
            value = loss(out, y)
            opt.zero_grad(set_to_none=True)
            value.backward()
            opt.step()
            del out, value
    params = list(net.parameters())
    tensors = params + list(net.buffers())
    return MemoryEstimate(
        device=device, parameters=_size(tensors, block), gradients=_size([p.grad for p in params if p.grad is not None], block),
        optimizer=_size(_state_tensors(opt), block), peak=tracker.peak, num_parameters=sum(p.numel() for p in params),
        batch=_size([x, y], block))
