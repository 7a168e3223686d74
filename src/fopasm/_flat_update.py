"""The flat path's subspace, update and regularization on the CPU as one ``autograd.Function``.

From the marker's activations ``g`` (one row per auxiliary pixel token) to the block's outputs, on
token matrices (NHWC views, as CMNeXt's hub hands them over), in eager mode on the CPU:

    r = W_up g + b_up;  r* = [X_1; r];  z = W_down^S r* + b_down^S;  r^S = W_up^S z + b_up^S
    X^ = X + gamma * keep / rate * r^S  (the centers' rows in their own tensor, in their layout)
    L_reg = lambda * ||r* - r^S||^2 / (S*C*H*W)

Autograd would run this as a dozen nodes with two concatenations (``r*`` and the views), a split of
the output and its concatenating backward, and ``mse_loss``, whose backward fills and multiplies
buffers of its own: at the main job's stage 1 those alone take about as long as the GEMMs. Here
``r`` is written straight into ``r*``, the outputs come from one ``addcmul`` each, and backward is
written out: ``dL/dr^S = gamma keep / rate * dL/dX^ - 2 lambda' (r* - r^S)``, then the GEMMs of each
weight, every one with the pixel tokens as its long dimension. The dropout mask is drawn as the flat
path draws it elsewhere (:func:`~fopasm._update.dropout_keep_mask` over all views, the centers first).
"""

from __future__ import annotations

import torch

from ._update import dropout_keep_mask

__all__ = ["SubspaceUpdate"]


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
        rp1 = rp[:rows1].view(b, h, w, c).permute(0, 3, 1, 2)  # the centers' rows as maps
        center_hat = torch.empty_like(center)
        if keep is None:
            torch.add(center, rp1, alpha=coef, out=center_hat)
            aux_hat = torch.add(x, rp[rows1:], alpha=coef)
        else:
            keep1 = keep[:rows1].view(b, h, w, c).permute(0, 3, 1, 2)
            torch.addcmul(center, rp1, keep1, value=coef, out=center_hat)
            aux_hat = torch.addcmul(x, rp[rows1:], keep[rows1:], value=coef)
        loss = err = None
        if scale is not None:
            err = star - rp  # r* - r^S
            flat = err.view(-1)
            loss = torch.dot(flat, flat).mul_(scale)
        ctx.save_for_backward(g, w_up, w_sd, w_su, star, zt, rp, keep, err)
        ctx.meta = (rows1, coef, rate, scale, b_up is not None, b_sd is not None, b_su is not None, (b, h, w, c))
        return center_hat, aux_hat, loss

    @staticmethod
    def backward(ctx, g_center, g_aux, g_loss):
        g, w_up, w_sd, w_su, star, zt, rp, keep, err = ctx.saved_tensors
        rows1, coef, rate, scale, has_bup, has_bsd, has_bsu, (b, h, w, c) = ctx.meta
        needs = ctx.needs_input_grad
        # dL/dX^ of every view as one token matrix (masked), the centers' from their layout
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
        grad_gamma = None
        if needs[10]:
            flat = d_rp.view(-1)
            grad_gamma = torch.dot(flat, rp.view(-1)).mul_(1.0 / rate)
        d_rp.mul_(coef)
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
