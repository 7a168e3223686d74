"""The residual update of the FoP-ASM block and its loss terms, with what they keep for backward (LFX, Sec. III-D (2)-(3)).

- :class:`AffineUpdate`: ``X^ = X + gamma * Dropout(W z + b)`` for a low-rank ``z``. Saves ``z`` and the
  dropout mask (one byte per element), never ``W z + b``; the gradients of ``W``, ``b`` and ``gamma`` all come from one
  GEMM ``(mask * dL/dX^) @ [z; 1]^T``.
- :class:`InputFromOutput`: lets the marker's backward rebuild the auxiliary input ``X`` from ``X^``,
  the tensor the next layer keeps anyway, instead of keeping ``X`` as a second aux-sized copy.
- :class:`SquaredError`: ``||x - (W z + b)||^2`` without saving the residual.

Shapes: views folded into the leading dim, channels at dim -2, pixels at dim -1, any strides.
"""

from __future__ import annotations

import math
import sys

import torch
from torch import Tensor

from ._once import first_order
from ._ops import _pixel_blocks, channels_last, narrow_weight_grad, proj, tracing

__all__ = ["AffineUpdate", "InputFromOutput", "SquaredError", "dropout_keep_mask"]


def dropout_keep_mask(shape: torch.Size, p: float, device: torch.device, cl: bool = False) -> tuple[Tensor, float]:
    """A Bernoulli keep mask (uint8, 0 or 1) with drop probability ``p`` quantized to 1/65536, and its keep rate.

    Sixteen random bits per element, four from each 64-bit draw: a quarter of the draws of
    ``bernoulli_``, which dominates dropout's cost on CPU. The words are drawn over the full 64-bit range
    (``random_(-2**63, None)``, the generator's raw output): ``randint`` over it reduces each draw modulo
    ``2**64 - 1``, 20% slower on the CPU (327,680 elements: 736 vs 585 us). The returned keep rate is the
    exact one of the quantized threshold, so scaling by its inverse keeps ``E[out]`` unbiased. ``cl=True``
    lays the mask out channels-last (the last two dims swapped in memory), like the tensor it masks.

    The mask is uint8, not bool: on the CPU, torch 2.14 converts or multiplies a bool tensor into float
    5-15x slower than a uint8 one (262k elements: 456 vs 31 us). The comparison writes its 0/1 bytes
    straight into a uint8 tensor (``out=``), which is also 4-5x faster than making a bool tensor
    (327,680 elements: 40 vs 190 us). Traced (``torch.compile``, ``torch.export``), the words come from
    ``torch.randint`` over the same range (Dynamo breaks the graph at ``random_``), their top bit flipped back
    to the generator's (so a graph that draws from the generator, as backends ``aot_eager`` and ``eager`` and
    inductor with ``fallback_random`` do, drops what eager drops), and the mask is bool, which the compiler
    fuses into what reads it.
    """
    n = math.prod(shape)
    drop = round(p * 65536)
    if tracing():  # out of place (Dynamo breaks the graph at random_); bool, which the compiler fuses into its reader
        # randint over the full range is low + draw % (2**64 - 1): the raw draw with its top bit flipped (but for
        # one draw in 2**64), which the XOR flips back
        bits = torch.randint(-(2**63), 2**63 - 1, ((n + 3) // 4,), dtype=torch.int64, device=device)
        keep = torch.ge(bits.bitwise_xor(-(2**63)).view(torch.int16)[:n], drop - 32768)
    else:
        bits = torch.empty((n + 3) // 4, dtype=torch.int64, device=device).random_(-(2**63), None)
        keep = torch.empty(n, dtype=torch.uint8, device=device)
        torch.ge(bits.view(torch.int16)[:n], drop - 32768, out=keep)
    if cl:
        return keep.view(*shape[:-2], shape[-1], shape[-2]).transpose(-1, -2), 1.0 - drop / 65536
    return keep.view(shape), 1.0 - drop / 65536


def _blockwise(n: int, rows: int, fn, out: Tensor | None) -> Tensor | None:
    """Run ``fn(pixel_slice)`` over L2-sized pixel blocks, writing each result into ``out`` while hot.

    With one block (small maps, or under ``torch.compile``) the result of ``fn`` is returned as is.
    """
    blocks = _pixel_blocks(n, rows)
    if len(blocks) == 1:
        return fn(blocks[0])
    for b in blocks:
        out[..., b] = fn(b)
    return out


class AffineUpdate(torch.autograd.Function):
    """``x + gamma * Dropout_p(w @ z + bias)`` with ``z`` low-rank: ``(B, c, n)``, ``(B, k, n)`` -> ``(B, c, n)``.

    ``w``: ``(c, k)``; ``bias``: ``(c,)`` or None; ``gamma``: 0-dim; ``p``: the dropout rate (0 = off);
    ``link``: an :class:`InputFromOutput` the marker's backward rebuilds ``x`` from, or None.
    The residual ``w @ z + bias`` is never saved: backward recomputes nothing aux-sized but
    ``mask * dL/dout``, from which one GEMM with ``[z; 1]`` gives dL/dw, dL/dbias and dL/dgamma. The
    backward, and the forward with dropout, run block by block over pixels, so the residual and
    ``mask * dL/dout`` live in cache; the forward without dropout is one GEMM onto ``x``.
    """

    @staticmethod
    def forward(ctx, x, z, w, bias, gamma, p: float, link: InputFromOutput | None = None):
        ones = [z.new_ones(z.shape[0], 1, z.shape[2])] if bias is not None else []
        z1 = torch.cat([z] + ones, dim=1)  # [z; 1]: the bias rides in the GEMM
        w1 = torch.cat([w, bias[:, None]], dim=1) if bias is not None else w
        cl = channels_last(x)  # the result keeps the layout of x (a fresh block is exactly the identity)
        keep, rate = dropout_keep_mask(x.shape, p, x.device, cl) if p > 0 else (None, 1.0)
        w1c = (w1 * (gamma / rate)).to(z1.dtype)

        if keep is None:  # in the layout of x (small-k GEMMs per pixel block cost more than they save)
            if z1.dtype == x.dtype and not _autocast(x.device.type):  # one GEMM onto x: a GEMM and a separate
                out = proj(w1c, z1, out=x, cl=cl)  # add took 1.2-1.4x as long at LFX-B2's 480x640 stages
            else:  # a 16-bit GEMM (autocast), then added to x in x's dtype
                out = x + proj(w1c, z1, cl=cl)
        else:  # block by block, each written straight into the result: one pass over it
            out = torch.empty_like(x)
            for b in _pixel_blocks(x.shape[-1], x[..., :1].numel()):
                torch.addcmul(x[..., b], proj(w1c, z1[..., b], cl=cl), keep[..., b], out=out[..., b])
        ctx.save_for_backward(z1, w1, gamma, keep, out if link is not None else None)
        ctx.rate, ctx.has_bias, ctx.k, ctx.cl, ctx.link = rate, bias is not None, z.shape[1], cl, link
        return out

    @staticmethod
    @first_order
    def backward(ctx, grad):
        z1, w1, gamma, keep, x_hat = ctx.saved_tensors
        coef = gamma / ctx.rate
        if ctx.link is not None:  # the saved parts (autograd checked them), for the marker's backward
            ctx.link.offer(x_hat, z1, (w1 * coef).to(z1.dtype), keep, ctx.cl)
        w_t = (w1[:, : ctx.k] * coef).t()
        need_z = ctx.needs_input_grad[1]
        qs = []

        def block(b: slice) -> Tensor | None:
            gm = grad[..., b] if keep is None else grad[..., b] * keep[..., b]
            qs.append(narrow_weight_grad(gm, z1[..., b].to(gm.dtype), 0))  # (c, k [+1])
            return proj(w_t, gm) if need_z else None

        n = grad.shape[-1]
        out = grad.new_empty(z1.shape[0], ctx.k, n) if need_z else None
        grad_z = _blockwise(n, grad[..., :1].numel(), block, out)
        q = qs[0] if len(qs) == 1 else torch.stack(qs).sum(0)
        grad_w1 = q * coef
        # <w, q>: a sum with much cancellation, so in float64 (the operands are small matrices)
        grad_gamma = (q.double() * w1.double()).sum().to(gamma.dtype) / ctx.rate if ctx.needs_input_grad[4] else None
        grad_bias = grad_w1[:, ctx.k] if ctx.has_bias else None
        return grad, grad_z, grad_w1[:, : ctx.k], grad_bias, grad_gamma, None, None


class InputFromOutput:
    """The auxiliary input ``X`` of a block, rebuilt in backward from the block's output instead of kept.

    In training the marker needs ``X`` in backward (``W_down``'s weight gradient, the recomputed
    softmax weights). Whatever follows the block keeps its output ``X^ = X + coef * mask * (W [z; 1])``
    for its own backward, so keeping ``X`` as well holds two aux-sized tensors per stage. With a link,
    :class:`AffineUpdate` saves ``X^`` (the same storage) instead, its backward leaves the parts of the
    sum here, and the marker's backward (:class:`~fopasm._ops.MarkerHidden`, which keeps no ``X``)
    rebuilds ``X = X^ - coef * mask * (W [z; 1])`` block by block over pixels: one GEMM of rank ``k + 1``
    per block, in cache, exact to the rounding of ``X^``.

    The update's backward runs first whatever reaches the loss: the regularization loss is tied to
    ``X^`` (:meth:`after`), so a loss without the views still passes through it (with a zero
    gradient). The parts are autograd's saved tensors, so ``retain_graph`` and in-place checks work as
    for any saved tensor; the marker's backward drops them once used. Not for ``torch.compile`` or
    ``torch.export`` (a Python object between two Functions), nor inside activation checkpointing,
    which recomputes the block anyway: :class:`~fopasm.FoPASM` links its parts only in eager training.
    Compiled autograd over that eager forward runs the linked backward (``tests/test_compiled_autograd.py``).
    """

    __slots__ = ("parts",)

    def __init__(self) -> None:
        self.parts: tuple | None = None

    @staticmethod
    def wanted(aux: Tensor) -> bool:
        """Whether a block on ``aux`` should link its marker and update: eager, grad on, views present, no
        autocast (its 16-bit output would rebuild ``X`` to 16-bit precision, which the log-sum-exp's
        softmax weights, ``exp(D / tau)``, amplify)."""
        return torch.is_grad_enabled() and aux.numel() > 0 and not tracing() and not _autocast(aux.device.type)

    @staticmethod
    def after(t: Tensor, out: Tensor) -> Tensor:
        """``t`` unchanged, but its backward runs ``out``'s first (so the update's backward fills the link)."""
        return _After.apply(t, out)

    def offer(self, out: Tensor, z1: Tensor, w1c: Tensor, keep: Tensor | None, cl: bool) -> None:
        """Record ``X^ = X + w1c @ z1`` (masked by ``keep``); detached, so the graph holds no cycle through here."""
        self.parts = (out.detach(), z1.detach(), w1c.detach(), keep, cl)

    def clear(self) -> None:
        """Drop the parts (the marker's backward needed no input)."""
        self.parts = None

    def take(self, shape: torch.Size) -> RebuiltInput:
        """The rebuilt input of shape ``shape`` (``(b, a, c, n)``), to be read block by block; clears the link."""
        if self.parts is None:
            raise RuntimeError(
                "fopasm: the FoP-ASM block's marker ran backward before its update did, so its input cannot be "
                "rebuilt; this happens when the block's outputs are cut from the graph in a way fopasm does not "
                "expect. Build the block with checkpoint=True, which keeps its inputs instead")
        parts, self.parts = self.parts, None
        return RebuiltInput(shape, *parts)


def _autocast(device_type: str) -> bool:
    try:
        return torch.is_autocast_enabled(device_type)
    except TypeError:  # torch < 2.4: no device argument
        return torch.is_autocast_cpu_enabled() if device_type == "cpu" else torch.is_autocast_enabled()


def _in_compiled_autograd() -> bool:
    """Whether compiled autograd's graph is running (``torch._dynamo.compiled_autograd``; not imported: no)."""
    module = sys.modules.get("torch._dynamo.compiled_autograd")
    return bool(getattr(module, "in_compiled_autograd_region", False))


class _After(torch.autograd.Function):
    @staticmethod
    def forward(ctx, t, out):
        ctx.out_meta = out.shape, out.dtype
        return t.clone()

    @staticmethod
    def backward(ctx, grad):  # the identity: differentiable to any order, no first_order guard
        if _in_compiled_autograd():  # it adds a None gradient to out's others (torch 2.14): a zero of no memory
            shape, dtype = ctx.out_meta
            return grad, grad.new_zeros((), dtype=dtype).expand(shape)
        return grad, None


class RebuiltInput:
    """``X = X^ - coef * mask * (W [z; 1])`` computed on demand for a pixel slice: ``x[..., b]``."""

    __slots__ = ("_keep", "_neg_w1c", "_out", "_z1", "cl", "device", "shape")

    def __init__(self, shape: torch.Size, out: Tensor, z1: Tensor, w1c: Tensor, keep: Tensor | None, cl: bool):
        self.shape, self.device, self.cl = shape, out.device, cl
        self._out, self._z1, self._keep = out, z1, keep
        self._neg_w1c = -w1c

    def __getitem__(self, index: tuple) -> Tensor:
        if not (isinstance(index, tuple) and len(index) == 2 and index[0] is Ellipsis and isinstance(index[1], slice)):
            raise TypeError("RebuiltInput is read as x[..., pixel_slice]")
        b = index[1]
        out, z = self._out[..., b], self._z1[..., b]
        if self._keep is None:
            x = proj(self._neg_w1c, z, out=out, cl=self.cl)
        else:
            x = torch.addcmul(out, proj(self._neg_w1c, z, cl=self.cl), self._keep[..., b])
        return x.unflatten(0, self.shape[:-2])


class SquaredError(torch.autograd.Function):
    """``||x - (w @ z + bias)||^2`` summed: ``x``: ``(B, c, n)``, ``z``: ``(B, k, n)``; saves no residual.

    Backward recomputes ``e = x - w z - bias`` (one GEMM) instead of keeping it from the forward.
    """

    @staticmethod
    def forward(ctx, x, z, w, bias):
        e = _residual(x, z, w, bias)
        ctx.save_for_backward(x, z, w, bias)
        return torch.dot(e.flatten(), e.flatten())

    @staticmethod
    @first_order
    def backward(ctx, grad):
        x, z, w, bias = ctx.saved_tensors
        e = _residual(x, z, w, bias).mul_(2 * grad)
        grad_z = proj(-w.t(), e) if ctx.needs_input_grad[1] else None
        grad_w = -narrow_weight_grad(e, z, 0) if ctx.needs_input_grad[2] else None
        grad_bias = -e.sum((0, 2)) if bias is not None and ctx.needs_input_grad[3] else None
        return e, grad_z, grad_w, grad_bias


def _residual(x: Tensor, z: Tensor, w: Tensor, bias: Tensor | None) -> Tensor:
    e = proj(-w, z, out=x)
    return e if bias is None else e.sub_(bias[:, None].to(e.dtype))
