"""The FoP-ASM block in inference on the CPU: no autograd, the residuals factored, few passes over the views.

The equations of :mod:`fopasm._flat` (LFX, Sec. III-D) for a block that needs no gradients (run under
``torch.no_grad()`` or ``torch.inference_mode()``, dropout off), on whole tensors, with what autograd
would forbid:

- the log-sum-exp is taken in base 2, ``logsumexp_c S = ln 2 (m + log2 sum_c 2^(log2(e) S - m))`` with ``m``
  the row's maximum of ``log2(e) S``: on this project's CPU ``torch.exp2`` runs in about half the time of
  ``torch.exp`` (262,144 elements: 142 against 263 us). Its exponents are floored at -64 (:data:`_EXP2_FLOOR`):
  with ``tau = 0.07`` real features put many terms far below the row's largest (inside LFX-B0, 47-74% of
  them below ``2^-64``, 2-9% below ``2^-126``), and subnormal results are slow: ``exp2``'s about 4x here,
  and on many x86 CPUs (Intel's) each multiplication with a subnormal result takes a microcode assist. At
  ``2^-64`` the powers, and their products with gradients down to ``2^-62`` in backward, stay normal (on
  this project's AMD CPU the floors -126 and -64 measured level inside LFX-B0's blocks). The largest term
  contributes 1, so the floor changes the sum by at most ``c 2^-64``, below float64 resolution for up to
  2048 channels. In training the floored powers ``E`` and their row sums are saved, and the softmax
  ``E / sum_c E`` that backward needs takes no ``exp`` at all (:func:`lse_offset`);
- the mean pooling rides in the GEMM: ``Phi = mean_c D + tau logsumexp_c S = mean_c X + q`` with ``q =
  tau logsumexp_c S - mean_c X_c`` (``merge="add"``), so ``W_x X + w_phi Phi = (W_x + w_phi 1^T / c) X +
  w_phi q`` takes no pass over the views for their channel mean, only over the centers (``q`` comes out of
  :func:`lse_offset` in units of ``tau ln 2``, the scale riding in the rank-1 update);
- ``W_q`` is folded into ``W_down`` (``Phi`` has one or two channels), so ``h = W_x X + w_phi Phi + b``
  is one GEMM and a rank-1 (or 2) update;
- the auxiliary views' residuals ``r = W_up g + b_up`` are never formed: the update is
  ``X^ = X + gamma * (W_up^S (M g + beta) + b_up^S)`` with ``M = W_down^S W_up`` (``k x hidden``), one
  GEMM onto ``X + gamma (W_up^S beta + b_up^S)`` (as one GEMM of rank ``k + 1`` onto ``X``, a row of
  ones carrying the constant, the four main-job stages ran 1.05x slower), and the regularization's
  ``sum ||r - r^S||^2 = sum ||E g + f||^2`` comes from the ``hidden x hidden`` Gram matrix of ``g``
  (``E = W_up - W_up^S M``, ``f = b_up - W_up^S beta - b_up^S``), as the pixel-block path computes it;
- every GEMM writes ``R`` columns (tokens), never a few channels: the CPU's BLAS runs GEMMs with few
  output columns 3-5x slower (see :func:`fopasm._flat._lin`);
- the centers are read in their layout once, by the log-sum-exp's first pass, which writes their tokens
  scaled by ``-log2(e) / tau`` (the scale undone inside the centers' first GEMM); for NCHW centers
  their residuals ``r^S_1`` are formed channel-major, ``(c, b*h*w)``, each sample's pixels contiguous as
  in the maps. So NCHW centers are neither copied to tokens nor added back through a transposing view
  (inside LFX-B0's forward the four blocks took 0.96-0.97x the time of copying them, 201 forwards).

It takes views laid out as pixel tokens (NHWC, as CMNeXt's hub hands them over); the center may be
NCHW or NHWC. One block at the main job's four stages (MiT-B0, 64x64, batch 8) runs in about 25% less
time than the flat path (``benchmarks/bench_paths.py``).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn
from torch.nn import functional as F

__all__ = ["infer_block", "wants_infer"]

_LOG2E, _LN2 = 1.0 / math.log(2.0), math.log(2.0)
#: The floor of ``exp2``'s exponents in :func:`lse_offset`: its powers and their products with gradients
#: down to ``2^-62`` stay normal float32 numbers, and ``c 2^-64`` is below float64 resolution for c <= 2048.
_EXP2_FLOOR = -64.0


def channels_last(t: Tensor) -> bool:
    """Whether ``(..., c, h, w)`` maps are dense with each pixel's channels contiguous, from their strides.

    ``t.movedim(-3, -1).is_contiguous()`` without making the view (an operator, a few microseconds).
    """
    shape, strides = t.shape, t.stride()
    order = (*range(t.dim() - 3), t.dim() - 2, t.dim() - 1, t.dim() - 3)  # outermost first
    expected = 1
    for d in reversed(order):
        if shape[d] != 1:
            if strides[d] != expected:
                return False
            expected *= shape[d]
    return True


# Submodules and parameters are read from the modules' ``_modules`` and ``_parameters`` dicts: ``block.marker``
# goes through ``nn.Module.__getattr__``, about 3 microseconds here, and a block's dozen such reads cost
# what its smallest stages' arithmetic does.


def conv_params(conv: nn.Module) -> tuple[Tensor, Tensor | None]:
    """A convolution's weight and bias as it holds them (the bias None without one).

    From ``_parameters``, unless a parametrization computes the weight.
    """
    params = conv._parameters
    w = params.get("weight")
    w = conv.weight if w is None else w
    if "bias" in params:  # not params.get("bias", conv.bias), which reads conv.bias every time
        return w, params["bias"]
    return w, conv.bias


def _wb(conv: nn.Module) -> tuple[Tensor, Tensor | None]:
    """A 1x1 convolution's weight as a ``(out, in)`` matrix and its bias (:func:`conv_params`)."""
    w, b = conv_params(conv)
    return w.flatten(1), b


def wants_infer(block, center: Tensor, aux: Tensor, compiling: bool) -> bool:
    """Whether this call of ``block`` can take :func:`infer_block`: CPU, no autograd, dropout off, token views.

    Also the switches it covers: the marker on without its low-pass, the subspace on without its
    residual low-pass, float32 or float64 (the block's own dtype) without autocast, and no
    ``torch.compile`` tracing (``compiling``: the compiler fuses the flat path itself).
    """
    if torch.is_grad_enabled() or compiling or not aux.is_cpu:
        return False
    mk, sub = block._modules.get("marker"), block._modules["subspace"]
    return (
        mk is not None and mk.lowpass <= 1
        and sub.project and sub.lowpass <= 1
        and (not sub.training or sub._modules["drop"].p == 0)
        and aux.dtype in (torch.float32, torch.float64)
        and center.dtype == aux.dtype == sub._parameters["gamma"].dtype
        and not torch.is_autocast_enabled("cpu")
        and (aux.shape[1] == 0 or channels_last(aux))
    )


def token_views(center: Tensor, aux: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """``(x1, x, xt)``: views of the centers' and the views' pixel tokens, made by one ``as_strided`` each.

    ``x1``: the centers' ``(b, 1, n, c)`` tokens in their layout (any strides; a copy only when the maps'
    rows and columns do not merge into one pixel dimension); ``x``: the views' ``(b, a, n, c)`` tokens,
    row-major, and ``xt`` the same as ``(c, b*a*n)``. ``aux`` is dense with each pixel's channels
    contiguous (:func:`channels_last`) or has no views. An operator, even a view, costs a few microseconds
    of dispatch, and more inside a model, where its code has left the caches: one view per use.
    """
    b, a, c, hh, ww = aux.shape
    n = hh * ww
    x = aux.as_strided((b, a, n, c), (a * n * c, n * c, c, 1))
    xt = aux.as_strided((c, b * a * n), (1, c))
    s0, s1, s2, s3 = center.stride()
    if hh == 1 or ww == 1 or s2 == ww * s3:  # the pixels merge: the column's stride (the row's if one column)
        x1 = center.as_strided((b, 1, n, c), (s0, 0, s3 if ww > 1 else s2, s1))
    else:
        x1 = center.permute(0, 2, 3, 1).reshape(b, 1, n, c)
    return x1, x, xt


def scaled_diff(x1: Tensor, x: Tensor, scale: float) -> tuple[Tensor, Tensor]:
    """``((X - X_c) * scale, -scale X_1)``, both row-major tokens, in one pass over the views and one over the centers.

    ``x1``: the centers' ``(b, 1, n, c)`` tokens of any strides; ``x``: the views' ``(b, a, n, c)`` tokens,
    row-major (:func:`token_views`). The pass that reads ``x1`` in its layout writes the scaled centers'
    tokens ``(b, 1, n, c)`` row-major, which what else needs them may read.
    """
    xs = x.new_empty(x1.shape)
    torch.mul(x1, -scale, out=xs)
    return torch.add(xs, x, alpha=scale), xs  # row-major as both inputs


def lse_offset(x1: Tensor, x: Tensor, tau: float) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """``(q, E, sum_c E, X_1')`` of the default marker (``merge="add"``) from the centers' and the views' tokens.

    ``x1``: the centers' ``(b, 1, n, c)`` tokens of any strides; ``x``: the views' ``(b, a, n, c)`` tokens,
    row-major (:func:`token_views`). With ``S = (X - X_c) / tau``:

    - ``q = (Phi - mean_c X) / (tau ln 2) = log2 sum_c 2^(log2(e) S) - log2(e) mean_c X_c / tau``,
      ``(b, a, n, 1)``
      (``Phi - mean_c X = tau logsumexp_c S - mean_c X_c``; the caller scales by ``tau ln 2`` in its GEMM);
    - ``E = exp(S - max_c S)`` ``(b, a, n, c)``, computed as a power of 2 and floored at ``2^-64``, and its
      row sums ``(b, a, n, 1)``: the softmax over the channels is ``E / sum_c E``;
    - ``X_1' = -log2(e) X_1 / tau``, the centers' tokens ``(b, 1, n, c)`` row-major, scaled
      (:func:`scaled_diff`).
    """
    s, xs = scaled_diff(x1, x, _LOG2E / tau)  # log2(e) S
    m = s.amax(-1, keepdim=True)
    total = s.sub_(m).clamp_min_(_EXP2_FLOOR).exp2_().sum(-1, keepdim=True)
    q = torch.log2(total).add_(m).add_(xs.mean(-1, keepdim=True))
    return q, s, total, xs


def _addmm(bias: Tensor | None, w: Tensor, x: Tensor, alpha: float = 1.0) -> Tensor:
    """``alpha * w @ x + bias[:, None]``."""
    if bias is None:
        return torch.mm(w, x) if alpha == 1.0 else torch.mm(w, x).mul_(alpha)
    return torch.addmm(bias.unsqueeze(1), w, x, alpha=alpha)


def _affine(w: Tensor, v: Tensor | None, b: Tensor | None) -> Tensor | None:
    """``w @ v + b``, either vector possibly absent (None when both are)."""
    if v is None:
        return b
    return torch.mv(w, v) if b is None else torch.addmv(b, w, v)


def infer_block(block, center: Tensor, aux: Tensor, need_loss: bool = True,
                inplace: bool = False) -> tuple[Tensor, Tensor, Tensor | None]:
    """``(center_hat, aux_hat, reg_loss)`` of a :class:`~fopasm.FoPASM` for which :func:`wants_infer` holds.

    ``reg_loss`` is None when the block has no regularization or ``need_loss`` is False (then it is not
    computed). ``inplace``: ``aux_hat`` is written into ``aux`` and, when no loss is computed (the loss
    reads the centers) and the centers are dense (not broadcast or sliced), ``center_hat`` into ``center``.
    Call it with gradients off.
    """
    mk, sub = block._modules["marker"], block._modules["subspace"]
    mk_mods, sub_mods = mk._modules, sub._modules
    if inplace and not torch.is_inference_mode_enabled() and (aux.is_inference() or center.is_inference()):
        inplace = False  # PyTorch forbids writing an inference_mode tensor outside inference_mode
    b, a, c, hh, ww = aux.shape
    n = hh * ww
    rows1, rows = b * n, b * a * n
    # (b, 1, n, c) in the centers' layout; (b, a, n, c) and (c, rows) row-major
    x1, x, xt = token_views(center, aux)
    tau = mk.tau
    # h^T = W_x X^T + tau (W_z W_q) (Phi / tau)^T + W_z b_q + b_down: (hidden, rows)
    (w_down, b_down), (w_q, b_q), (w_up, b_up) = _wb(mk_mods["down"]), _wb(mk_mods["proj"]), _wb(mk_mods["up"])
    embed = w_down.shape[1] - c
    w_z, w_x = w_down[:, :embed], w_down[:, embed:]
    w_phi, bias = torch.mm(w_z, w_q), _affine(w_z, b_q, b_down)
    if mk.lse_pool and mk.mean_pool and mk.merge == "add":  # Phi = mean_c X + q tau ln 2: the mean rides in W_x
        q, _, _, x1 = lse_offset(x1, x, tau)  # x1: the centers' tokens times -log2(e) / tau, row-major
        phi, alpha, x1_scale = q.view(1, rows), tau * _LN2, -tau * _LN2
        w_x = torch.add(w_x, w_phi, alpha=1.0 / c)
    else:  # S = (X - X_c) / tau in one pass, then the pools from it
        s, x1 = scaled_diff(x1, x, 1.0 / tau)  # x1: the centers' tokens times -1 / tau, row-major
        x1_scale = -tau
        mean = s.mean(-1, keepdim=True)
        if not mk.lse_pool:
            phi = mean
        else:  # logsumexp_c S = mean_c S - mean_c log_softmax_c S
            lse = torch.sub(mean, torch.log_softmax(s, -1).mean(-1, keepdim=True))
            phi = torch.cat([mean, lse], -1) if mk.mean_pool else lse
        phi, alpha = phi.view(rows, phi.shape[-1]).t(), tau  # (Phi / tau)^T, (1 or 2, rows)
    if bias is not None and phi.shape[0] == 1:  # bias + w_phi Phi^T in one pass, then the GEMM onto it
        ht = torch.addcmul(bias.unsqueeze(1), w_phi, phi, value=alpha).addmm_(w_x, xt)
    else:
        ht = _addmm(bias, w_x, xt).addmm_(w_phi, phi, alpha=alpha)
    act = mk_mods["act"]
    gt = F.gelu(ht, approximate=act.approximate) if type(act) is nn.GELU else act(ht)  # g^T, (hidden, rows)
    (w_sd, b_sd), (w_su, b_su) = _wb(sub_mods["down"]), _wb(sub_mods["up"])
    # the auxiliary views: X^ = X + gamma (W_up^S (M g + beta) + b_up^S), M = W_down^S W_up, beta = W_down^S b_up + b_down^S
    mat, beta = torch.mm(w_sd, w_up), _affine(w_sd, b_up, b_sd)  # (k, hidden), (k,)
    gamma = float(sub._parameters["gamma"])
    # the constant gamma (W_up^S beta + b_up^S) is added to X as the GEMM's accumulator is made: into aux's
    # memory (its tokens' transposed view xt takes the GEMM), or a fresh row-major (b, a, n, c)
    const = _affine(w_su, beta, b_su)
    if inplace:
        if const is not None:
            x.add_(const, alpha=gamma)
        out_t = xt
    else:
        aux_hat = x.clone() if const is None else torch.add(x, const, alpha=gamma)
        out_t = aux_hat.as_strided((c, rows), (1, c))
    w_fold = None
    if w_sd.shape[0] < w_up.shape[1]:  # rank k below the hidden width: through z^T = M g^T, (k, rows)
        out_t.addmm_(w_su, torch.mm(mat, gt), alpha=gamma)
    else:  # W_up^S M g directly: one GEMM fewer, no more multiply-accumulates
        w_fold = torch.mm(w_su, mat)  # (c, hidden)
        out_t.addmm_(w_fold, gt, alpha=gamma)
    # (b, a, c, h, w) maps, channels-last like aux
    aux_hat = aux if inplace else aux_hat.as_strided(aux.shape, (a * n * c, n * c, 1, ww * c, c))
    # the centers: r*_1 = X_1, r^S_1 = W_up^S (W_down^S X_1 + b_down^S) + b_up^S, formed (a quarter of the
    # views), in the centers' layout: channel-major for NCHW maps (each sample's pixels contiguous), else tokens
    z1t = _addmm(b_sd, w_sd, x1.as_strided((c, rows1), (1, c)), alpha=x1_scale)  # (k, rows1)
    if center.is_contiguous():
        r1 = _addmm(b_su, w_su, z1t)  # (c, rows1)
        r1_maps = r1.as_strided((b, c, hh, ww), (n, rows1, ww, 1))
    else:
        r1 = torch.mm(z1t.t(), w_su.t()) if b_su is None else torch.addmm(b_su, z1t.t(), w_su.t())  # (rows1, c)
        r1_maps = r1.as_strided((b, c, hh, ww), (n * c, 1, ww * c, c))
    reg = block._modules.get("reg")
    if inplace and (reg is None or not need_loss) and (center.is_contiguous() or channels_last(center)):
        return center.add_(r1_maps, alpha=gamma), aux_hat, None  # a dense center: no element written twice
    center_hat = torch.empty_like(center)
    torch.add(center, r1_maps, alpha=gamma, out=center_hat)
    if reg is None or not need_loss:
        return center_hat, aux_hat, None
    scale = reg.weight / ((rows1 + rows) * c)
    r1_maps.sub_(center)  # r^S_1 - X_1, in r1's memory
    e1 = r1.view(-1)
    loss = torch.dot(e1, e1).mul_(scale)
    if rows:  # sum_t ||E g_t + f||^2 = <E^T E, G> + 2 (E^T f) . sum_t g_t + rows ||f||^2, G = g^T g
        e = w_up - w_fold if w_fold is not None else torch.addmm(w_up, w_su, mat, alpha=-1.0)  # (c, hidden)
        loss.add_(torch.dot((e.t() @ e).view(-1), (gt @ gt.t()).view(-1)), alpha=scale)
        f = b_up if const is None else (-const if b_up is None else b_up - const)
        if f is not None:
            loss.add_(torch.dot(torch.mv(e.t(), f), gt.sum(1)), alpha=2 * scale).add_(torch.dot(f, f), alpha=rows * scale)
    return center_hat, aux_hat, loss
