"""Which execution path the FoP-ASM block takes: ``flat`` (whole tensors), ``blocked`` (pixel blocks), ``autograd``.

All compute the same equations (and pass the same tests against the per-view reference). They
differ in how they walk memory:

- ``blocked`` runs the block's chains of element-wise passes on L2-sized pixel blocks, so all but the
  first pass over each block hit the cache. On a CPU with large maps that is the faster path.
- ``flat`` runs every step on whole tensors with as few operators as the equations need. Each eager
  operator is one dispatch on the CPU and at least one kernel launch on a GPU, so this is the path for
  CUDA (and every other device), for small maps on the CPU, and under ``torch.compile``, which fuses
  the element-wise chains into kernels of its own.

``auto`` (the default) picks ``blocked`` only on the CPU, for aux tensors of more than 2^17 elements
(512 KiB in float32) in eval mode and more than 2^19 in training mode: from there on the blocked path's
factored residuals (fewer multiply-accumulates, no residual kept) beat the flat path's fewer dispatches;
below, the flat path is faster. In training the flat path stays ahead longer, since autograd's backward of
its few operators is cheaper than the blocked path's recomputations (``benchmarks/results/paths_cpu.md``,
measured side by side). A CPU call without gradients on NHWC views (what LFX's inference runs) takes the
flat path's inference form, :mod:`fopasm._infer`, which factors the residuals too and works in place: up
to 2^19 elements it is faster than the blocked path. ``FOPASM_IMPL=auto|flat|blocked`` in the
environment, or :func:`impl` in code, forces one (``flat`` includes the inference form).

``autograd`` is the flat path as CUDA runs it, on every device: standard operators only, none of the
CPU's fused ``autograd.Function`` kernels. Those compute first-order gradients, and differentiating their
gradients again (a backward with ``create_graph=True`` followed by another through its result: gradient
penalties, Hessian-vector products) raises a :class:`~fopasm.FoPASMError` that points here; under
``autograd`` the block differentiates to any order. On the CPU it is slower than ``auto``. Inside a
``torch.func`` transform (``grad``, ``vmap``, ``jvp``, ``jacrev``, ...) the blocks take it whatever is
forced, as they take the flat path under ``torch.compile``.
"""

from __future__ import annotations

import contextlib
import contextvars
import os
from collections.abc import Iterator

import torch

from ._errors import FoPASMError
from ._ops import tracing

__all__ = ["get_impl", "impl"]

IMPLS = ("auto", "flat", "blocked", "autograd")
BLOCKED_MIN_ELEMENTS = 1 << 17  # aux tensors above this many elements take the blocked path on the CPU
BLOCKED_MIN_ELEMENTS_TRAIN = 1 << 19  # the same for a block in training mode
BLOCKED_MIN_ELEMENTS_INFER = 1 << 19  # the same for a call that takes the inference form (no grad, CPU)
# the innermost `with impl(...)` of this thread (or asyncio task); None outside any
_forced: contextvars.ContextVar[str | None] = contextvars.ContextVar("fopasm_impl", default=None)


def _check(name: object, source: str) -> str:
    if name not in IMPLS:
        raise FoPASMError(f"{source} must be one of {', '.join(map(repr, IMPLS))}, got {name!r}")
    return name  # type: ignore[return-value]


def get_impl() -> str:
    """The path asked for now: the innermost :func:`impl`, else ``FOPASM_IMPL``, else ``"auto"``."""
    forced = _forced.get()
    if forced is not None:
        return forced
    return _check(os.environ.get("FOPASM_IMPL", "auto") or "auto", "the environment variable FOPASM_IMPL")


@contextlib.contextmanager
def impl(name: str) -> Iterator[None]:
    """Force the FoP-ASM blocks' execution path within a ``with`` block: ``"auto"``, ``"flat"``, ``"blocked"``
    or ``"autograd"`` (standard operators only, differentiable to any order).

    The choice holds in the thread (or ``asyncio`` task) that enters the ``with``; other threads keep theirs.
    A thread started inside the ``with`` starts without it (Python threads begin with an empty context): run
    its target in ``contextvars.copy_context().run``, or set ``FOPASM_IMPL``, which every thread reads.

    Example:
        >>> import torch, fopasm
        >>> block = fopasm.FoPASM(16)
        >>> with fopasm.impl("flat"):
        ...     out = block(torch.randn(1, 16, 8, 8), torch.randn(1, 2, 16, 8, 8))
    """
    token = _forced.set(_check(name, "impl"))
    try:
        yield
    finally:
        _forced.reset(token)


def standard_ops(choice: str | None = None) -> bool:
    """Whether the blocks are to run standard operators only: under ``autograd``, and inside a ``torch.func``
    transform (``grad``, ``vmap``, ``jvp``, ...), which custom Functions without ``setup_context`` fail.

    False while ``torch.compile`` or ``torch.export`` traces: the flat path takes standard operators there
    anyway, and reading the choice would only add a guard on it (a recompile per forced path). ``choice``:
    :func:`get_impl`'s value if the caller has read it (None: read here).
    """
    if tracing():
        return False
    return (get_impl() if choice is None else choice) == "autograd" or _functorch_active()


_PEEK_INTERPRETER = getattr(getattr(torch._C, "_functorch", None), "peek_interpreter_stack", None)


def _functorch_active() -> bool:
    """Whether a ``torch.func`` transform is running (its interpreter stack is not empty; ~0.1 us)."""
    return _PEEK_INTERPRETER is not None and _PEEK_INTERPRETER() is not None


def use_blocked(device_type: str, elements: int, compiling: bool, training: bool = False,
                inference: bool = False, choice: str | None = None) -> bool:
    """Whether a block on an aux tensor of ``elements`` elements on ``device_type`` runs pixel-blocked.

    ``training``: whether the block is in training mode. The choice follows the module's mode, not
    autograd's, so that a forward run without grad and its recomputation with grad (reentrant
    activation checkpointing) take the same path and draw the same dropout masks.
    ``inference``: whether the call can take the flat path's inference form (:mod:`fopasm._infer`).
    """
    if compiling:
        return False
    choice = get_impl() if choice is None else choice
    if choice == "auto":
        if inference:
            return device_type == "cpu" and elements > BLOCKED_MIN_ELEMENTS_INFER
        return device_type == "cpu" and elements > (BLOCKED_MIN_ELEMENTS_TRAIN if training else BLOCKED_MIN_ELEMENTS)
    return choice == "blocked"
