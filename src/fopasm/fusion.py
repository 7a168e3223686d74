"""The light cross-view fusion that carries the auxiliary views into the center stream.

By the paper's equations (LFX, Sec. III-D) the FoP-ASM update of the center, X^_1 = X_1 + gamma * r~_1,
depends on the center feature alone: the angular information lives in the modulated auxiliary
features X^_2..X^_S. LFX moves it into the center stream with CMNeXt's hub, FRM and FFM. This module is
the light stand-in :func:`fopasm.wrap` uses by default: the center plus a zero-initialised projection of
the views' mean and max (the max is what CMNeXt's Self-Query Hub pools), so a fresh wrap stays exactly
the identity and learns from the first step (the projection's gradient is the pooled features).

    F = X^_1 + W [mean_s X^_s ; max_s X^_s] + b,      W = 0, b = 0 at init

``mixing="channel"`` makes W per-channel (3c parameters per stage); ``"full"`` makes it a 1x1
convolution over channels (2c^2 + c).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from ._errors import FoPASMError
from ._ops import over_views

__all__ = ["ViewFusion"]

_MIXINGS = ("channel", "full")


class ViewFusion(nn.Module):
    """Center plus a zero-initialised projection of the auxiliary views' mean and max.

    Args:
        channels: feature channels ``c``.
        mixing: ``"channel"`` (a per-channel weight on mean and max) or ``"full"`` (a 1x1 convolution).

    Shapes:
        center ``(b, c, h, w)``, aux ``(b, a, c, h, w)`` with ``a >= 1`` -> ``(b, c, h, w)``.

    Raises:
        FoPASMError: a bad ``channels`` or ``mixing``; in forward, no auxiliary view or mismatched shapes.

    Example:
        >>> fuse = ViewFusion(8)
        >>> center = torch.randn(2, 8, 4, 4)
        >>> torch.equal(fuse(center, torch.randn(2, 3, 8, 4, 4)), center)  # zero at init
        True
    """

    def __init__(
        self,
        channels: int,
        *,
        mixing: str = "channel",
        device: torch.device | str | None = None,
        dtype: torch.dtype | None = None,
    ) -> None:
        super().__init__()
        if not isinstance(channels, int) or channels < 1:
            raise FoPASMError(f"channels must be a positive int, got channels={channels!r}")
        if mixing not in _MIXINGS:
            raise FoPASMError(f"mixing must be one of {_MIXINGS}, got mixing={mixing!r}")
        self.channels, self.mixing = channels, mixing
        # groups=c: output channel i mixes only mean_i and max_i (the input is interleaved per channel)
        groups = channels if mixing == "channel" else 1
        self.proj = nn.Conv2d(2 * channels, channels, 1, groups=groups, device=device, dtype=dtype)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """Zero the projection, so the module returns the center unchanged."""
        nn.init.zeros_(self.proj.weight)
        nn.init.zeros_(self.proj.bias)

    def forward(self, center: Tensor, aux: Tensor) -> Tensor:
        if aux.dim() != 5 or aux.shape[1] < 1 or aux.shape[0] != center.shape[0] or aux.shape[2:] != center.shape[1:]:
            raise FoPASMError(
                f"ViewFusion needs center (b, c, h, w) and aux (b, a, c, h, w) with a >= 1 of the same b, c, h, w; "
                f"got center {tuple(center.shape)} and aux {tuple(aux.shape)}"
            )
        mean, peak = over_views(aux, torch.mean), over_views(aux, torch.amax)
        if self.mixing == "channel":
            # Per-channel weights: two multiply-adds on the (b, c, h, w) maps, no stacked copy and no
            # grouped convolution (the same map as self.proj on the interleaved [mean_i, max_i] input).
            w = self.proj.weight.view(self.channels, 2, 1, 1)
            out = torch.addcmul(center, mean, w[:, 0]).addcmul_(peak, w[:, 1])
            return out.add_(self.proj.bias.view(-1, 1, 1))
        return center + self.proj(torch.cat([mean, peak], dim=1))  # [mean channels ; max channels]

    def extra_repr(self) -> str:
        return f"channels={self.channels}, mixing={self.mixing!r}"
