"""Shared manifold subspace with residual update, and the subspace regularization (LFX, Sec. III-D (2)-(3)).

    r* = {X_1, r_2, ..., r_S}                        the center feature joins the angular residuals
    r^S_s = W_up^S(W_down^S(r*_s))                   one rank-k bottleneck shared by all views
    r~_s = AvgPool_{k_r}(Dropout(r^S_s))             the low-pass is optional
    X^_s = X_s + gamma * r~_s                        gamma learnable, 0 at init: identity
    L_reg = ||r* - r^S||_F^2 / (S*C*H*W)             per stage; stages sum; weight lambda
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import torch
import torch.utils.checkpoint
from einops import rearrange
from torch import Tensor, nn

from ._errors import FoPASMError
from ._ops import proj
from ._update import AffineUpdate, InputFromOutput, SquaredError
from .functional import avg_lowpass, check_kernel, check_views, subspace_loss

__all__ = ["ManifoldSubspace", "SubspaceOutput", "SubspaceRegularization"]


class SubspaceOutput(NamedTuple):
    """What :class:`ManifoldSubspace` returns: the updated views and the loss terms."""

    center: Tensor  #: (b, c, h, w), X^_1
    aux: Tensor  #: (b, a, c, h, w), X^_2..X^_S
    r_star: Tensor  #: (b, s, c, h, w), r* = {X_1, r_2..r_S}
    r_proj: Tensor  #: (b, s, c, h, w), r^S before dropout (equal to r_star when project=False)


class ManifoldSubspace(nn.Module):
    """The shared rank-``k`` subspace that projects the center feature and the angular residuals.

    Args:
        channels: feature channels ``c``.
        rank: subspace rank ``k``; default ``max(channels // 16, 8)``.
        drop: dropout on ``r^S`` (0.1).
        lowpass: odd kernel ``k_r`` of the residual average-pool low-pass; 0 = off.
        gamma_init: initial value of the learnable scalar ``gamma``; 0 makes a fresh module the identity.
        project: use the subspace ("Mani." in the core-components ablation). Off, ``r~_s = r_s`` updates
            the auxiliary views and the center passes through unchanged (its own ``r*_1 = X_1`` would only
            rescale it).
        bias: biases on the two projections.

    Example:
        >>> sub = ManifoldSubspace(32)
        >>> out = sub(torch.randn(2, 32, 8, 8), torch.randn(2, 3, 32, 8, 8), torch.randn(2, 3, 32, 8, 8))
        >>> out.r_star.shape
        torch.Size([2, 4, 32, 8, 8])
    """

    def __init__(
        self,
        channels: int,
        *,
        rank: int | None = None,
        drop: float = 0.1,
        lowpass: int = 0,
        gamma_init: float = 0.0,
        project: bool = True,
        bias: bool = True,
        device: torch.device | str | None = None,
        dtype: torch.dtype | None = None,
    ) -> None:
        super().__init__()
        if not isinstance(channels, int) or isinstance(channels, bool) or channels < 1:
            raise FoPASMError(f"channels must be a positive int, got channels={channels!r}")
        rank = max(channels // 16, 8) if rank is None else rank
        if not isinstance(rank, int) or isinstance(rank, bool) or rank < 1:
            raise FoPASMError(f"rank must be a positive int, got rank={rank!r}")
        if isinstance(drop, bool) or not isinstance(drop, (int, float)) or not 0.0 <= drop < 1.0:
            raise FoPASMError(f"drop must be a number in [0, 1), got drop={drop!r}")
        if isinstance(gamma_init, bool) or not isinstance(gamma_init, (int, float)):
            raise FoPASMError(f"gamma_init must be a number, got gamma_init={gamma_init!r}")
        check_kernel(lowpass, "lowpass")
        self.channels, self.rank, self.lowpass, self.project = channels, rank, lowpass, project
        factory = {"device": device, "dtype": dtype}
        if project:
            self.down = nn.Conv2d(channels, rank, 1, bias=bias, **factory)  # W_down^S
            self.up = nn.Conv2d(rank, channels, 1, bias=bias, **factory)  # W_up^S
        self.drop = nn.Dropout(drop)
        self.gamma = nn.Parameter(torch.full((), float(gamma_init), **factory))
        self.gamma_init = float(gamma_init)

    def reset_parameters(self) -> None:
        """Set gamma back to ``gamma_init``, so the module is the identity again when that is 0."""
        with torch.no_grad():
            self.gamma.fill_(self.gamma_init)

    def forward(self, center: Tensor, aux: Tensor, residuals: Tensor) -> SubspaceOutput:
        """Project ``r* = {center, residuals}`` and update every view.

        Args:
            center: ``(b, c, h, w)``, X_1.
            aux: ``(b, a, c, h, w)``, X_2..X_S.
            residuals: ``(b, a, c, h, w)``, r_2..r_S from the FoP marker (or the aux features themselves).
        """
        check_views(center, aux, self.channels)
        if residuals.shape != aux.shape:
            raise FoPASMError(f"residuals {tuple(residuals.shape)} must have the shape of aux {tuple(aux.shape)}")
        if not self.project:
            r_aux = avg_lowpass(self.drop(residuals), self.lowpass)
            return SubspaceOutput(center, torch.addcmul(aux, self.gamma, r_aux), residuals, residuals)
        r_star = torch.cat([center.unsqueeze(1), residuals], dim=1)
        r_proj = self.up(self.down(rearrange(r_star, "b s c h w -> (b s) c h w")))
        r_proj = rearrange(r_proj, "(b s) c h w -> b s c h w", b=r_star.shape[0])
        r_tilde = avg_lowpass(self.drop(r_proj), self.lowpass)
        # addcmul: X + gamma * r in one pass over the views (gamma is a 0-dim parameter).
        return SubspaceOutput(torch.addcmul(center, self.gamma, r_tilde[:, 0]),
                              torch.addcmul(aux, self.gamma, r_tilde[:, 1:]), r_star, r_proj)

    def forward_factored(
        self, center: Tensor, aux: Tensor, hidden: Tensor, up_weight: Tensor, up_bias: Tensor | None,
        act: Callable[[Tensor], Tensor] | None = None, link: InputFromOutput | None = None, sse: bool = True,
    ) -> tuple[Tensor, Tensor, Tensor | None]:
        """:meth:`forward` for residuals given factored, ``r_s = up_weight @ hidden_s + up_bias``.

        The same update without materialising ``r*``, ``r^S`` or ``r* - r^S`` of the auxiliary views:
        ``W_down^S r_s = (W_down^S up_weight) hidden_s + W_down^S up_bias`` is a product of small
        matrices, and ``||r_s - r^S_s||^2`` summed over pixels is a quadratic form in the Gram matrix
        of ``hidden`` (rank ``hidden_dim``, so it costs a GEMM of ``hidden_dim^2`` per pixel).

        Args:
            center: ``(b, c, h, w)``; aux: ``(b, a, c, h, w)``.
            hidden: ``(b, a, m, h*w)``, the marker's hidden features (:meth:`FoPMarker.hidden`).
            up_weight: ``(c, m)``; up_bias: ``(c,)`` or None.
            act: if given, ``hidden`` is the pre-activation and ``act(hidden)`` the features; in training
                it is recomputed in backward, so only the pre-activation is kept.
            link: the :class:`~fopasm._update.InputFromOutput` the marker's ``hidden`` was given: the
                update of ``aux`` fills it, so the marker's backward rebuilds ``aux`` from ``aux_hat``.
            sse: False: the sum of squares is not computed (returned as None).

        Returns:
            ``(center_hat, aux_hat, sse)``: the updated views and ``||r* - r^S||_F^2`` summed over the
            batch, views and pixels (None when ``project=False`` or ``sse=False``).
        """
        check_views(center, aux, self.channels)
        x1, x, h = center.flatten(-2), aux.flatten(-2).flatten(0, 1), hidden.flatten(0, 1)
        p = self.drop.p if self.training else 0.0
        if self.lowpass > 1:
            raise FoPASMError("forward_factored does not apply the residual low-pass; use forward()")
        if not self.project:
            g = h if act is None else act(h)
            aux_hat = AffineUpdate.apply(x, g, up_weight, up_bias, self.gamma, p, link)
            return center, aux_hat.unflatten(0, aux.shape[:2]).unflatten(-1, aux.shape[-2:]), None
        w_d, b_d = self.down.weight[:, :, 0, 0], self.down.bias
        w_u, b_u = self.up.weight[:, :, 0, 0], self.up.bias
        m = w_d @ up_weight  # (k, m): W_down^S composed with the marker's W_up
        z0 = _affine(w_d, up_bias, b_d)  # W_down^S up_bias + b_down^S, or None
        e, f = up_weight - w_u @ m, _bias_error(up_bias, w_u, z0, b_u)  # r_s - r^S_s = e g_s + f

        def low_rank(h: Tensor) -> tuple[Tensor, Tensor | None]:
            g = h if act is None else act(h)
            z = proj(m, g)
            return (z if z0 is None else z + z0[:, None].to(z.dtype)), (_factored_sse(g, e, f) if sse else None)

        if act is not None and torch.is_grad_enabled() and h.requires_grad:
            # The activation is recomputed in backward: the pre-activation alone is kept, not both.
            z, sse_aux = torch.utils.checkpoint.checkpoint(low_rank, h, use_reentrant=False)
        else:
            z, sse_aux = low_rank(h)
        z1 = proj(w_d, x1)
        z1 = z1 if b_d is None else z1 + b_d[:, None].to(z1.dtype)
        aux_hat = AffineUpdate.apply(x, z, w_u, b_u, self.gamma, p, link)
        center_hat = AffineUpdate.apply(x1, z1, w_u, b_u, self.gamma, p)
        total = None
        if sse:
            total = _center_sse(x1, z1, w_u, b_u) + sse_aux
            if link is not None:  # backward via aux_hat, which fills the link
                total = link.after(total, aux_hat)
        return (center_hat.unflatten(-1, center.shape[-2:]),
                aux_hat.unflatten(0, aux.shape[:2]).unflatten(-1, aux.shape[-2:]), total)

    def extra_repr(self) -> str:
        return f"channels={self.channels}, rank={self.rank}, lowpass={self.lowpass}, project={self.project}"


class SubspaceRegularization(nn.Module):
    """``lambda * ||r* - r^S||_F^2 / (S*C*H*W)`` for one stage (sum the stages' values for the total).

    Args:
        weight: ``lambda``.

    Example:
        >>> reg = SubspaceRegularization(weight=0.5)
        >>> float(reg(torch.ones(1, 2, 3, 4, 4), torch.zeros(1, 2, 3, 4, 4)))
        0.5
    """

    def __init__(self, weight: float = 1.0) -> None:
        super().__init__()
        if isinstance(weight, bool) or not isinstance(weight, (int, float)) or not weight >= 0:
            raise FoPASMError(f"weight (lambda) must be a number >= 0, got weight={weight!r}")
        self.weight = float(weight)

    def forward(self, r_star: Tensor, r_proj: Tensor) -> Tensor:
        return self.weight * subspace_loss(r_star, r_proj)

    def extra_repr(self) -> str:
        return f"weight={self.weight}"


def _affine(w: Tensor, v: Tensor | None, b: Tensor | None) -> Tensor | None:
    """``w @ v + b`` with either vector possibly absent (None when both are)."""
    if v is None:
        return b
    return w @ v if b is None else w @ v + b


def _bias_error(up_bias: Tensor | None, w_u: Tensor, z0: Tensor | None, b_u: Tensor | None) -> Tensor | None:
    """The constant part of ``r_s - r^S_s``: ``up_bias - W_up^S z0 - b_up^S``."""
    fitted = _affine(w_u, z0, b_u)  # W_up^S z0 + b_up^S, or None
    if fitted is None:
        return up_bias
    return -fitted if up_bias is None else up_bias - fitted


def _loss_dtype(t: Tensor) -> torch.dtype:
    return torch.float64 if t.dtype == torch.float64 else torch.float32


def _factored_sse(g: Tensor, e: Tensor, f: Tensor | None) -> Tensor:
    """``sum_{views, pixels} ||e @ g + f||^2`` from the Gram matrix of ``g``: ``(B, m, n)``, ``e``: ``(c, m)``.

    ``<e^T e, G> + 2 (e^T f) . sum(g) + B n ||f||^2`` with ``G = sum g g^T``; in float32 at least
    (autocast off), so a bfloat16 Gram matrix cannot cancel to a negative loss.
    """
    dt = _loss_dtype(g)
    with torch.autocast(g.device.type, enabled=False):
        g, e = g.to(dt), e.to(dt)
        gram = torch.matmul(g, g.transpose(-1, -2)).sum(0)
        sse = (e.t() @ e * gram).sum()
        if f is not None:
            f = f.to(dt)
            sse = sse + 2 * (e.t() @ f) @ g.sum((0, 2)) + g.shape[0] * g.shape[2] * (f @ f)
    return sse


def _center_sse(x1: Tensor, z1: Tensor, w_u: Tensor, b_u: Tensor | None) -> Tensor:
    """``||X_1 - (W_up^S z_1 + b_up^S)||^2`` of the center view (its r*_1 = X_1 is not low-rank)."""
    dt = _loss_dtype(x1)
    with torch.autocast(x1.device.type, enabled=False):
        return SquaredError.apply(x1.to(dt), z1.to(dt), w_u.to(dt), None if b_u is None else b_u.to(dt))
