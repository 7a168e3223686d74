"""The FoP-ASM block on whole tensors with few operators: the path for GPUs, small maps and compilers.

The same equations as the block-by-block Functions of :mod:`fopasm._ops` and :mod:`fopasm._update`
(LFX, Sec. III-D), written as one straight line of standard operators that autograd differentiates:

    D = X - X_c;  Phi = mean_c D + tau * logsumexp_c(D / tau)       (merge="add")
    Z = W_q Phi + b_q;  h = W_down^z Z + W_down^x X + b_down          (W_down on [Z, X], unconcatenated)
    r = W_up act(h) + b_up                                           the angular residual
    r* = {X_c, r_2..r_S};  r^S = W_up^S (W_down^S r* + b_down^S) + b_up^S
    X^ = X + gamma * Dropout(r^S);  L_reg = ||r* - r^S||^2 / (S*C*H*W)

The views are handled as pixel tokens, rows of channels. NHWC (channels-last) views, as CMNeXt's hub
hands them over, are one ``(b*a*n, c)`` matrix, a view: every GEMM is one ``addmm`` over all tokens
with its bias as the accumulator (its weight gradient one GEMM too), every reduction over channels
runs along contiguous memory, and the chain stays a chain of 2-d matrices, so Python and autograd
handle few views. NCHW views are ``(b*a, n, c)`` views with the pixels contiguous, and each GEMM a
batched ``baddbmm`` with the weights broadcast over the views (a view, no copy). The weights are read
from the convolutions' 4-d weights by ``flatten`` (whose gradient is a view too); the centers and the
auxiliary views go through the subspace as one batch (centers first, so the auxiliary views and their
gradients stay one contiguous block), and each weight enters the graph once. No pixel-block loops:
one block at MiT-B2's stage-1 shape dispatches 18 operators forward and 69 forward and backward (24
and 74 on the CPU, below), whatever the map size (``benchmarks/bench_dispatch.py``). On a GPU each is
at least one kernel launch; under ``torch.compile`` the element-wise chains fuse. What this path gives
up against the blocked one is memory and arithmetic: autograd keeps the residuals ``r`` of every
view (and the inputs) for backward, and ``r`` is formed; the blocked path keeps it factored and
saves no copy of the input.

Some steps differ on the CPU in eager mode, where ``torch.exp`` is slow (and x86 computes its subnormal
results up to 70x slower), ``bernoulli_`` is slow and the BLAS runs GEMMs with few output columns 3-5x
slower than their transposes: the log-sum-exp comes from ``log_softmax`` (:func:`_marker_cpu`; in
bfloat16 its inputs are floored 80 below the channel maximum, a term below ``e^-80`` of the largest
being below float32 resolution), dropout draws 16-bit keep masks
(:func:`~fopasm._update.dropout_keep_mask`, one draw for all views), on token matrices no GEMM,
forward or backward, has fewer than 16 output columns (:func:`_lin`), and in training on token
matrices the subspace, update and loss are one Function (:mod:`fopasm._flat_update`), and with the
default marker the whole block is (:mod:`fopasm._flat_train`: one autograd node, the views read as
tokens inside it, its log-sum-exp
from powers of 2, :func:`fopasm._infer.lse_offset`, which backward reuses for the softmax). Elsewhere it
is ``torch.logsumexp``, ``torch.native_dropout`` (one fused kernel) and the plain GEMMs.

Shapes: tokens ``(rows, c)`` or ``(views, n, c)`` (:func:`_token_views`); outputs in the inputs' layouts.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterator

import torch
from torch import Tensor

from ._flat_train import TokenBlock, token_block_applies
from ._flat_update import update_function
from ._infer import _affine, channels_last, conv_params
from ._once import first_order
from ._ops import like_layout, tracing
from ._update import dropout_keep_mask
from .functional import _pooled_marker, avg_lowpass

__all__ = ["flat_block"]

#: Use the CPU's own steps (floored log-sum-exp, 16-bit dropout masks, no narrow GEMMs) on CPU tensors in
#: eager mode.
#: ``benchmarks/bench_dispatch.py`` turns it off (:func:`cpu_steps`) to count, on a CPU, what every other
#: device runs, and ``tests/test_core.py`` to check those steps against the per-view reference.
CPU_STEPS = True
#: Output (or input) channels below which a token GEMM is narrow for the CPU's BLAS (see :func:`_lin`).
NARROW = 16


@contextlib.contextmanager
def cpu_steps(enabled: bool) -> Iterator[None]:
    """Within a ``with`` block, take the CPU's own steps on CPU tensors (``True``) or every other device's."""
    global CPU_STEPS
    old, CPU_STEPS = CPU_STEPS, enabled
    try:
        yield
    finally:
        CPU_STEPS = old


def _token_views(center: Tensor, aux: Tensor) -> tuple[Tensor, Tensor]:
    """The views as pixel tokens, rows of channels: ``x`` of the auxiliary views, ``x1`` of the centers.

    NHWC (channels-last) aux, as CMNeXt's hub hands it over: one ``(b*a*n, c)`` matrix, a view, and
    the centers' ``(b*n, c)`` in that layout (a copy if they are NCHW). Otherwise ``(b*a, n, c)`` and
    ``(b, n, c)`` views of the NCHW maps, the pixels contiguous (their GEMMs run batched in that layout).
    """
    c = aux.shape[2]
    t, t1 = aux.permute(0, 1, 3, 4, 2), center.permute(0, 2, 3, 1)
    if t.is_contiguous() and (aux.numel() or t1.is_contiguous()):
        return t.reshape(-1, c), t1.reshape(-1, c)
    return aux.flatten(-2).flatten(0, 1).transpose(-1, -2), center.flatten(-2).transpose(-1, -2)


def _to_maps(t: Tensor, *shapes: torch.Size) -> tuple[Tensor, ...]:
    """Tokens of :func:`_token_views` (either form), stacked as in :func:`_cat_views`, as maps of ``shapes``.

    Views, no copies; split in memory order, so each map's gradient comes back in its layout. One map is
    not split: a split's backward concatenates, which copies the gradient even of a single piece.
    """
    if len(shapes) == 1:
        s = shapes[0]
        if t.dim() == 3:
            return (t.transpose(-1, -2).reshape(s),)
        return (t.view(*s[:-3], s[-2], s[-1], s[-3]).movedim(-1, -3),)
    if t.dim() == 3:  # (views, n, c) with the pixels contiguous: NCHW
        parts = t.transpose(-1, -2).split_with_sizes([math.prod(s[:-3]) for s in shapes])  # products, not quotients:
        # under symbolic shapes (torch.export, dynamic compiles) a quotient of sizes specializes them
        return tuple(p.reshape(s) for p, s in zip(parts, shapes))
    parts = t.split_with_sizes([math.prod(s[:-3]) * s[-2] * s[-1] for s in shapes])  # token rows: NHWC
    return tuple(p.view(*s[:-3], s[-2], s[-1], s[-3]).movedim(-1, -3) for p, s in zip(parts, shapes))


def _dense(*ts: Tensor) -> tuple[Tensor, ...]:
    """The tensors as views whose memory order is their index order, if they share a transposed layout.

    An element-wise loss or reduction over such views hands back its gradient in the same layout,
    so nothing upstream copies it into another one.
    """
    if all(t.dim() >= 2 and t.transpose(-1, -2).is_contiguous() and not t.is_contiguous() for t in ts):
        return tuple(t.transpose(-1, -2) for t in ts)
    return ts


def _lin(x: Tensor, w: Tensor, b: Tensor | None = None, acc: Tensor | None = None, cpu: bool = False) -> Tensor:
    """``x @ w^T + b`` (or ``+ acc``) over pixel tokens, ``w``: ``(o, i)``, in the form of ``x``.

    Token matrices ``(rows, i)``: one GEMM (``addmm``, the bias or ``acc`` as its accumulator). Batched
    ``(B, n, i)`` tokens with the pixels contiguous (NCHW): one batched GEMM ``w @ x^T`` with ``w``
    broadcast over ``B`` (a view, no copy), its result ``(B, n, o)`` in the same layout.

    ``cpu``: on token matrices, no GEMM with fewer than :data:`NARROW` output columns, which run 3-5x
    slower than their transposes in the CPU's BLAS (MKL; 8 columns over 8192 rows: ~0.4 ms against
    ~0.1 ms), in forward or backward. A narrow output (a down-projection to ``hidden_dim`` or ``rank``
    channels) is computed transposed, ``(w @ x^T)^T``: a channel-major view whose backward autograd
    computes in the wide forms too, handing ``x`` its gradient in ``x``'s layout (an ``acc`` must then
    be such a view). From a narrow input (an up-projection) ``w^T`` enters as a row-major copy when ``w``
    needs a gradient, so that autograd computes it as ``x^T @ dL/dy``, ``o`` columns wide, not ``(dL/dy^T @ x)^T``.
    """
    if w.dtype != x.dtype:
        w = w.to(x.dtype)
    if b is not None and b.dtype != x.dtype:
        b = b.to(x.dtype)
    if x.dim() == 2:
        o, i = w.shape
        if cpu and o < NARROW:
            if acc is not None:
                return torch.addmm(acc.t(), w, x.t()).t()
            return (torch.mm(w, x.t()) if b is None else torch.addmm(b.unsqueeze(1), w, x.t())).t()
        wt = w.t()
        if cpu and i < NARROW and w.requires_grad:  # only w's gradient needs the copy
            wt = wt.contiguous()
        if acc is not None:
            return torch.addmm(acc, x, wt)
        return torch.mm(x, wt) if b is None else torch.addmm(b, x, wt)
    wb, xt = w.expand(x.shape[0], *w.shape), x.transpose(-1, -2)
    if acc is not None:
        return torch.baddbmm(acc.transpose(-1, -2), wb, xt).transpose(-1, -2)
    if b is None:
        return torch.bmm(wb, xt).transpose(-1, -2)
    return torch.baddbmm(b[:, None], wb, xt).transpose(-1, -2)


def _marker(mk, d: Tensor, hw: tuple[int, int], cpu: bool) -> Tensor:
    """Phi of every view, ``(b, a, n, 1 or 2)``, from ``D = X - X_c``: ``(b, a, n, c)``."""
    if mk.lowpass > 1:  # the low-pass acts on D itself
        d = avg_lowpass(d.transpose(-1, -2).unflatten(-1, hw), mk.lowpass).flatten(-2).transpose(-1, -2)
    if d.dtype == torch.float16 and mk.lse_pool:  # D / tau overflows float16 for |D| > 4.6e3
        d = d.float()
    if cpu and mk.lse_pool and d.dtype in (torch.float32, torch.float64):
        return _marker_cpu(mk, d)
    # on the CPU (bfloat16) exp() never sees an exponent below -80: no subnormal results
    return _pooled_marker(d, -1, mk.tau, mk.mean_pool, mk.lse_pool, mk.merge, floor=cpu)


def _marker_cpu(mk, d: Tensor) -> Tensor:
    """:func:`_marker` with its log-sum-exp from ``log_softmax`` (the CPU's, float32 or float64).

    ``logsumexp_c S = mean_c S - mean_c log_softmax_c S`` for ``S = D / tau``: one fused kernel forward
    and one backward (``exp`` as PyTorch's softmax kernels vectorize it, about twice as fast here as
    ``torch.exp``, and slowed little where its results are subnormal), against a dozen passes of
    ``logsumexp`` and its gradient. With channel-major ``d`` (NCHW views) it runs over that dimension.
    """
    dim = -1 if d.stride(-1) == 1 or not d.transpose(-1, -2).is_contiguous() else -2
    scaled = (d if dim == -1 else d.transpose(-1, -2)) * (1.0 / mk.tau)
    mean = scaled.mean(dim, keepdim=True)
    ls_mean = torch.log_softmax(scaled, dim).mean(dim, keepdim=True)
    if dim == -2:
        mean, ls_mean = mean.transpose(-1, -2), ls_mean.transpose(-1, -2)
    if mk.mean_pool and mk.merge == "add":  # A + P = tau (2 mean_c S - mean_c log_softmax_c S)
        return torch.sub(mean * (2.0 * mk.tau), ls_mean, alpha=mk.tau)
    lse = torch.sub(mean, ls_mean).mul_(mk.tau)
    return torch.cat([mean * mk.tau, lse], dim=-1) if mk.mean_pool else lse


class _MaskedUpdate(torch.autograd.Function):
    """``views + gamma / rate * keep * r`` with a 16-bit keep mask drawn here (the CPU's eager dropout)."""

    @staticmethod
    def forward(ctx, views: Tensor, r: Tensor, gamma: Tensor, p: float):
        # uint8, in the layout of r: saved at one byte per element, promoted to r's dtype inside each kernel
        keep, rate = dropout_keep_mask(r.shape, p, r.device, cl=r.dim() == 3)
        coef = gamma.item() / rate
        ctx.save_for_backward(r, keep)
        ctx.coef, ctx.rate = coef, rate
        return torch.addcmul(views, r, keep, value=coef)

    @staticmethod
    @first_order
    def backward(ctx, grad):
        r, keep = ctx.saved_tensors
        masked = keep * grad  # in the layout of keep, which is that of r (keep first: its strides decide)
        grad_gamma = None
        if ctx.needs_input_grad[2]:
            m, rr = _dense(masked, r.to(masked.dtype))
            grad_gamma = torch.dot(m.reshape(-1), rr.reshape(-1)).mul_(1.0 / ctx.rate)
        return grad, masked.mul_(ctx.coef) if ctx.needs_input_grad[1] else None, grad_gamma, None


def _update(views: Tensor, r: Tensor, gamma: Tensor, p: float, cpu: bool) -> Tensor:
    """``X^ = X + gamma * Dropout_p(r)``.

    ``cpu``: the CPU's 16-bit dropout mask, eagerly in :class:`_MaskedUpdate`, traced (``torch.compile``) as an
    expression: the compiler's own random numbers for ``native_dropout`` are one scalar Philox draw per element
    on the CPU (4.2 against 1.2 ms for 327,680 elements, compiled).
    """
    if p > 0 and cpu:
        if not tracing():
            return _MaskedUpdate.apply(views, r, gamma, p)
        keep, rate = dropout_keep_mask(r.shape, p, r.device, cl=r.dim() == 3)
        return torch.addcmul(views, r * keep, gamma / rate)
    r = torch.native_dropout(r, p, True)[0] if p > 0 else r
    # gamma as it is (float32): under float16 autocast its gradient, a sum over every pixel, stays finite
    return torch.addcmul(views, r, gamma)


def _plain(*ts: Tensor) -> bool:
    """Whether the tensors share one float32 or float64 dtype, outside autocast (what :mod:`fopasm._flat_update` takes)."""
    return ts[0].dtype in (torch.float32, torch.float64) and all(t.dtype == ts[0].dtype for t in ts) and \
        not torch.is_autocast_enabled("cpu")


def _cat_views(x1: Tensor, x: Tensor) -> Tensor:
    """The centers' tokens ``x1``, then every auxiliary view's ``x``, in their form and layout.

    Concatenated along the batch (or the token rows), not per sample, so the auxiliary views stay one
    contiguous block (their gradients too).
    """
    if x.dim() == 2:
        return torch.cat([x1, x])
    return torch.cat([x1.transpose(-1, -2), x.transpose(-1, -2)]).transpose(-1, -2)


def flat_block(block, center: Tensor, aux: Tensor, need_loss: bool = True, standard: bool = False,
               compiling: bool | None = None) -> tuple[Tensor, Tensor, Tensor | None]:
    """``(center_hat, aux_hat, reg_loss)`` of a :class:`~fopasm.FoPASM` with its marker on, on whole tensors.

    ``reg_loss`` is None when the block has no regularization or ``need_loss`` is False (then it is not
    computed). ``standard``: every device's steps on the CPU too (``fopasm.impl("autograd")``): no fused
    Functions, so the gradients differentiate again. ``compiling``: whether ``torch.compile`` traces, if the
    caller knows (None: asked here).
    """
    # submodules and parameters from the modules' dicts (nn.Module.__getattr__ costs ~2 us a read here)
    mk, sub = block._modules["marker"], block._modules["subspace"]
    b, a, c, hh, ww = aux.shape
    n = hh * ww
    cpu_ops = CPU_STEPS and not standard and aux.is_cpu  # the CPU's GEMM forms and dropout mask
    # and its eager steps (fused Functions, in-place floors)
    cpu = cpu_ops and not (tracing() if compiling is None else compiling)
    p = sub._modules["drop"].p if sub.training else 0.0
    reg = block._modules.get("reg") if need_loss else None
    scale = None if reg is None else reg.weight / ((a + 1) * center.numel())  # lambda / (S*C*H*W)
    if cpu and aux.numel() and channels_last(aux) and token_block_applies(mk, sub):
        mods, sub_mods = mk._modules, sub._modules
        (w_down, b_down), (w_q, b_q) = conv_params(mods["down"]), conv_params(mods["proj"])
        w_up, b_up = conv_params(mods["up"])
        (w_sd, b_sd), (w_su, b_su) = conv_params(sub_mods["down"]), conv_params(sub_mods["up"])
        if _plain(aux, center, w_down, w_up, w_sd, w_su):
            # the CPU's training step on token views with the default marker: the whole block as one Function
            return TokenBlock.apply(
                center, aux, w_down, b_down, w_q, b_q, w_up, b_up, w_sd, b_sd, w_su, b_su,
                sub._parameters["gamma"], (b, a, c, hh, ww), mk.tau, mods["act"].approximate, p, scale)
    x, x1 = _token_views(center, aux)  # (b*a*n, c) and (b*n, c), or (b*a, n, c) and (b, n, c)
    # D = X - X_c on views in memory order, so that X_c's gradient (a sum over the views) comes back in
    # the centers' layout
    xv, x1v = x.view(b, a, n, c), x1.view(b, 1, n, c)
    xd, x1d = _dense(xv, x1v)
    d = xd - x1d if xd is xv else (xd - x1d).transpose(-1, -2)
    phi = _marker(mk, d, (hh, ww), cpu)  # (b, a, n, 1 or 2)
    # h = W_down([W_q Phi + b_q, X]) + b_down as three GEMMs, no concatenation; on the CPU W_q is folded
    # into W_down, as the blocked path does (elsewhere the fold costs more operators than Z costs arithmetic)
    w_z, w_x = mk.down.weight.flatten(1).split([mk.embed_dim, c], dim=1)
    phi = phi.reshape(*x.shape[:-1], phi.shape[-1]).to(x.dtype)
    if cpu:  # W_q folded in: h = W_x X + (W_z W_q) Phi + (W_z b_q + b_down); no embed_dim-wide Z over the tokens
        # (eager only: Inductor's partitioner fails on the weights' product inside activation checkpointing)
        w_phi, bias = w_z @ mk.proj.weight.flatten(1), _affine(w_z, mk.proj.bias, mk.down.bias)
        h = _lin(x, w_x, acc=_lin(phi, w_phi, bias, cpu=cpu), cpu=cpu)
    else:
        z = _lin(phi, mk.proj.weight.flatten(1), mk.proj.bias)
        h = _lin(x, w_x, acc=_lin(z, w_z, mk.down.bias, cpu=cpu_ops), cpu=cpu_ops)
    g = mk.act(h)
    if cpu and sub.project and x.dim() == 2 and _plain(g, x, x1, mk.up.weight, sub.up.weight):
        # on the CPU, the rest as one Function (no concatenations, no mse_loss nodes)
        center_hat, aux_hat, loss = update_function(x.shape[0], c).apply(
            center, x1, x, g, mk.up.weight.flatten(1), mk.up.bias, sub.down.weight.flatten(1), sub.down.bias,
            sub.up.weight.flatten(1), sub.up.bias, sub.gamma, p, scale)
        return center_hat, _to_maps(aux_hat, aux.shape)[0], loss
    r = _lin(g, mk.up.weight.flatten(1), mk.up.bias, cpu=cpu_ops)  # the angular residual of every aux view
    if not sub.project:  # the residuals update the auxiliary views directly; the center passes
        return center, _to_maps(_update(x, r, sub.gamma, p, cpu_ops), aux.shape)[0], None
    r_star = _cat_views(x1.to(r.dtype), r)  # r* of every view, the centers first
    r_proj = _lin(_lin(r_star, sub.down.weight.flatten(1), sub.down.bias, cpu=cpu_ops), sub.up.weight.flatten(1),
                  sub.up.bias, cpu=cpu_ops)
    views = _cat_views(x1, x)  # in the memory layout of aux, so a fresh block returns its inputs exactly
    center_hat, aux_hat = _to_maps(_update(views, r_proj, sub.gamma, p, cpu_ops), center.shape, aux.shape)
    # Each output in its input's layout (LFX's center is NCHW, its views NHWC): what follows computes
    # on the same strides as without the block.
    center_hat = like_layout(center_hat.flatten(-2), center.flatten(-2)).reshape(center.shape)
    if reg is None:
        return center_hat, aux_hat, None
    # lambda ||r* - r^S||^2 / (S*C*H*W), averaged over the batch: the mean squared error (float32 under autocast).
    # The 0-dim tensor mse_loss returns holds its whole elementwise buffer, r*'s size (seen with torch 2.14 on the
    # CPU; not on the meta device), for as long as the loss lives, in a caller's list of the stages' losses too. So
    # off the CPU's small maps its sum is scaled, a tensor of its own (one operator more where lambda is 1)
    r_star, r_proj = _dense(r_star, r_proj)
    if r_star.dtype in (torch.float16, torch.bfloat16):
        r_star, r_proj = r_star.float(), r_proj.float()
    if cpu_ops:
        loss = torch.nn.functional.mse_loss(r_star, r_proj)
        return center_hat, aux_hat, loss if reg.weight == 1.0 else loss * reg.weight
    loss = torch.nn.functional.mse_loss(r_star, r_proj, reduction="sum").mul(reg.weight / r_star.numel())
    return center_hat, aux_hat, loss
