"""The whole FoP-ASM block in CPU training on token views as one ``autograd.Function``.

The flat path's training step on NHWC views (as CMNeXt's hub hands them over), float32/64 outside
autocast, with the defaults' marker (both poolings merged by addition, GELU, no low-pass): the
marker, its GELU and :mod:`fopasm._flat_update`'s subspace, update and loss in one node. Autograd
costs some 13-20 us a node in backward on this project's CPU, and the block would otherwise run ~20
of them (the difference and its scale, both poolings, the log-sum-exp, the weight products, GELU, the
GEMMs and views); here backward also writes the views' gradient once. With the marker as
:func:`fopasm._infer.lse_offset` computes it,

    S = (X - X_c) / tau;  Phi = mean_c X + q,  q = tau logsumexp_c S - mean_c X_c
    h = (W_x + w_phi 1^T / c) X + w_phi q + (W_z b_q + b_down),  w_phi = W_z W_q;  g = GELU(h)

(``q`` in units of ``tau ln 2`` as :func:`~fopasm._infer.lse_offset` returns it, the scale riding in the
rank-1 update), then the update (:func:`fopasm._flat_update.update_function`'s form) from ``g``. Backward takes the
softmax from the saved powers ``E = exp(S - max_c S)`` and their row sums, with no ``exp``:

    dL/dX = dL/dX^ + (dL/dh^T w_phi) E / sum_c E + dL/dh (W_x + w_phi 1^T / c)
    dL/dX_c = (the update's) - sum_views [(dL/dh^T w_phi) (E / sum_c E + 1 / c)]
"""

from __future__ import annotations

import torch
from torch import nn

from ._flat_update import update_backward, update_forward
from ._infer import _LN2, _affine, channels_last, lse_offset
from ._once import first_order

__all__ = ["TokenBlock", "token_block_applies"]


def token_block_applies(mk, sub) -> bool:
    """Whether :class:`TokenBlock` computes a block's equations, from its marker ``mk`` and subspace ``sub``."""
    return (mk is not None and mk.lse_pool and mk.mean_pool and mk.merge == "add" and mk.lowpass <= 1
            and type(mk._modules["act"]) is nn.GELU and sub.project and sub.lowpass <= 1)


class TokenBlock(torch.autograd.Function):
    """``(center_hat, aux_hat, loss)`` of a block from the center maps and the views' channels-last maps.

    ``center``: ``(b, c, h, w)``, any layout (``center_hat`` comes out in it); ``aux``: ``(b, a, c, h, w)``
    with each pixel's channels contiguous (:func:`~fopasm._infer.channels_last`; ``aux_hat`` and its
    gradient come out so): read as ``(b*a*h*w, c)`` pixel tokens inside the Function, so that autograd
    runs no view nodes around it;
    then the block's parameters as its modules hold them (``w_down`` ``(hidden, embed + c, 1, 1)`` and so
    on; biases or None) and ``gamma``; ``shape``: the views' ``(b, a, c, h, w)``; ``approximate``: the
    GELU's; ``p``: the dropout rate; ``scale``: ``lambda / (S*C*H*W)`` or None (``loss`` is then None).
    """

    @staticmethod
    def forward(ctx, center, aux, w_down, b_down, w_q, b_q, w_up, b_up, w_sd, b_sd, w_su, b_su, gamma,
                shape, tau: float, approximate: str, p: float, scale):
        b, a, c, hh, ww = shape
        n = hh * ww
        rows = b * a * n
        x4 = aux.as_strided((b, a, n, c), (a * n * c, n * c, c, 1))  # the views' tokens
        x = x4.view(rows, c)
        x1 = center.permute(0, 2, 3, 1).reshape(b * n, c)  # the centers' tokens (a copy if NCHW)
        # (Phi - mean_c X) / (tau ln 2); E, sum_c E: (b, a, n, 1), (b, a, n, c), (b, a, n, 1)
        q, e, total, _ = lse_offset(x1.view(b, 1, n, c), x4, tau)
        q = q.view(rows)
        w_z, w_x = w_down.flatten(1).split([w_down.shape[1] - c, c], dim=1)
        wq = w_q.flatten(1)  # (embed, 1)
        w_phi = torch.mv(w_z, wq[:, 0])  # (hidden,)
        w_xp = torch.add(w_x, w_phi.unsqueeze(1), alpha=1.0 / c)  # W_x + w_phi 1^T / c: Phi's mean_c X
        bias = _affine(w_z, b_q, b_down)
        if bias is None:
            ht = torch.outer(w_phi, q).mul_(tau * _LN2)
        else:
            ht = torch.addr(bias.unsqueeze(1).expand(-1, rows), w_phi, q, alpha=tau * _LN2)
        ht.addmm_(w_xp, x.t())  # h^T, (hidden, rows)
        gt = torch.nn.functional.gelu(ht, approximate=approximate)
        weights = (w_up.flatten(1), b_up, w_sd.flatten(1), b_sd, w_su.flatten(1), b_su)
        # the views' outputs written into maps of aux's layout: a tensor of its own, not a view (so that what
        # follows may change it in place)
        aux_hat = torch.empty_strided(aux.shape, aux.stride(), dtype=aux.dtype, device=aux.device)
        center_hat, _, loss, inner = update_forward(center, x1, x, gt.t(), *weights, gamma, p, scale,
                                                    aux_out=aux_hat.as_strided((rows, c), (c, 1)))
        ctx.n_update = len(inner.saved_tensors)
        ctx.save_for_backward(*inner.saved_tensors, aux, e, total, q, ht, w_z, w_xp, wq, w_phi, b_q)
        # saved above, where autograd's hooks and checks see them; and the view of aux_hat dropped: held on ctx, it
        # would close a cycle through autograd's graph (aux_hat -> this node -> ctx) that Python's gc cannot see
        inner.saved_tensors, inner.aux_out = (), None
        ctx.inner = inner
        ctx.meta = (shape, tau, approximate, b_down is not None, bias is not None,
                    [t.shape for t in (w_down, w_q, w_up, w_sd, w_su)], aux.stride())
        return center_hat, aux_hat, loss

    @staticmethod
    @first_order
    def backward(ctx, g_center, g_aux, g_loss):
        saved, inner = ctx.saved_tensors, ctx.inner
        inner.saved_tensors, (aux, e, total, q, ht, w_z, w_xp, wq, w_phi, b_q) = saved[:ctx.n_update], saved[ctx.n_update:]
        (b, a, c, hh, ww), tau, approximate, has_bdown, has_bias, wshapes, aux_strides = ctx.meta
        n = hh * ww
        rows = b * a * n
        x = aux.as_strided((rows, c), (c, 1))
        if g_aux is not None:  # as tokens: a view if channels-last (as aux_hat went out), else a copy
            g_aux = g_aux.as_strided((rows, c), (c, 1)) if channels_last(g_aux) else \
                g_aux.permute(0, 1, 3, 4, 2).reshape(rows, c)
        (gc, grad_x1, g_aux_out, grad_g, grad_w_up, grad_b_up, grad_w_sd, grad_b_sd, grad_w_su, grad_b_su,
         grad_gamma) = update_backward(inner, g_center, g_aux, g_loss)
        inner.saved_tensors = ()
        d_ht = torch.ops.aten.gelu_backward(grad_g.t(), ht, approximate=approximate)  # dL/dh^T, (hidden, rows)
        grad_w_x = torch.mm(d_ht, x)  # that of W_x + w_phi 1^T / c
        # Phi = q tau ln 2 + mean_c X
        grad_w_phi = torch.addmv(grad_w_x.sum(1), d_ht, q, beta=1.0 / c, alpha=tau * _LN2)
        grad_bias = d_ht.sum(1) if has_bias else None
        d_phi = torch.mv(d_ht.t(), w_phi)  # dL/dPhi, (rows,)
        # dL/dPhi softmax_c S: the log-sum-exp's part, (b, a, n, c)
        d = torch.mul(e, torch.div(d_phi.view(b, a, n, 1), total))
        # X_c enters every view's S with -1/tau (and its channel mean with -1)
        grad_x1 = grad_x1.sub_(d.sum(1).view(b * n, c))
        grad_x1.sub_(d_phi.view(b, a, n).sum(1).view(b * n, 1), alpha=1.0 / c)
        grad_x = d.view(rows, c)
        if g_aux_out is not None:
            grad_x.add_(g_aux_out)
        grad_x.addmm_(d_ht.t(), w_xp)  # + dL/dh (W_x + w_phi 1^T / c): the views' gradient, written once
        grad_center = grad_x1.view(b, hh, ww, c).permute(0, 3, 1, 2)
        grad_center = grad_center if gc is None else torch.add(gc, grad_center)
        # W_phi = W_z W_q, bias = W_z b_q + b_down
        grad_w_z = torch.outer(grad_w_phi, wq[:, 0])
        grad_w_q = torch.mv(w_z.t(), grad_w_phi).view(wshapes[1])
        grad_b_q = None
        if b_q is not None:
            grad_w_z.addr_(grad_bias, b_q)
            grad_b_q = torch.mv(w_z.t(), grad_bias)
        grad_w_down = torch.cat([grad_w_z, grad_w_x], dim=1).view(wshapes[0])
        return (grad_center, grad_x.as_strided(aux.shape, aux_strides, 0), grad_w_down,
                grad_bias if has_bdown else None, grad_w_q, grad_b_q, grad_w_up.reshape(wshapes[2]), grad_b_up,
                grad_w_sd.reshape(wshapes[3]), grad_b_sd, grad_w_su.reshape(wshapes[4]), grad_b_su, grad_gamma,
                None, None, None, None, None)
