"""Fused operations behind the FoP-ASM block (LFX, Sec. III-D): fewer passes over the views, less saved.

FoP-ASM is 1.4% of LFX-B2's multiply-accumulates but runs on every auxiliary view at full stage
resolution, so its cost is passes over ``(b, a, c, n)`` tensors, not arithmetic. Three
``torch.autograd.Function`` s keep those passes and the tensors saved for backward few:

- :class:`ChannelPool`: ``A = mean_c D`` and ``P = tau * logsumexp_c(D / tau)`` with ``D = X - X_c``.
  Saves the inputs and ``P``; backward recomputes the softmax weights ``exp((D - P) / tau)``
  instead of keeping ``D`` or the exponentials.
- :class:`MarkerHidden`: the pooling and ``W_down^x X + w_phi Phi + b`` in one Function, so backward
  writes ``dL/dX`` once (pooling gradients, then the GEMM accumulated into the same buffer).
- :class:`AffineUpdate`: ``X + gamma * Dropout(W z + b)`` for a low-rank ``z``. Saves ``z`` and the
  dropout mask (bool), never ``W z + b``; the gradients of ``W``, ``b`` and ``gamma`` all come from
  one GEMM ``(mask * dL/dout) @ [z; 1]^T``.

Shapes: views folded into leading dims, channels at dim -2, pixels ``n = h * w`` at dim -1. Any
strides work (the GEMMs take channels-last views without copies).
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = [
    "AffineUpdate", "ChannelPool", "MarkerHidden", "SquaredError", "channels_last", "dropout_keep_mask", "like_layout",
    "over_views", "proj",
]

_EXP_FLOOR = -80.0  # exp(-80) = 1.8e-35 is still a normal float32


def channels_last(x: Tensor) -> bool:
    """Whether ``x`` (``(..., c, n)``) holds each pixel's channels contiguously (an NHWC/token layout)."""
    return x.shape[-1] > 1 and x.shape[-2] > 1 and x.stride(-2) == 1


def like_layout(t: Tensor, x: Tensor) -> Tensor:
    """``t`` in the memory layout of ``x`` (a copy only when they differ), so element-wise ops stay contiguous."""
    if channels_last(x) == channels_last(t):
        return t
    return t.transpose(-1, -2).contiguous().transpose(-1, -2) if channels_last(x) else t.contiguous()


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
    s = d.sub_(m).mul_(1.0 / tau).clamp_(min=_EXP_FLOOR).exp_().sum(dim=-2, keepdim=True)
    return s.log_().mul_(tau).add_(m)


def _softmax_weights(x: Tensor, x1: Tensor | None, p: Tensor, tau: float) -> Tensor:
    """``dP/dD = exp((D - P) / tau)``, recomputed from the inputs (a fresh tensor)."""
    return _diff(x, x1).sub_(p).mul_(1.0 / tau).clamp_(min=_EXP_FLOOR).exp_()


def _pixel_blocks(n: int, rows: int) -> list[slice]:
    """Pixel ranges whose ``rows x pixels`` float32 working set (about 1 MiB) stays in L2 (maps over 4 MiB).

    The pooling is a chain of element-wise passes; run block by block, all but the first read hit the
    cache and the temporaries are small enough to be reused instead of page-faulted in. Under
    ``torch.compile`` one block: the compiler fuses the chain into a single kernel itself.
    """
    if torch.compiler.is_compiling() or rows * n <= 1 << 20:  # small maps: dispatches would cost more
        return [slice(0, n)]
    step = max(512, (1 << 18) // max(rows, 1))
    return [slice(i, min(i + step, n)) for i in range(0, n, step)]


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


def _pool_grads(x: Tensor, x1: Tensor | None, lse: Tensor | None, tau: float, grad_a: Tensor | None,
                grad_p: Tensor | None, w_t: Tensor | None = None, grad_h: Tensor | None = None,
                need_x1: bool = True) -> tuple[Tensor, Tensor | None]:
    """``dL/dx = dL/dD (+ w_t @ grad_h)`` and ``dL/dx1 = -sum_views dL/dD``, block by block.

    ``dL/dD = grad_a / c + grad_p * exp((D - P) / tau)``: the softmax weights are recomputed from the
    inputs and ``P``, never stored. ``x``: ``(b, a, c, n)``, ``x1``: ``(b, 1, c, n)`` or None.
    """
    c, n = x.shape[-2:]
    dt = (grad_p if grad_p is not None else grad_a).dtype

    def block(b: slice) -> tuple[Tensor, Tensor | None]:
        ga = None if grad_a is None else grad_a[..., b] / c
        if grad_p is not None:
            e = _softmax_weights(x[..., b], None if x1 is None else x1[..., b], lse[..., b], tau)
            gd = e.mul_(grad_p[..., b]) if ga is None else torch.addcmul(ga, e, grad_p[..., b])
        else:
            gd = ga.expand(*x.shape[:-1], b.stop - b.start)
        gx1 = -over_views(gd, torch.sum) if need_x1 and x1 is not None else None
        gd = gd.to(dt)
        gx = proj_add_(gd, w_t, grad_h[..., b]) if w_t is not None and gd.stride(-2) != 0 else \
            (proj(w_t, grad_h[..., b], out=gd) if w_t is not None else gd)
        return gx, gx1

    blocks = _pixel_blocks(n, x[..., :1].numel())
    if len(blocks) == 1:
        gx, gx1 = block(blocks[0])
        return gx.expand_as(x).contiguous() if gx.stride(-2) == 0 else gx, gx1
    grad_x = x.new_empty(x.shape, dtype=dt)
    grad_x1 = x.new_empty(x.shape[:1] + x.shape[2:], dtype=dt) if need_x1 and x1 is not None else None
    for b in blocks:  # each block's result is written while it is still in cache
        gx, gx1 = block(b)
        grad_x[..., b] = gx
        if grad_x1 is not None:
            grad_x1[..., b] = gx1
    return grad_x, grad_x1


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
    def backward(ctx, grad):
        x, x1, lse = ctx.saved_tensors
        grad_a = grad[..., :1, :] if ctx.mean_pool else None
        grad_p = grad[..., -1:, :] if ctx.lse_pool else None
        grad_x, grad_x1 = _pool_grads(x, x1, lse, ctx.tau, grad_a, grad_p, need_x1=ctx.needs_input_grad[1])
        return grad_x, None if grad_x1 is None else grad_x1.unsqueeze(1), None, None, None


class MarkerHidden(torch.autograd.Function):
    """``h = w_x @ x + w_phi @ Phi + bias``, Phi the merged poolings of ``D = x - x1``.

    ``x``: ``(b, a, c, n)``; ``x1``: ``(b, c, n)``; ``w_x``: ``(hid, c)``; ``w_phi``: ``(hid, m)`` with
    ``m = 2`` for ``cat`` (both poolings), else 1; ``bias``: ``(hid,)`` or None. Returns ``(b, a, hid, n)``.
    """

    @staticmethod
    def forward(ctx, x, x1, w_x, w_phi, bias, tau: float, mean_pool: bool, lse_pool: bool, cat: bool):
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
        ctx.has_bias = bias is not None
        ctx.save_for_backward(x, x1_saved, w_x[:hid], w_phi, phi, pools[-1] if lse_pool else None)
        return h

    @staticmethod
    def backward(ctx, grad_h):
        x, x1, w_x, w_phi, phi, lse = ctx.saved_tensors
        dt = grad_h.dtype
        x1 = like_layout(x1, x)
        grad_phi = proj(w_phi.t(), grad_h)  # (b, a, m, n)
        grad_a = grad_phi[..., :1, :] if ctx.mean_pool else None
        grad_p = (grad_phi[..., -1:, :] if ctx.cat else grad_phi) if ctx.lse_pool else None
        grad_x = grad_x1 = None
        if ctx.needs_input_grad[0] or ctx.needs_input_grad[1]:  # dL/dX = dL/dD + w_x^T dL/dh, one buffer
            grad_x, grad_x1 = _pool_grads(x, x1.unsqueeze(1), lse, ctx.tau, grad_a, grad_p, w_x.t(), grad_h,
                                          need_x1=ctx.needs_input_grad[1])
        grad_w_x = torch.matmul(grad_h, x.transpose(-1, -2).to(dt)).sum((0, 1)) if ctx.needs_input_grad[2] else None
        grad_w_phi = torch.matmul(grad_h, phi.transpose(-1, -2).to(dt)).sum((0, 1)) if ctx.needs_input_grad[3] else None
        grad_bias = grad_h.sum((0, 1, 3)) if ctx.has_bias and ctx.needs_input_grad[4] else None
        return grad_x, grad_x1, grad_w_x, grad_w_phi, grad_bias, None, None, None, None


def dropout_keep_mask(shape: torch.Size, p: float, device: torch.device, cl: bool = False) -> tuple[Tensor, float]:
    """A Bernoulli keep mask (bool) with drop probability ``p`` quantized to 1/65536, and its keep rate.

    Sixteen random bits per element, four from each 64-bit draw: a quarter of the draws of
    ``bernoulli_``, which dominates dropout's cost on CPU. The returned keep rate is the exact one of
    the quantized threshold, so scaling by its inverse keeps ``E[out]`` unbiased. ``cl=True`` lays the
    mask out channels-last (the last two dims swapped in memory), like the tensor it masks.
    """
    n = 1
    for s in shape:
        n *= s
    drop = round(p * 65536)
    bits = torch.empty((n + 3) // 4, dtype=torch.int64, device=device).random_(-(2**63), None)
    keep = bits.view(torch.int16)[:n] >= drop - 32768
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

    ``w``: ``(c, k)``; ``bias``: ``(c,)`` or None; ``gamma``: 0-dim; ``p``: the dropout rate (0 = off).
    The residual ``w @ z + bias`` is never saved: backward recomputes nothing aux-sized but
    ``mask * dL/dout``, from which one GEMM with ``[z; 1]`` gives dL/dw, dL/dbias and dL/dgamma. Both
    directions run block by block over pixels, so the residual and ``mask * dL/dout`` live in cache.
    """

    @staticmethod
    def forward(ctx, x, z, w, bias, gamma, p: float):
        ones = [z.new_ones(z.shape[0], 1, z.shape[2])] if bias is not None else []
        z1 = torch.cat([z] + ones, dim=1)  # [z; 1]: the bias rides in the GEMM
        w1 = torch.cat([w, bias[:, None]], dim=1) if bias is not None else w
        cl = channels_last(x)  # the result keeps the layout of x (a fresh block is exactly the identity)
        keep, rate = dropout_keep_mask(x.shape, p, x.device, cl) if p > 0 else (None, 1.0)
        w1c = (w1 * (gamma / rate)).to(z1.dtype)

        def block(b: slice) -> Tensor:
            if keep is None:
                return proj(w1c, z1[..., b], out=x[..., b], cl=cl)  # x + w z in the GEMM itself
            return torch.addcmul(x[..., b], proj(w1c, z1[..., b], cl=cl), keep[..., b].to(x.dtype))

        blocks = _pixel_blocks(x.shape[-1], x[..., :1].numel())
        if len(blocks) == 1:
            out = block(blocks[0])
        else:  # each block written straight into the result: one pass over it
            out = torch.empty_like(x)
            for b in blocks:
                o, zb = out[..., b], z1[..., b]
                if keep is None:
                    proj_add_(o.copy_(x[..., b]), w1c, zb)
                else:
                    torch.addcmul(x[..., b], proj(w1c, zb, cl=cl), keep[..., b].to(x.dtype), out=o)
        ctx.save_for_backward(z1, w1, gamma, keep)
        ctx.rate, ctx.has_bias, ctx.k = rate, bias is not None, z.shape[1]
        return out

    @staticmethod
    def backward(ctx, grad):
        z1, w1, gamma, keep = ctx.saved_tensors
        coef = gamma / ctx.rate
        w_t = (w1[:, : ctx.k] * coef).t()
        need_z = ctx.needs_input_grad[1]
        qs = []

        def block(b: slice) -> Tensor | None:
            gm = grad[..., b] if keep is None else grad[..., b] * keep[..., b].to(grad.dtype)
            qs.append(torch.matmul(gm, z1[..., b].transpose(-1, -2).to(gm.dtype)).sum(0))  # (c, k [+1])
            return proj(w_t, gm) if need_z else None

        n = grad.shape[-1]
        out = grad.new_empty(z1.shape[0], ctx.k, n) if need_z else None
        grad_z = _blockwise(n, grad[..., :1].numel(), block, out)
        q = qs[0] if len(qs) == 1 else torch.stack(qs).sum(0)
        grad_w1 = q * coef
        # <w, q>: a sum with much cancellation, so in float64 (the operands are small matrices)
        grad_gamma = (q.double() * w1.double()).sum().to(gamma.dtype) / ctx.rate if ctx.needs_input_grad[4] else None
        grad_bias = grad_w1[:, ctx.k] if ctx.has_bias else None
        return grad, grad_z, grad_w1[:, : ctx.k], grad_bias, grad_gamma, None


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
    def backward(ctx, grad):
        x, z, w, bias = ctx.saved_tensors
        e = _residual(x, z, w, bias).mul_(2 * grad)
        grad_z = proj(-w.t(), e) if ctx.needs_input_grad[1] else None
        grad_w = -torch.matmul(e, z.transpose(-1, -2)).sum(0) if ctx.needs_input_grad[2] else None
        grad_bias = -e.sum((0, 2)) if bias is not None and ctx.needs_input_grad[3] else None
        return e, grad_z, grad_w, grad_bias


def _residual(x: Tensor, z: Tensor, w: Tensor, bias: Tensor | None) -> Tensor:
    e = proj(-w, z, out=x)
    return e if bias is None else e.sub_(bias[:, None].to(e.dtype))
