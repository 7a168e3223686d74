"""Shared manifold subspace with residual update, and the subspace regularization (LFX, Sec. III-D (2)-(3)).

    r* = {X_1, r_2, ..., r_S}                        the center feature joins the angular residuals
    r^S_s = W_up^S(W_down^S(r*_s))                   one rank-k bottleneck shared by all views
    r~_s = AvgPool_{k_r}(Dropout(r^S_s))             the low-pass is optional
    X^_s = X_s + gamma * r~_s                        gamma learnable, 0 at init: identity
    L_reg = ||r* - r^S||_F^2 / (S*C*H*W)             per stage; stages sum; weight lambda
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from einops import rearrange
from torch import Tensor, nn

from ._errors import FoPASMError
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
