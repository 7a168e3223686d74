"""The flat path's subspace, update and regularization on the CPU as one ``autograd.Function``.

From the marker's activations ``g`` (one row per auxiliary pixel token) to the block's outputs, on
token matrices (NHWC views, as CMNeXt's hub hands them over), in eager mode on the CPU:

    r = W_up g + b_up;  r* = [X_1; r];  z = W_down^S r* + b_down^S;  r^S = W_up^S z + b_up^S
    X^ = X + gamma * keep / rate * r^S  (the centers' rows in their own tensor, in their layout)
    L_reg = lambda * ||r* - r^S||^2 / (S*C*H*W)

Autograd would run this as a dozen nodes with two concatenations (``r*`` and the views), a split of
the output and its concatenating backward, and ``mse_loss``, whose backward fills and multiplies
buffers of its own. Here the outputs come from one ``addcmul`` each, and backward is written out:
``dL/dr^S = gamma keep / rate * dL/dX^ - 2 lambda' (r* - r^S)``, then the GEMMs of each weight, every
one with the pixel tokens as its long dimension. The dropout mask is drawn as the flat path draws it
elsewhere (:func:`~fopasm._update.dropout_keep_mask` over all views, the centers first). Two forms:

- :class:`SubspaceUpdate` forms ``r`` (written straight into ``r*``) and the error ``r* - r^S``;
- :class:`FactoredUpdate` never forms the auxiliary views' ``r`` (as the inference form and the
  pixel-block path): their ``z = M g + beta`` with ``M = W_down^S W_up`` (``k x hidden``) and ``beta =
  W_down^S b_up + b_down^S``, and their part of the loss, ``sum_t ||r_t - r^S_t||^2 = sum_t ||E g_t +
  f||^2`` with ``E = W_up - W_up^S M`` and ``f = b_up - W_up^S beta - b_up^S``, from the ``hidden x
  hidden`` Gram matrix ``G = g^T g`` and the sum of ``g``: ``<E^T E, G> + 2 (E^T f) . sum_t g_t + rows
  ||f||^2``. Its backward is as small: ``dL/dg = 2 lambda' (E^T E g + E^T f)``, and ``dL/dE = 2 lambda'
  (E G + f (sum g)^T)`` flows to the weights through ``E``, ``f``, ``M`` and ``beta``, products of
  weights alone. Per auxiliary token that is ``k (hidden + c) + hidden^2`` multiply-accumulates forward
  instead of ``(hidden + 2k) c``, four token-long GEMMs fewer in backward and two forward, and no
  ``(tokens, c)`` residual or error formed or kept; only the centers' ``r^S_1`` is (a quarter of the
  tokens with four auxiliary views). It costs some 30 small operators on the weights more, so it is
  taken where the views have at least :data:`FACTORED_MIN_TOKENS_PER_CHANNEL` tokens a channel
  (:func:`update_function`). One block's training step at the main job's four stages (MiT-B0, 64x64,
  batch 8; 8192/2048/512/128 tokens of 32/64/160/256 channels), factored against formed, side by side:
  0.92 / 0.95 / 0.97 / 1.06.
"""

from __future__ import annotations

import torch
from torch import Tensor

from ._infer import _affine
from ._once import first_order
from ._update import dropout_keep_mask
from .subspace import _bias_error

__all__ = ["FactoredUpdate", "SubspaceUpdate", "update_backward", "update_forward", "update_function"]


def _addmm_into(out: Tensor, bias: Tensor | None, w: Tensor, x: Tensor) -> None:
    """``out = w @ x + bias[:, None]``, written into ``out``."""
    if bias is None:
        torch.mm(w, x, out=out)
    else:
        torch.addmm(bias.unsqueeze(1), w, x, out=out)



def _outputs(center: Tensor, x: Tensor, rp: Tensor, keep: Tensor | None, coef: float,
             out: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """``X^ = X + coef * keep * r^S``: the centers' maps in ``center``'s layout, the views' tokens (into ``out``)."""
    b, c, h, w = center.shape
    rows1 = b * h * w
    rp1 = rp[:rows1].view(b, h, w, c).permute(0, 3, 1, 2)  # the centers' rows as maps
    center_hat = torch.empty_like(center)
    if keep is None:
        torch.add(center, rp1, alpha=coef, out=center_hat)
        return center_hat, torch.add(x, rp[rows1:], alpha=coef, out=out)
    keep1 = keep[:rows1].view(b, h, w, c).permute(0, 3, 1, 2)
    torch.addcmul(center, rp1, keep1, value=coef, out=center_hat)
    return center_hat, torch.addcmul(x, rp[rows1:], keep[rows1:], value=coef, out=out)


def _output_grads(g_center: Tensor | None, g_aux: Tensor | None, rp: Tensor, keep: Tensor | None, bhwc: tuple,
                  rate: float, coef: float, need_gamma: bool) -> tuple[Tensor, Tensor | None]:
    """``(coef * keep * dL/dX^, dL/dgamma)``: every view's as one token matrix, the centers' from their layout."""
    b, h, w, c = bhwc
    rows1 = b * h * w
    d_rp = rp.new_empty(rp.shape)
    gc_tokens = d_rp[:rows1].view(b, h, w, c).permute(0, 3, 1, 2)
    if g_center is None:
        d_rp[:rows1].zero_()
    elif keep is None:
        gc_tokens.copy_(g_center)
    else:
        torch.mul(keep[:rows1].view(b, h, w, c).permute(0, 3, 1, 2), g_center, out=gc_tokens)
    if g_aux is None:
        d_rp[rows1:].zero_()
    elif keep is None:
        d_rp[rows1:].copy_(g_aux)
    else:
        torch.mul(keep[rows1:], g_aux, out=d_rp[rows1:])
    grad_gamma = torch.dot(d_rp.view(-1), rp.view(-1)).mul_(1.0 / rate) if need_gamma else None
    return d_rp.mul_(coef), grad_gamma


#: The factored form pays where the views have at least this many pixel tokens per channel (below, its
#: operators on the weights cost more than the token GEMMs it saves).
FACTORED_MIN_TOKENS_PER_CHANNEL = 2


def update_function(rows: int, channels: int) -> type[torch.autograd.Function]:
    """:class:`FactoredUpdate` for ``rows`` auxiliary tokens of ``channels`` channels where it pays, else :class:`SubspaceUpdate`."""
    return FactoredUpdate if rows >= FACTORED_MIN_TOKENS_PER_CHANNEL * channels else SubspaceUpdate


class _Inner:
    """The part of autograd's ``ctx`` the two forms use, to run them inside another Function.

    Its ``saved_tensors`` are to be saved by that Function (so saved-tensor hooks and version checks
    see them) and handed back before :func:`update_backward`. Every input counts as needing its gradient.
    ``aux_out``: the ``(rows, c)`` tokens the views' outputs are written into (a view of the caller's maps,
    which it can then return as a tensor of its own), or None for a new tensor.
    """

    needs_input_grad = (True,) * 13

    def __init__(self, fn: type[torch.autograd.Function], aux_out: Tensor | None = None) -> None:
        self.fn = fn
        self.aux_out = aux_out
        self.saved_tensors: tuple = ()

    def save_for_backward(self, *tensors) -> None:
        self.saved_tensors = tensors


def update_forward(center, x1, x, g, *args,
                   aux_out: Tensor | None = None) -> tuple[Tensor, Tensor, Tensor | None, _Inner]:
    """The forward of :func:`update_function`'s form, outside autograd: ``(center_hat, aux_hat, loss, inner)``.

    The arguments are those of :class:`SubspaceUpdate`, and ``aux_out`` that of :class:`_Inner`;
    ``inner.saved_tensors`` are what its backward needs.
    """
    inner = _Inner(update_function(x.shape[0], x.shape[1]), aux_out)
    return (*inner.fn.forward(inner, center, x1, x, g, *args), inner)


def update_backward(inner: _Inner, g_center, g_aux, g_loss) -> tuple:
    """The gradients of :func:`update_forward`'s tensor arguments, ``center`` to ``gamma`` (``inner`` as saved)."""
    return inner.fn.grads(inner, g_center, g_aux, g_loss)[:11]


class SubspaceUpdate(torch.autograd.Function):
    """``(center_hat, aux_hat, loss)`` from the centers, the views and the marker's activations.

    ``center``: the center maps ``(b, c, h, w)`` (any layout; ``center_hat`` comes out in it);
    ``x1``: their pixel tokens ``(rows1, c)``; ``x``: the views' tokens ``(rows, c)``; ``g``:
    ``(rows, hidden)``; weights as ``(out, in)`` matrices, biases or None; ``gamma``: 0-dim; ``p``:
    the dropout rate; ``scale``: ``lambda / (S*C*H*W)``, or None without regularization (``loss``
    is then None). ``center_hat`` is ``(b, c, h, w)``, ``aux_hat`` ``(rows, c)``.
    """

    @staticmethod
    def forward(ctx, center, x1, x, g, w_up, b_up, w_sd, b_sd, w_su, b_su, gamma, p: float, scale):
        rows1, c = x1.shape
        star = x1.new_empty(rows1 + x.shape[0], c)  # r* = [X_1; r], r written in place
        star[:rows1].copy_(x1)
        r = star[rows1:]
        if b_up is None:
            torch.mm(g, w_up.t(), out=r)
        else:
            torch.addmm(b_up, g, w_up.t(), out=r)
        zt = torch.mm(w_sd, star.t()) if b_sd is None else torch.addmm(b_sd.unsqueeze(1), w_sd, star.t())  # (k, N)
        rp = torch.mm(zt.t(), w_su.t()) if b_su is None else torch.addmm(b_su, zt.t(), w_su.t())  # r^S, (N, c)
        keep, rate = dropout_keep_mask(rp.shape, p, rp.device) if p > 0 else (None, 1.0)
        coef = float(gamma) / rate
        b, _, h, w = center.shape
        center_hat, aux_hat = _outputs(center, x, rp, keep, coef, getattr(ctx, "aux_out", None))
        loss = err = None
        if scale is not None:
            err = star - rp  # r* - r^S
            flat = err.view(-1)
            loss = torch.dot(flat, flat).mul_(scale)
        ctx.save_for_backward(g, w_up, w_sd, w_su, star, zt, rp, keep, err)
        ctx.meta = (rows1, coef, rate, scale, b_up is not None, b_sd is not None, b_su is not None, (b, h, w, c))
        return center_hat, aux_hat, loss

    @staticmethod
    @first_order
    def backward(ctx, g_center, g_aux, g_loss):
        return SubspaceUpdate.grads(ctx, g_center, g_aux, g_loss)

    @staticmethod
    def grads(ctx, g_center, g_aux, g_loss):
        """The backward's body: :func:`update_backward` calls it with an :class:`_Inner` for ``ctx``
        (compiled autograd traces a Function's ``backward`` only with a context of its own)."""
        g, w_up, w_sd, w_su, star, zt, rp, keep, err = ctx.saved_tensors
        rows1, coef, rate, scale, has_bup, has_bsd, has_bsu, (b, h, w, c) = ctx.meta
        needs = ctx.needs_input_grad
        d_rp, grad_gamma = _output_grads(g_center, g_aux, rp, keep, (b, h, w, c), rate, coef, needs[10])
        loss_on = err is not None and g_loss is not None
        if loss_on:
            two = 2.0 * scale * g_loss
            d_rp.addcmul_(err, two, value=-1.0)  # d||r* - r^S||^2 / dr^S = -2 (r* - r^S)
        # weight gradients as (in, out) products, transposed: MKL runs a product of long-K with a
        # transposed first factor and few output columns ~10x slower (10240 tokens: 1.1 ms vs 0.1 ms)
        grad_w_su = torch.mm(zt, d_rp).t() if needs[8] else None
        grad_b_su = d_rp.sum(0) if has_bsu and needs[9] else None
        d_zt = torch.mm(w_su.t(), d_rp.t())  # (k, N)
        grad_w_sd = torch.mm(d_zt, star) if needs[6] else None
        grad_b_sd = d_zt.sum(1) if has_bsd and needs[7] else None
        # dL/dr* = 2 lambda' (r* - r^S) + W_down^S^T dL/dz
        d_star = torch.mm(d_zt.t(), w_sd)
        if loss_on:
            d_star.addcmul_(err, two)
        d_r = d_star[rows1:]
        grad_w_up = torch.mm(g.t(), d_r).t() if needs[4] else None
        grad_b_up = d_r.sum(0) if has_bup and needs[5] else None
        grad_g = torch.mm(w_up.t(), d_r.t()).t() if needs[3] else None  # (rows, hidden), long side first
        grad_x1 = d_star[:rows1] if needs[1] else None
        return (g_center, grad_x1, g_aux, grad_g, grad_w_up, grad_b_up, grad_w_sd, grad_b_sd, grad_w_su,
                grad_b_su, grad_gamma, None, None)


class FactoredUpdate(torch.autograd.Function):
    """:class:`SubspaceUpdate` with the auxiliary views' residuals kept factored (see the module's doc).

    The same arguments, the same results (to rounding), the same dropout draws.
    """

    @staticmethod
    def forward(ctx, center, x1, x, g, w_up, b_up, w_sd, b_sd, w_su, b_su, gamma, p: float, scale):
        rows1, c = x1.shape
        rows = x.shape[0]
        gt = g.t()  # (hidden, rows): contiguous where the marker computed g transposed (a narrow GEMM)
        mat, beta = w_sd @ w_up, _affine(w_sd, b_up, b_sd)  # M (k, hidden), beta (k,) or None
        zt = x1.new_empty(w_sd.shape[0], rows1 + rows)  # z^T of every token, the centers first
        _addmm_into(zt[:, :rows1], b_sd, w_sd, x1.t())  # z_1 = W_down^S X_1 + b_down^S
        _addmm_into(zt[:, rows1:], beta, mat, gt)  # z = M g + beta
        rp = torch.mm(zt.t(), w_su.t()) if b_su is None else torch.addmm(b_su, zt.t(), w_su.t())  # r^S, (N, c)
        keep, rate = dropout_keep_mask(rp.shape, p, rp.device) if p > 0 else (None, 1.0)
        coef = float(gamma) / rate
        b, _, h, w = center.shape
        center_hat, aux_hat = _outputs(center, x, rp, keep, coef, getattr(ctx, "aux_out", None))
        loss = e1 = e = ete = f = etf = gram = gsum = None
        if scale is not None:
            e1 = torch.sub(x1, rp[:rows1], out=torch.empty_like(rp[:rows1]))  # r*_1 - r^S_1, contiguous
            flat = e1.view(-1)
            loss = torch.dot(flat, flat)
            if rows:  # sum_t ||E g_t + f||^2 = <E^T E, G> + 2 (E^T f) . sum_t g_t + rows ||f||^2
                e = torch.addmm(w_up, w_su, mat, alpha=-1.0)  # (c, hidden)
                ete, gram = e.t() @ e, gt @ g
                loss.add_(torch.dot(ete.view(-1), gram.view(-1)))
                f = _bias_error(b_up, w_su, beta, b_su)  # (c,) or None
                if f is not None:
                    gsum, etf = gt.sum(1), torch.mv(e.t(), f)
                    loss.add_(torch.dot(etf, gsum), alpha=2.0).add_(torch.dot(f, f), alpha=rows)
            loss.mul_(scale)
        ctx.save_for_backward(x1, g, w_up, b_up, w_sd, w_su, mat, beta, zt, rp, keep, e1, e, ete, f, etf, gram, gsum)
        ctx.meta = (rows1, coef, rate, scale, b_sd is not None, b_su is not None, (b, h, w, c))
        return center_hat, aux_hat, loss

    @staticmethod
    @first_order
    def backward(ctx, g_center, g_aux, g_loss):
        return FactoredUpdate.grads(ctx, g_center, g_aux, g_loss)

    @staticmethod
    def grads(ctx, g_center, g_aux, g_loss):
        """The backward's body: :func:`update_backward` calls it with an :class:`_Inner` for ``ctx``
        (compiled autograd traces a Function's ``backward`` only with a context of its own)."""
        x1, g, w_up, b_up, w_sd, w_su, mat, beta, zt, rp, keep, e1, e, ete, f, etf, gram, gsum = ctx.saved_tensors
        rows1, coef, rate, scale, has_bsd, has_bsu, (b, h, w, c) = ctx.meta
        needs = ctx.needs_input_grad
        rows = g.shape[0]
        d_rp, grad_gamma = _output_grads(g_center, g_aux, rp, keep, (b, h, w, c), rate, coef, needs[10])
        loss_on = e1 is not None and g_loss is not None
        if loss_on:
            two = 2.0 * scale * g_loss
            d_rp[:rows1].addcmul_(e1, two, value=-1.0)  # d||X_1 - r^S_1||^2 / dr^S_1 = -2 (X_1 - r^S_1)
        # weight gradients as (in, out) products, transposed: MKL runs a product of long-K with a
        # transposed first factor and few output columns ~10x slower (10240 tokens: 1.1 ms vs 0.1 ms)
        grad_w_su = torch.mm(zt, d_rp).t()  # (c, k)
        grad_b_su = d_rp.sum(0) if has_bsu else None
        d_zt = torch.mm(w_su.t(), d_rp.t())  # (k, N)
        d1, da = d_zt[:, :rows1], d_zt[:, rows1:]
        # the centers: z_1 = W_down^S X_1 + b_down^S
        grad_x1 = None
        if needs[1]:
            grad_x1 = torch.mm(d1.t(), w_sd)
            if loss_on:
                grad_x1.addcmul_(e1, two)
        grad_w_sd = torch.mm(d1, x1)  # (k, c)
        # the views: z = M g + beta, and their loss through E, f (products of weights and G, sum g)
        d_beta = da.sum(1) if beta is not None else None
        d_mat = torch.mm(da, g)  # (k, hidden)
        grad_g = None
        if needs[3]:
            d_gt = torch.mm(mat.t(), da)  # (hidden, rows)
            if loss_on and e is not None:
                d_gt.addmm_(ete, g.t(), alpha=two)  # + 2 lambda' E^T E g
                if f is not None:
                    d_gt.add_(etf.unsqueeze(1), alpha=two)  # + 2 lambda' E^T f
            grad_g = d_gt.t()
        grad_w_up = torch.mm(w_sd.t(), d_mat)  # M = W_down^S W_up
        grad_b_up = None
        if loss_on and e is not None:
            d_e = torch.mm(e, gram)  # dL/dE = 2 lambda' (E G + f (sum g)^T)
            if f is not None:
                d_e.addr_(f, gsum)
                d_f = torch.addmv(f, e, gsum, beta=float(rows)).mul_(two)  # dL/df = 2 lambda' (E sum g + rows f)
            d_e.mul_(two)
            grad_w_up.add_(d_e)  # E = W_up - W_up^S M
            grad_w_su.sub_(d_e @ mat.t())
            d_m2 = w_su.t() @ d_e  # E's part of dL/dM, through W_down^S and W_up
            grad_w_sd.addmm_(d_m2, w_up.t(), alpha=-1.0)
            grad_w_up.addmm_(w_sd.t(), d_m2, alpha=-1.0)
            if f is not None:  # f = b_up - W_up^S beta - b_up^S
                if beta is not None:
                    grad_w_su.addr_(d_f, beta, alpha=-1.0)
                    d_beta.addmv_(w_su.t(), d_f, alpha=-1.0)
                if grad_b_su is not None:
                    grad_b_su.sub_(d_f)
                if b_up is not None:
                    grad_b_up = d_f
        grad_w_sd.addmm_(d_mat, w_up.t())  # M = W_down^S W_up
        grad_b_sd = None
        if d_beta is not None:  # beta = W_down^S b_up + b_down^S
            if b_up is not None:
                grad_w_sd.addr_(d_beta, b_up)
                grad_b_up = torch.mv(w_sd.t(), d_beta) if grad_b_up is None else grad_b_up.addmv_(w_sd.t(), d_beta)
            if has_bsd:
                grad_b_sd = d_beta
        if has_bsd:
            grad_b_sd = d1.sum(1) if grad_b_sd is None else grad_b_sd.add_(d1.sum(1))
        return (g_center, grad_x1, g_aux, grad_g, grad_w_up, grad_b_up, grad_w_sd, grad_b_sd, grad_w_su,
                grad_b_su, grad_gamma, None, None)
