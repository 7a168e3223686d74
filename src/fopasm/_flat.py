"""The FoP-ASM block on whole tensors with few operators: the path for GPUs, small maps and compilers.

The same equations as the block-by-block Functions of :mod:`fopasm._ops` and :mod:`fopasm._update`
(LFX, Sec. III-D), written as one straight line of standard operators that autograd differentiates:

    D = X - X_c;  Phi = mean_c D + tau * logsumexp_c(D / tau)       (merge="add")
    Z = W_q Phi + b_q;  h = W_down^z Z + W_down^x X + b_down          (W_down on [Z, X], unconcatenated)
    r = W_up act(h) + b_up                                           the angular residual
    r* = {X_c, r_2..r_S};  r^S = W_up^S (W_down^S r* + b_down^S) + b_up^S
    X^ = X + gamma * Dropout(r^S);  L_reg = ||r* - r^S||^2 / (S*C*H*W)

Every GEMM is one call with its bias as the accumulator: on NHWC (channels-last) views, as CMNeXt's
hub hands them over, one ``addmm`` over all pixel tokens, whose weight gradient is one GEMM too, and
the chain stays NHWC; on NCHW views a batched ``baddbmm`` with the weights broadcast over the views
(a view, no copy). The weights are read from the convolutions' 4-d weights by ``flatten`` (whose
gradient is a view too); the centers and the auxiliary views go through the subspace as one batch
(centers first, so the auxiliary views and their gradients stay one contiguous block), and each
weight enters the graph once. No pixel-block loops: one block at
MiT-B2's stage-1 shape dispatches 17 operators forward and 67 forward and backward (23 and 71 on
the CPU, below), whatever the map size (``benchmarks/bench_dispatch.py``). On a GPU each is at
least one kernel launch; under ``torch.compile`` the element-wise chains fuse. What this path gives
up against the blocked one is memory and arithmetic: autograd keeps the residuals ``r`` of every
view (and the inputs) for backward, and ``r`` is formed; the blocked path keeps it factored and
saves no copy of the input.

Two steps differ on the CPU in eager mode, where x86 computes subnormal results of ``exp`` up to 70x
slower and ``bernoulli_`` is slow: the log-sum-exp's inputs are floored 80 below the channel maximum
(a term below ``e^-80`` of the largest is below float32 resolution), and dropout draws 16-bit keep
masks (:func:`~fopasm._update.dropout_keep_mask`, one draw for all views). Elsewhere it is
``torch.logsumexp`` and ``torch.native_dropout`` (one fused kernel).

Shapes: views folded into the leading dim, channels at dim -2, pixels at dim -1, any strides.
"""

from __future__ import annotations

import torch
from torch import Tensor

from ._ops import _EXP_FLOOR, like_layout, tracing
from ._update import dropout_keep_mask
from .functional import avg_lowpass

__all__ = ["flat_block"]

#: Use the CPU's own steps (floored log-sum-exp, 16-bit dropout masks) on CPU tensors in eager mode.
#: ``benchmarks/bench_dispatch.py`` turns it off to count, on a CPU, what every other device runs.
CPU_STEPS = True


def _tokens(x: Tensor) -> Tensor | None:
    """``x`` (``(B, c, n)``) as its ``(B*n, c)`` matrix of pixel tokens (a view) if its memory is NHWC, else None."""
    t = x.transpose(-1, -2)
    return t.reshape(-1, x.shape[-2]) if t.is_contiguous() and x.numel() else None


def _dense(*ts: Tensor) -> tuple[Tensor, ...]:
    """The tensors as views whose memory order is their index order, if they share an NHWC layout.

    An element-wise loss or reduction over such views hands back its gradient in the same layout,
    so nothing upstream copies it into another one.
    """
    if all(t.dim() >= 2 and t.transpose(-1, -2).is_contiguous() and not t.is_contiguous() for t in ts):
        return tuple(t.transpose(-1, -2) for t in ts)
    return ts


def _gemm(w: Tensor, x: Tensor, b: Tensor | None, tokens: bool | None = None) -> Tensor:
    """``w @ x + b`` over ``x``: ``(B, i, n)``, ``w``: ``(o, i)``, ``b``: ``(o,)`` or ``(B, o, n)`` -> ``(B, o, n)``.

    On NHWC (channels-last) ``x`` one GEMM over all ``B*n`` pixel tokens (``addmm``), its result NHWC
    too, so a chain of them stays in that layout; its weight gradient is one GEMM as well. Otherwise
    one batched GEMM with ``w`` broadcast over ``B`` and the bias as the accumulator. ``tokens``
    forces one of the two (for ``x`` of one channel, which is both).
    """
    w = w.to(x.dtype)
    t = _tokens(x) if tokens is not False else None
    acc = None if b is None else b.to(x.dtype) if b.dim() == 1 else _tokens(b)
    if t is not None and (b is None or acc is not None):
        y = torch.mm(t, w.t()) if acc is None else torch.addmm(acc, t, w.t())
        return y.view(x.shape[0], x.shape[-1], w.shape[0]).transpose(-1, -2)
    wb = w.expand(x.shape[0], *w.shape)
    if b is None:
        return torch.bmm(wb, x)
    return torch.baddbmm(b.to(x.dtype)[:, None] if b.dim() == 1 else b, wb, x)


def _marker(mk, x: Tensor, x1: Tensor, hw: tuple[int, int], cpu: bool) -> Tensor:
    """Phi of every view, ``(b, a, 1 or 2, n)``, from ``x``: ``(b, a, c, n)``, ``x1``: ``(b, 1, c, n)``."""
    diff = x - x1
    if mk.lowpass > 1:  # the low-pass acts on D itself
        diff = avg_lowpass(diff.unflatten(-1, hw), mk.lowpass).flatten(-2)
    if diff.dtype == torch.float16 and mk.lse_pool:  # D / tau overflows float16 for |D| > 4.6e3
        diff = diff.float()
    pools = [diff.mean(dim=-2, keepdim=True)] if mk.mean_pool else []
    if mk.lse_pool:
        scaled = diff * (1.0 / mk.tau)
        if cpu:  # exp() never sees an exponent below -80: no subnormal results. In place and outside
            # autograd: a floored term's gradient, its softmax weight, is below e^-80 either way.
            with torch.no_grad():
                torch.maximum(scaled, scaled.amax(dim=-2, keepdim=True).add_(_EXP_FLOOR), out=scaled)
        lse = torch.logsumexp(scaled, dim=-2, keepdim=True)
        if mk.mean_pool and mk.merge == "add":
            return torch.add(pools[0], lse, alpha=mk.tau)  # A + P in one step
        pools.append(lse * mk.tau)
    return pools[0] if len(pools) == 1 else torch.cat(pools, dim=-2)


def _hidden(mk, x: Tensor, phi: Tensor) -> Tensor:
    """``h = W_down([W_q Phi + b_q, X]) + b_down`` as three GEMMs, no concatenation: ``(b*a, hid, n)``.

    (The blocked path folds ``W_q`` into ``W_down``; here that would cost more operators than the
    ``embed_dim``-channel ``Z`` costs arithmetic.)
    """
    c, d = x.shape[-2], mk.embed_dim
    w_z, w_x = mk.down.weight.flatten(1).split([d, c], dim=1)
    tokens = _tokens(x) is not None  # Z in the layout of X
    z = _gemm(mk.proj.weight.flatten(1), phi.flatten(0, 1).to(x.dtype), mk.proj.bias, tokens)  # W_q Phi + b_q
    return _gemm(w_x, x, _gemm(w_z, z, mk.down.bias))


class _MaskedUpdate(torch.autograd.Function):
    """``views + gamma / rate * keep * r`` with a 16-bit keep mask drawn here (the CPU's eager dropout)."""

    @staticmethod
    def forward(ctx, views: Tensor, r: Tensor, gamma: Tensor, p: float):
        keep, rate = dropout_keep_mask(r.shape, p, r.device, cl=_tokens(r) is not None and r.shape[-1] > 1)
        keep = keep.to(r.dtype)
        coef = gamma.item() / rate
        ctx.save_for_backward(r, keep)
        ctx.coef, ctx.rate = coef, rate
        return torch.addcmul(views, r, keep, value=coef)

    @staticmethod
    def backward(ctx, grad):
        r, keep = ctx.saved_tensors
        masked = keep * grad  # in the layout of keep, which is that of r
        grad_gamma = None
        if ctx.needs_input_grad[2]:
            m, rr = _dense(masked, r.to(masked.dtype))
            grad_gamma = torch.dot(m.reshape(-1), rr.reshape(-1)).mul_(1.0 / ctx.rate)
        return grad, masked.mul_(ctx.coef) if ctx.needs_input_grad[1] else None, grad_gamma, None


def _update(views: Tensor, r: Tensor, gamma: Tensor, p: float, cpu: bool) -> Tensor:
    """``X^ = X + gamma * Dropout_p(r)``."""
    if p > 0 and cpu:
        return _MaskedUpdate.apply(views, r, gamma, p)
    r = torch.native_dropout(r, p, True)[0] if p > 0 else r
    # gamma as it is (float32): under float16 autocast its gradient, a sum over every pixel, stays finite
    return torch.addcmul(views, r, gamma)


def _cat_views(x1: Tensor, x: Tensor) -> Tensor:
    """The centers ``x1`` (``(b, c, n)``), then every auxiliary view ``x`` (``(b*a, c, n)``): ``(b + b*a, c, n)``.

    Concatenated along the batch, not per sample, so the auxiliary views stay one contiguous block
    (their gradients too), in the layout of ``x`` (NHWC when ``x`` is).
    """
    if _tokens(x if x.numel() else x1) is not None:  # (no auxiliary view: the layout of the centers)
        return torch.cat([x1.transpose(-1, -2), x.transpose(-1, -2)]).transpose(-1, -2)
    return torch.cat([x1, x])


def flat_block(block, center: Tensor, aux: Tensor) -> tuple[Tensor, Tensor, Tensor | None]:
    """``(center_hat, aux_hat, reg_loss)`` of a :class:`~fopasm.FoPASM` with its marker on, on whole tensors.

    ``reg_loss`` is None when the block has no regularization.
    """
    mk, sub = block.marker, block.subspace
    b, a, c, hh, ww = aux.shape
    cpu = CPU_STEPS and aux.device.type == "cpu" and not tracing()
    x, x1 = aux.flatten(-2).flatten(0, 1), center.flatten(-2)  # (b*a, c, n), (b, c, n)
    phi = _marker(mk, x.unflatten(0, (b, a)), x1.unsqueeze(1), (hh, ww), cpu)  # (b, a, 1 or 2, n)
    h = _hidden(mk, x, phi)  # (b*a, hid, n)
    r = _gemm(mk.up.weight.flatten(1), mk.act(h), mk.up.bias)  # (b*a, c, n)
    p = sub.drop.p if sub.training else 0.0
    if not sub.project:  # the residuals update the auxiliary views directly; the center passes
        return center, _update(x, r, sub.gamma, p, cpu).reshape(aux.shape), None
    r_star = _cat_views(x1.to(r.dtype), r)  # r* of every view: (b + b*a, c, n)
    w_d, w_u = sub.down.weight.flatten(1), sub.up.weight.flatten(1)
    r_proj = _gemm(w_u, _gemm(w_d, r_star, sub.down.bias), sub.up.bias)  # r^S of every view
    views = _cat_views(x1, x)  # in the memory layout of aux, so a fresh block returns its inputs exactly
    center_hat, aux_hat = _update(views, r_proj, sub.gamma, p, cpu).split([b, b * a])  # one gradient op
    # Each output in its input's layout (LFX's center is NCHW, its views NHWC): what follows computes
    # on the same strides as without the block.
    center_hat = like_layout(center_hat, x1).reshape(center.shape)
    aux_hat = aux_hat.reshape(aux.shape)
    if block.reg is None:
        return center_hat, aux_hat, None
    # ||r* - r^S||^2 / (S*C*H*W), averaged over the batch: the mean squared error (float32 under autocast)
    r_star, r_proj = _dense(r_star, r_proj)
    if r_star.dtype in (torch.float16, torch.bfloat16):
        r_star, r_proj = r_star.float(), r_proj.float()
    loss = torch.nn.functional.mse_loss(r_star, r_proj)
    return center_hat, aux_hat, loss if block.reg.weight == 1.0 else loss * block.reg.weight
