"""CMNeXt's auxiliary branch: shared downsampling with per-view norms, the Self-Query Hub and PPX blocks.

architecture.md Part B §3.2 (DELIVER's CMNeXt). Per stage i, with M auxiliary views:

    a^_m = LN_m(Conv_i(a_m))                          shared conv, one channel-first LayerNorm per view
    s_m  = sigmoid(Conv1x1_{C->1}(DWConv3x3(a^_m)))   per-view scorer (only when M > 1)
    a~_m = (1 + s_m) * a^_m,   f = max_m a~_m         Self-Query Hub
    f    = LN(PPX^{depth_i}(f))                       PPX blocks, then the stage norm

Views are a tensor dimension: every per-view weight is stacked along a leading view axis, so one call serves
any ``a <= M`` views (view j always uses weights j).

Memory layout: the branch keeps its maps channels-last (each view's ``(c, h, w)`` map stored as
``(h, w, c)``), the layout its LayerNorms produce for free. On CPU the PPX blocks run about 2x faster on
channels-last maps than on NCHW ones (their average pools 3-6x; one thread, MiT-B2 stage sizes), the norms
need no transposing copy, and the hub's max over views reads contiguous memory. Any input layout gives the
same values (up to float rounding).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from timm.layers import DropPath
from torch import Tensor, nn

from fopasm import FoPASMError

__all__ = ["ChannelLayerNorm", "PPXBlock", "PatchEmbedParallel", "PerViewLayerNorm", "SelfQueryHub"]


def _check_aux(x: Tensor, channels: int, num_views: int, name: str) -> None:
    if x.dim() != 5 or x.shape[2] != channels:
        raise FoPASMError(f"{name} expects (b, a, {channels}, h, w), got shape {tuple(x.shape)}")
    if x.shape[1] > num_views:
        raise FoPASMError(f"{name} was built for at most {num_views} auxiliary views, got a={x.shape[1]}")


def _layer_norm_channels(
    x: Tensor, eps: float, weight: Tensor | None = None, bias: Tensor | None = None
) -> Tensor:
    """Normalise over the channel axis (dim -3); the result is channels-last (no copy for channels-last x)."""
    return F.layer_norm(x.movedim(-3, -1), x.shape[-3:-2], weight, bias, eps).movedim(-1, -3)


class ChannelLayerNorm(nn.Module):
    """LayerNorm over the channels of an NCHW map (eps 1e-6), CMNeXt's stage norm of the auxiliary branch.

    Shapes: ``(..., c, h, w)`` -> same.
    """

    def __init__(self, channels: int, *, eps: float = 1e-6) -> None:
        super().__init__()
        self.channels, self.eps = channels, eps
        self.weight = nn.Parameter(torch.ones(channels))
        self.bias = nn.Parameter(torch.zeros(channels))

    def reset_parameters(self) -> None:
        nn.init.ones_(self.weight)
        nn.init.zeros_(self.bias)

    def forward(self, x: Tensor) -> Tensor:
        return _layer_norm_channels(x, self.eps, self.weight, self.bias)

    def extra_repr(self) -> str:
        return f"channels={self.channels}, eps={self.eps}"


class PerViewLayerNorm(nn.Module):
    """One channel-first LayerNorm (eps 1e-6) per auxiliary view, stacked: weight and bias are ``(M, c)``.

    Shapes: ``(b, a, c, h, w)`` with ``a <= M`` -> same; view j uses norm j.
    """

    def __init__(self, channels: int, num_views: int, *, eps: float = 1e-6) -> None:
        super().__init__()
        self.channels, self.num_views, self.eps = channels, num_views, eps
        self.weight = nn.Parameter(torch.ones(num_views, channels))
        self.bias = nn.Parameter(torch.zeros(num_views, channels))

    def reset_parameters(self) -> None:
        nn.init.ones_(self.weight)
        nn.init.zeros_(self.bias)

    def forward(self, x: Tensor) -> Tensor:
        _check_aux(x, self.channels, self.num_views, "PerViewLayerNorm")
        a = x.shape[1]
        normed = F.layer_norm(x.movedim(-3, -1), x.shape[-3:-2], eps=self.eps)  # (b, a, h, w, c)
        w, b = self.weight[:a, None, None], self.bias[:a, None, None]
        return torch.addcmul(b, normed, w).movedim(-1, -3)  # channels-last per view

    def extra_repr(self) -> str:
        return f"channels={self.channels}, num_views={self.num_views}, eps={self.eps}"


class PatchEmbedParallel(nn.Module):
    """CMNeXt's ``extra_downsample_layers[i]``: one conv shared by all auxiliary views, a LayerNorm per view.

    Stage 1 is 3 -> C1 with kernel 7, stride 4, padding 3; later stages C_{i-1} -> C_i with 3/2/1, as in
    the camera branch (§1.2). These layers are separate from the camera patch embeddings.

    Args:
        in_channels: input channels (3 at stage 1).
        channels: output channels ``C_i``.
        num_views: ``M``, the number of auxiliary views the norms are built for.
        kernel_size, stride: 7/4 at stage 1, 3/2 afterwards; padding is ``kernel_size // 2``.

    Shapes:
        ``(b, a, in_channels, H, W)`` -> ``(b, a, channels, h, w)``, ``a <= num_views``.
    """

    def __init__(
        self, in_channels: int, channels: int, num_views: int, *, kernel_size: int = 3, stride: int = 2
    ) -> None:
        super().__init__()
        self.proj = nn.Conv2d(in_channels, channels, kernel_size, stride, kernel_size // 2)
        self.norm = PerViewLayerNorm(channels, num_views)

    def forward(self, x: Tensor) -> Tensor:
        _check_aux(x, self.proj.in_channels, self.norm.num_views, "PatchEmbedParallel")
        b, a = x.shape[:2]
        # channels-last in, channels-last out: 2.4x faster at stage 1, the copy of the image included
        y = self.proj(x.flatten(0, 1).contiguous(memory_format=torch.channels_last)).unflatten(0, (b, a))
        return self.norm(y)


class SelfQueryHub(nn.Module):
    """Self-Query Hub (CMNeXt ``tokenselect`` with ``PredictorConv``): score, re-weight, then max over views.

    Each view has its own scorer ``sigmoid(Conv1x1_{C->1}(DWConv3x3_C(x)))``; the weights of the M scorers
    are stacked and run as grouped convolutions, so the views stay one tensor.

    Args:
        channels: ``C``.
        num_views: ``M`` (> 1 in CMNeXt; with one view CMNeXt skips the hub).

    Shapes:
        ``(b, a, c, h, w)`` -> ``(weighted (b, a, c, h, w), fused (b, c, h, w))`` with ``a <= num_views``;
        ``weighted`` is ``(1 + s_m) * x_m``, what CMNeXt carries into the next stage's restore step.
    """

    def __init__(self, channels: int, num_views: int) -> None:
        super().__init__()
        self.channels, self.num_views = channels, num_views
        self.dw_weight = nn.Parameter(torch.empty(num_views, channels, 1, 3, 3))
        self.dw_bias = nn.Parameter(torch.empty(num_views, channels))
        self.score_weight = nn.Parameter(torch.empty(num_views, 1, channels, 1, 1))
        self.score_bias = nn.Parameter(torch.empty(num_views, 1))
        self.reset_parameters()

    def reset_parameters(self) -> None:
        # CMNeXt's fan-out init of each per-view conv (k*k*out, not divided by groups; §3.3).
        nn.init.normal_(self.dw_weight, 0.0, math.sqrt(2.0 / (9 * self.channels)))
        nn.init.normal_(self.score_weight, 0.0, math.sqrt(2.0 / 1))
        nn.init.zeros_(self.dw_bias)
        nn.init.zeros_(self.score_bias)

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor]:
        _check_aux(x, self.channels, self.num_views, "SelfQueryHub")
        b, a, c, h, w = x.shape
        # views and channels side by side as one channels-last (b, a*c, h, w) map: one copy, one grouped conv
        flat = x.permute(0, 3, 4, 1, 2).reshape(b, h, w, a * c).permute(0, 3, 1, 2)
        t = F.conv2d(
            flat, self.dw_weight[:a].flatten(0, 1), self.dw_bias[:a].flatten(), padding=1, groups=a * c
        )
        score = torch.sigmoid(
            F.conv2d(t, self.score_weight[:a].flatten(0, 1), self.score_bias[:a].flatten(), groups=a)
        )
        # x + score * x in one pass, and the max over views, both on the (b, a, h, w, c) view of the maps
        xm = x.movedim(2, -1)
        weighted = torch.addcmul(xm, xm, score.unsqueeze(-1))
        return weighted.movedim(-1, 2), weighted.amax(dim=1).movedim(-1, 1)

    def extra_repr(self) -> str:
        return f"channels={self.channels}, num_views={self.num_views}"


class PoolingAttention(nn.Module):
    """PPX's pooling attention: ``sigmoid(Conv1x1(t + Avg3(t) + Avg7(t) + Avg11(t))) * u + u``, t = DW7(u)."""

    pools = (3, 7, 11)

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.dw = nn.Conv2d(channels, channels, 7, padding=3, groups=channels)
        self.proj = nn.Conv2d(channels, channels, 1)

    def forward(self, u: Tensor) -> Tensor:
        t = self.dw(u)
        ms = t
        for k in self.pools:  # t + Avg3 + Avg7 + Avg11, summed in CMNeXt's order
            ms = ms + F.avg_pool2d(t, k, 1, k // 2, count_include_pad=False)
        return torch.sigmoid(self.proj(ms)) * u + u


class ConvFFN(nn.Module):
    """PPX's FFN: Conv1x1 C -> rC, DWConv3x3, GELU, Conv1x1 rC -> C."""

    def __init__(self, channels: int, hidden: int) -> None:
        super().__init__()
        self.fc1 = nn.Conv2d(channels, hidden, 1)
        self.dw = nn.Conv2d(hidden, hidden, 3, padding=1, groups=hidden)
        self.act = nn.GELU()
        self.fc2 = nn.Conv2d(hidden, channels, 1)

    def forward(self, x: Tensor) -> Tensor:
        return self.fc2(self.act(self.dw(self.fc1(x))))


class PPXBlock(nn.Module):
    """CMNeXt's PPX block (``MSPABlock``) on one fused auxiliary map (§3.2 step 3).

        x <- x + DropPath(g1 * PoolAttn(BN1(x)))
        x <- eca(x) * x + DropPath(g2 * FFN(BN2(x)))       (the gated x replaces the plain residual)

    ``g1``, ``g2`` are per-channel layer scales initialised to 1e-2; ``eca`` is a sigmoid of a k=3 Conv1d
    without bias over the channel axis of the global average.

    Args:
        channels: ``C``.
        mlp_ratio: FFN expansion (8, 8, 4, 4 for stages 1-4).
        drop_path: stochastic-depth rate (the matching camera block's).

    Shapes: ``(b, c, h, w)`` -> same.
    """

    def __init__(self, channels: int, *, mlp_ratio: float = 4.0, drop_path: float = 0.0) -> None:
        super().__init__()
        self.channels, self.mlp_ratio = channels, mlp_ratio
        self.norm1 = nn.BatchNorm2d(channels)
        self.attn = PoolingAttention(channels)
        self.norm2 = nn.BatchNorm2d(channels)
        self.mlp = ConvFFN(channels, int(channels * mlp_ratio))
        self.layer_scale_1 = nn.Parameter(torch.full((channels,), 1e-2))
        self.layer_scale_2 = nn.Parameter(torch.full((channels,), 1e-2))
        self.eca = nn.Conv1d(1, 1, 3, padding=1, bias=False)
        self.drop_path = DropPath(drop_path) if drop_path > 0 else nn.Identity()

    def forward(self, x: Tensor) -> Tensor:
        x = x + self.drop_path(self.layer_scale_1[:, None, None] * self.attn(self.norm1(x)))
        gate = torch.sigmoid(self.eca(x.mean(dim=(2, 3)).unsqueeze(1))).squeeze(1)  # (b, c)
        return gate[:, :, None, None] * x + self.drop_path(
            self.layer_scale_2[:, None, None] * self.mlp(self.norm2(x))
        )

    def extra_repr(self) -> str:
        return f"channels={self.channels}, mlp_ratio={self.mlp_ratio}"
