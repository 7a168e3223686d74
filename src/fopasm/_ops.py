"""Fused operations behind the FoP-ASM block (LFX, Sec. III-D): fewer passes over the views, less saved.

FoP-ASM is 1.4% of LFX-B2's multiply-accumulates but runs on every auxiliary view at full stage
resolution, so its cost is passes over ``(b, a, c, n)`` tensors, not arithmetic. Two
``torch.autograd.Function`` s here, and the update's in :mod:`fopasm._update`, keep those passes and
the tensors saved for backward few:

- :class:`ChannelPool`: ``A = mean_c D`` and ``P = tau * logsumexp_c(D / tau)`` with ``D = X - X_c``.
  Saves the inputs and ``P``; backward recomputes the softmax weights ``exp((D - P) / tau)``
  instead of keeping ``D`` or the exponentials.
- :class:`MarkerHidden`: the pooling and ``W_down^x X + w_phi Phi + b`` in one Function, so backward
  writes ``dL/dX`` once (pooling gradients, then the GEMM accumulated into the same buffer). In a
  block's training forward it keeps no ``X``: backward rebuilds it from the block's output
  (:class:`~fopasm._update.InputFromOutput`).

Shapes: views folded into leading dims, channels at dim -2, pixels ``n = h * w`` at dim -1. Any
strides work (the GEMMs take channels-last views without copies).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from ._once import first_order

__all__ = [
    "ChannelPool", "MarkerHidden", "channels_last", "like_layout", "narrow_weight_grad", "over_views", "proj",
    "proj_add_", "tracing",
]

_EXP_FLOOR = -80.0  # exp(-80) = 1.8e-35 is still a normal float32


def channels_last(x: Tensor) -> bool:
    """Whether ``x`` (``(..., c, n)``) holds each pixel's channels contiguously (an NHWC/token layout).

    A Python bool, also when ``torch.compile`` traces symbolic shapes: the condition is a guard there,
    and layouts compare as bools (``bool()`` of it would stay symbolic, and comparing two such
    expressions fails in sympy with torch 2.14).
    """
    return True if x.shape[-1] > 1 and x.shape[-2] > 1 and x.stride(-2) == 1 else False  # noqa: SIM210 (see above)


def input_layout(x) -> bool:
    """:func:`channels_last` of a block's input ``x``: a tensor, or a :class:`~fopasm._update.RebuiltInput`."""
    return x.cl if hasattr(x, "cl") else channels_last(x)


def like_layout(t: Tensor, x: Tensor | bool) -> Tensor:
    """``t`` in the memory layout of ``x`` (or channels-last if ``x is True``), a copy only when they differ."""
    cl = x if isinstance(x, bool) else channels_last(x)
    if cl == channels_last(t):
        return t
    return t.transpose(-1, -2).contiguous().transpose(-1, -2) if cl else t.contiguous()


def over_views(t: Tensor, fn, *args) -> Tensor:
    """``fn(t, 1, *args)``, a reduction over the view dim 1, run on ``t`` permuted to its memory order.

    PyTorch allocates a reduction's result contiguous; for channels-last views it then walks the input
    against its layout, 30-40x slower than the same reduction on the permuted tensor (checked with
    torch 2.14 on CPU). The result keeps the layout of ``t[:, 0]``.
    """
    if t.shape[1] == 0:
        return fn(t, 1, *args)
    ref = t.select(1, 0)
    inner = sorted(range(1, ref.dim()), key=lambda d: ref.stride(d), reverse=True)
    r = fn(t.permute(0, 1, *[d + 1 for d in inner]), 1, *args)
    return r.permute(0, *[inner.index(d) + 1 for d in range(1, ref.dim())])


def proj(w: Tensor, x: Tensor, out: Tensor | None = None, cl: bool = False) -> Tensor:
    """``w @ x`` over the last two dims, ``w``: ``(o, i)``, ``x``: ``(..., i, n)`` -> ``(..., o, n)``, plus ``out``.

    One batched GEMM with ``w`` broadcast (``torch.matmul`` would fold a 2-d ``w`` against a batched
    ``x`` by transposing and copying ``x``). ``cl=True`` writes the result channels-last (the GEMM
    transposed), the layout ``out`` must then have.
    """
    lead, (i, n) = x.shape[:-2], x.shape[-2:]
    xb = x.reshape(-1, i, n)
    wb = w.to(x.dtype).expand(xb.shape[0], -1, -1)
    if cl:
        xb, wb = xb.transpose(-1, -2), wb.transpose(-1, -2)
    if out is None:
        y = torch.bmm(xb, wb) if cl else torch.bmm(wb, xb)
    else:
        ob = out.reshape(-1, w.shape[0], n)
        y = torch.baddbmm(ob.transpose(-1, -2), xb, wb) if cl else torch.baddbmm(ob, wb, xb)
    return (y.transpose(-1, -2) if cl else y).reshape(*lead, w.shape[0], n)


def narrow_weight_grad(grad: Tensor, x: Tensor, dims: int | tuple[int, ...]) -> Tensor:
    """``sum_dims grad @ x^T``, ``(o, i)``: the gradient of a weight applied to ``x`` ``(..., i, n)``, from ``grad``
    ``(..., o, n)``, for a narrow ``i`` (a rank, one or two marker channels).

    Computed as ``(x @ grad^T)^T``: the direct form is a GEMM with ``i`` output columns, a shape the CPU's
    BLAS (MKL) runs 8-20x slower than its transpose ((4, 64, 1024) @ (4, 1024, 9): 941 vs 118 us).
    """
    return torch.matmul(x, grad.transpose(-1, -2)).sum(dims).t()


def proj_add_(out: Tensor, w: Tensor, x: Tensor) -> Tensor:
    """``out += w @ x`` in place (``out`` fresh or a slice of a fresh tensor, in either layout)."""
    o, (i, n) = w.shape[0], x.shape[-2:]
    ob, xb = out.view(-1, o, n), x.reshape(-1, i, n)
    wb = w.to(x.dtype).expand(xb.shape[0], -1, -1)
    if channels_last(out):
        ob.transpose(-1, -2).baddbmm_(xb.transpose(-1, -2), wb.transpose(-1, -2))
    else:
        ob.baddbmm_(wb, xb)
    return out


def _lse_(d: Tensor, tau: float) -> Tensor:
    """``tau * logsumexp_c(d / tau)`` over dim -2, consuming ``d`` (it is overwritten)."""
    m = d.amax(dim=-2, keepdim=True)
    # Every exponent <= 0, so finite in every dtype. The floor keeps exp() out of subnormal results,
    # which x86 computes up to 70x slower; a term below e^-80 of the largest one (which contributes 1)
    # is below float32 and float64 resolution, so the sum is unchanged.
    s = _shift_scale_(d, m, tau).clamp_(min=_EXP_FLOOR).exp_().sum(dim=-2, keepdim=True)
    return s.log_().mul_(tau).add_(m)


def _softmax_weights(x: Tensor, x1: Tensor | None, p: Tensor, tau: float) -> Tensor:
    """``dP/dD = exp((D - P) / tau)``, recomputed from the inputs (a fresh tensor)."""
    return _shift_scale_(_diff(x, x1), p, tau).clamp_(min=_EXP_FLOOR).exp_()


def _shift_scale_(d: Tensor, m: Tensor, tau: float) -> Tensor:
    """``(d - m) / tau`` in place: one pass in float32/64; two in 16-bit types, where ``m / tau`` rounded
    on its own could push the largest exponent far above 0 (and ``exp`` to inf)."""
    if d.dtype in (torch.float32, torch.float64):
        return torch.add(m * (-1.0 / tau), d, alpha=1.0 / tau, out=d)
    return d.sub_(m).mul_(1.0 / tau)


def _never() -> bool:
    return False


# Bound once: every block call asks, and a lookup through ``torch.compiler`` costs microseconds once its
# code and objects have left the caches inside a model. Dynamo recognizes the functions, not their names.
_IS_COMPILING = getattr(getattr(torch, "compiler", None), "is_compiling", _never)
_IS_EXPORTING = getattr(getattr(torch, "compiler", None), "is_exporting", _never)


def tracing() -> bool:
    """Whether ``torch.compile`` or ``torch.export`` is tracing (both checks exist from torch 2.3 / 2.4 on)."""
    return _IS_COMPILING() or _IS_EXPORTING()


def _pixel_blocks(n: int, rows: int) -> list[slice]:
    """Pixel ranges whose ``rows x pixels`` float32 working set (about 1 MiB) stays in L2 (maps over 4 MiB).

    The pooling is a chain of element-wise passes; run block by block, all but the first read hit the
    cache and the temporaries are small enough to be reused instead of page-faulted in. Under
    ``torch.compile`` one block: the compiler fuses the chain into a single kernel itself.
    """
    if tracing() or rows * n <= 1 << 20:  # small maps: dispatches would cost more
        return [slice(0, n)]
    step = max(512, (1 << 18) // max(rows, 1))
    return [slice(i, min(i + step, n)) for i in range(0, n, step)]


def _empty(shape: torch.Size, dtype: torch.dtype, device: torch.device, cl: bool) -> Tensor:
    """An uninitialized ``(..., c, n)`` tensor, channels-last (the last two dims swapped in memory) if ``cl``."""
    if cl:
        return torch.empty((*shape[:-2], shape[-1], shape[-2]), dtype=dtype, device=device).transpose(-1, -2)
    return torch.empty(shape, dtype=dtype, device=device)


def _diff(x: Tensor, x1: Tensor | None) -> Tensor:
    return x - x1 if x1 is not None else x.clone()


def _lse_pool(x: Tensor, x1: Tensor | None, tau: float) -> Tensor:
    """``P = tau * logsumexp_c((x - x1) / tau)``: ``(..., c, n)`` -> ``(..., 1, n)``, block by block."""
    blocks = _pixel_blocks(x.shape[-1], x[..., :1].numel())
    if len(blocks) == 1:
        return _lse_(_diff(x, x1), tau)
    return torch.cat([_lse_(_diff(x[..., b], None if x1 is None else x1[..., b]), tau) for b in blocks], dim=-1)


def _pool(x: Tensor, x1: Tensor | None, tau: float, mean_pool: bool, lse_pool: bool) -> tuple[Tensor, ...]:
    """``(A, P)`` (those switched on) of ``D = x - x1`` over dim -2, each ``(..., 1, n)``."""
    out = []
    if mean_pool:
        a = x.mean(dim=-2, keepdim=True)
        out.append(a if x1 is None else a - x1.mean(dim=-2, keepdim=True))
    if lse_pool:
        out.append(_lse_pool(x, x1, tau))
    return tuple(out)


def _pool_grads(x, x1: Tensor | None, lse: Tensor | None, tau: float, grad_a: Tensor | None,
                grad_p: Tensor | None, w_t: Tensor | None = None, grad_h: Tensor | None = None,
                need_x: bool = True, need_x1: bool = True,
                need_w: bool = False) -> tuple[Tensor | None, Tensor | None, Tensor | None]:
    """``dL/dx = dL/dD (+ w_t @ grad_h)``, ``dL/dx1 = -sum_views dL/dD`` and ``grad_h @ x^T``, block by block.

    ``dL/dD = grad_a / c + grad_p * exp((D - P) / tau)``: the softmax weights are recomputed from the
    inputs and ``P``, never stored. ``x``: ``(b, a, c, n)``, a tensor or a
    :class:`~fopasm._update.RebuiltInput` read a pixel block at a time; ``x1``: ``(b, 1, c, n)`` or None.
    The third result, ``sum_{b, a} grad_h @ x^T`` (``need_w``), is ``w_t``'s weight gradient.
    """
    c, n = x.shape[-2:]
    dt = (grad_p if grad_p is not None else grad_a if grad_a is not None else grad_h).dtype
    cl = input_layout(x)  # dL/dx in the layout of x
    grad_ws = []

    def block(b: slice) -> tuple[Tensor | None, Tensor | None]:
        xb = x[..., b] if need_w or grad_p is not None else None
        if need_w:
            grad_ws.append(torch.matmul(grad_h[..., b], xb.transpose(-1, -2).to(dt)).sum((0, 1)))
        if not (need_x or need_x1 and x1 is not None):
            return None, None
        ga = None if grad_a is None else grad_a[..., b] / c
        if grad_p is not None:
            e = _softmax_weights(xb, None if x1 is None else x1[..., b], lse[..., b], tau)
            gd = e.mul_(grad_p[..., b]) if ga is None else torch.addcmul(ga, e, grad_p[..., b])
        else:
            gd = ga.expand(*x.shape[:-1], b.stop - b.start)
        gx1 = -over_views(gd, torch.sum) if need_x1 and x1 is not None else None
        if not need_x:
            return None, gx1
        gd = gd.to(dt)
        gx = proj_add_(gd, w_t, grad_h[..., b]) if w_t is not None and gd.stride(-2) != 0 else \
            (proj(w_t, grad_h[..., b], out=gd, cl=cl) if w_t is not None else gd)
        return gx, gx1

    blocks = _pixel_blocks(n, math.prod(x.shape[:-1]))
    if len(blocks) == 1:
        gx, gx1 = block(blocks[0])
        gx = _empty(x.shape, dt, x.device, cl).copy_(gx) if gx is not None and gx.stride(-2) == 0 else gx
    else:
        gx = _empty(x.shape, dt, x.device, cl) if need_x else None
        gx1 = torch.empty((x.shape[0], *x.shape[2:]), dtype=dt, device=x.device) if need_x1 and x1 is not None \
            else None
        for b in blocks:  # each block's result is written while it is still in cache
            gxb, gx1b = block(b)
            if gx is not None:
                gx[..., b] = gxb
            if gx1 is not None:
                gx1[..., b] = gx1b
    grad_w = (grad_ws[0] if len(grad_ws) == 1 else torch.stack(grad_ws).sum(0)) if need_w else None
    return gx, gx1, grad_w


class ChannelPool(torch.autograd.Function):
    """``(A, P)`` of ``D = x - x1`` stacked at dim -2: ``(..., m, n)``, ``m`` = poolings on.

    ``x``: ``(b, a, c, n)``; ``x1``: ``(b, 1, c, n)`` or None (then ``D = x``).
    """

    @staticmethod
    def forward(ctx, x, x1, tau: float, mean_pool: bool, lse_pool: bool):
        pools = _pool(x, x1, tau, mean_pool, lse_pool)
        ctx.save_for_backward(x, x1, pools[-1] if lse_pool else None)
        ctx.tau, ctx.mean_pool, ctx.lse_pool = tau, mean_pool, lse_pool
        return torch.cat(pools, dim=-2)

    @staticmethod
    @first_order
    def backward(ctx, grad):
        x, x1, lse = ctx.saved_tensors
        grad_a = grad[..., :1, :] if ctx.mean_pool else None
        grad_p = grad[..., -1:, :] if ctx.lse_pool else None
        grad_x, grad_x1, _ = _pool_grads(x, x1, lse, ctx.tau, grad_a, grad_p, need_x=ctx.needs_input_grad[0],
                                         need_x1=ctx.needs_input_grad[1])
        return grad_x, None if grad_x1 is None else grad_x1.unsqueeze(1), None, None, None


class MarkerHidden(torch.autograd.Function):
    """``h = w_x @ x + w_phi @ Phi + bias``, Phi the merged poolings of ``D = x - x1``.

    ``x``: ``(b, a, c, n)``; ``x1``: ``(b, c, n)``; ``w_x``: ``(hid, c)``; ``w_phi``: ``(hid, m)`` with
    ``m = 2`` for ``cat`` (both poolings), else 1; ``bias``: ``(hid,)`` or None. Returns ``(b, a, hid, n)``.
    ``link``: an :class:`~fopasm._update.InputFromOutput` the block's update fills; then ``x`` is not
    saved but rebuilt from the update's output in backward.
    """

    @staticmethod
    def forward(ctx, x, x1, w_x, w_phi, bias, tau: float, mean_pool: bool, lse_pool: bool, cat: bool, link=None):
        hid = w_x.shape[0]
        x1_saved, x1 = x1, like_layout(x1, x)
        if mean_pool:  # mean_c X rides in the GEMM as one more output row of weights 1/c
            w_x = torch.cat([w_x, w_x.new_full((1, w_x.shape[1]), 1.0 / w_x.shape[1])])
        h = proj(w_x, x)
        pools = [h[..., hid:, :] - x1.mean(dim=-2, keepdim=True).unsqueeze(1)] if mean_pool else []
        if lse_pool:
            pools.append(_lse_pool(x, x1.unsqueeze(1), tau))
        phi = torch.cat(pools, dim=-2) if cat else (pools[0] + pools[1] if len(pools) == 2 else pools[0])
        h = h[..., :hid, :]
        for i in range(phi.shape[-2]):  # 1 or 2 marker channels: rank-1 updates, no GEMM
            h.addcmul_(w_phi[:, i:i + 1].to(h.dtype), phi[..., i:i + 1, :])
        if bias is not None:
            h.add_(bias[:, None].to(h.dtype))
        ctx.tau, ctx.mean_pool, ctx.lse_pool, ctx.cat = tau, mean_pool, lse_pool, cat
        ctx.has_bias, ctx.link, ctx.x_shape = bias is not None, link, x.shape
        ctx.save_for_backward(None if link is not None else x, x1_saved, w_x[:hid], w_phi, phi,
                              pools[-1] if lse_pool else None)
        return h

    @staticmethod
    @first_order
    def backward(ctx, grad_h):
        x, x1, w_x, w_phi, phi, lse = ctx.saved_tensors
        need_x, need_x1, need_w = ctx.needs_input_grad[:3]
        dt = grad_h.dtype
        grad_x = grad_x1 = grad_w_x = None
        if ctx.link is not None:  # the input was not kept: rebuilt from the update's output (or dropped)
            x = ctx.link.take(ctx.x_shape) if need_x or need_x1 or need_w else ctx.link.clear()
        grad_phi = proj(w_phi.t(), grad_h)  # (b, a, m, n)
        grad_a = grad_phi[..., :1, :] if ctx.mean_pool else None
        grad_p = (grad_phi[..., -1:, :] if ctx.cat else grad_phi) if ctx.lse_pool else None
        if need_x or need_x1 or need_w:  # dL/dX = dL/dD + w_x^T dL/dh in one buffer, and dL/dw_x, in one pass
            x1 = like_layout(x1, input_layout(x))
            grad_x, grad_x1, grad_w_x = _pool_grads(x, x1.unsqueeze(1), lse, ctx.tau, grad_a, grad_p, w_x.t(),
                                                    grad_h, need_x=need_x, need_x1=need_x1, need_w=need_w)
        grad_w_phi = narrow_weight_grad(grad_h, phi.to(dt), (0, 1)) if ctx.needs_input_grad[3] else None
        grad_bias = grad_h.sum((0, 1, 3)) if ctx.has_bias and ctx.needs_input_grad[4] else None
        return grad_x, grad_x1, grad_w_x, grad_w_phi, grad_bias, None, None, None, None, None
