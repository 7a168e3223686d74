"""CMX's cross-branch fusion: the Feature Rectification Module (FRM) and the Feature Fusion Module (FFM).

architecture.md Part B §2 (CMX ``net_utils.py``; DELIVER and OAFuser ship the same file). Both take the
camera map ``x1`` and the auxiliary map ``x2``, each ``(b, c, h, w)``; reduction r = 1 throughout.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from einops import rearrange
from torch import Tensor, nn

from fopasm import FoPASMError

__all__ = ["FFM", "FRM"]


def _check_pair(x1: Tensor, x2: Tensor, channels: int, name: str) -> None:
    if x1.dim() != 4 or x1.shape != x2.shape or x1.shape[1] != channels:
        raise FoPASMError(
            f"{name} expects two (b, {channels}, h, w) maps of one shape, got {tuple(x1.shape)} "
            f"and {tuple(x2.shape)}"
        )


class FRM(nn.Module):
    """Feature Rectification Module (§2.1): each branch is rectified by the other, per channel and pixel.

        X   = [x1, x2]                                         (b, 2c, h, w)
        w_c = sigmoid(FC(ReLU(FC([GAP X, GMP X]))))            4c -> 4c -> 2c, split into w_c0, w_c1
        w_s = sigmoid(Conv1x1(ReLU(Conv1x1(X))))               2c -> c -> 2,   split into w_s0, w_s1
        x1' = x1 + lc * w_c1 * x2 + ls * w_s1 * x2
        x2' = x2 + lc * w_c0 * x1 + ls * w_s0 * x1

    Args:
        channels: ``c``.
        lambda_c, lambda_s: the channel and spatial weights' scales (0.5 each).

    Shapes: ``(b, c, h, w), (b, c, h, w)`` -> the two rectified maps.
    """

    def __init__(self, channels: int, *, lambda_c: float = 0.5, lambda_s: float = 0.5) -> None:
        super().__init__()
        self.channels, self.lambda_c, self.lambda_s = channels, lambda_c, lambda_s
        self.channel_mlp = nn.Sequential(
            nn.Linear(4 * channels, 4 * channels),
            nn.ReLU(),
            nn.Linear(4 * channels, 2 * channels),
            nn.Sigmoid(),
        )
        self.spatial_mlp = nn.Sequential(
            nn.Conv2d(2 * channels, channels, 1), nn.ReLU(), nn.Conv2d(channels, 2, 1), nn.Sigmoid()
        )

    def forward(self, x1: Tensor, x2: Tensor) -> tuple[Tensor, Tensor]:
        _check_pair(x1, x2, self.channels, "FRM")
        x = torch.cat([x1, x2], dim=1)
        pooled = torch.cat([x.mean(dim=(2, 3)), x.amax(dim=(2, 3))], dim=1)  # (b, 4c)
        wc0, wc1 = self.channel_mlp(pooled)[:, :, None, None].chunk(2, dim=1)
        ws0, ws1 = self.spatial_mlp(x).chunk(2, dim=1)
        out1 = x1 + self.lambda_c * wc1 * x2 + self.lambda_s * ws1 * x2
        out2 = x2 + self.lambda_c * wc0 * x1 + self.lambda_s * ws0 * x1
        return out1, out2

    def extra_repr(self) -> str:
        return f"channels={self.channels}, lambda_c={self.lambda_c}, lambda_s={self.lambda_s}"


class CrossPath(nn.Module):
    """FFM stage 1 (token level): channel split, efficient cross-attention exchange, projection and LayerNorm.

        [y_j | u_j] = ReLU(Linear_{c->2c}(x_j))
        G_j = softmax_{dim=-2}(K_j^T V_j / sqrt(d)),  [K_j, V_j] = Linear_{c->2c, no bias}(u_j)
        v_1 = u_1 G_2,  v_2 = u_2 G_1                  (per head; the queries are u_j unprojected)
        out_j = LN(x_j + Linear_{2c->c}([y_j | v_j]))

    Shapes: two ``(b, n, c)`` token sets -> same.
    """

    def __init__(self, channels: int, num_heads: int) -> None:
        super().__init__()
        if channels % num_heads:
            raise FoPASMError(f"FFM channels={channels} must be divisible by num_heads={num_heads}")
        self.num_heads = num_heads
        self.scale = (channels // num_heads) ** -0.5
        self.channel_proj = nn.ModuleList([nn.Linear(channels, 2 * channels) for _ in range(2)])
        self.kv = nn.ModuleList([nn.Linear(channels, 2 * channels, bias=False) for _ in range(2)])
        self.end_proj = nn.ModuleList([nn.Linear(2 * channels, channels) for _ in range(2)])
        self.norm = nn.ModuleList([nn.LayerNorm(channels) for _ in range(2)])

    def _context(self, u: Tensor, kv: nn.Linear) -> Tensor:
        k, v = rearrange(kv(u), "b n (two h d) -> two b h n d", two=2, h=self.num_heads)
        return (k.transpose(-2, -1) @ v * self.scale).softmax(dim=-2)  # (b, h, d, d)

    def forward(self, x1: Tensor, x2: Tensor) -> tuple[Tensor, Tensor]:
        y1, u1 = F.relu(self.channel_proj[0](x1)).chunk(2, dim=-1)
        y2, u2 = F.relu(self.channel_proj[1](x2)).chunk(2, dim=-1)
        g1, g2 = self._context(u1, self.kv[0]), self._context(u2, self.kv[1])
        heads = "b n (h d) -> b h n d"
        v1 = rearrange(rearrange(u1, heads, h=self.num_heads) @ g2, "b h n d -> b n (h d)")
        v2 = rearrange(rearrange(u2, heads, h=self.num_heads) @ g1, "b h n d -> b n (h d)")
        out1 = self.norm[0](x1 + self.end_proj[0](torch.cat([y1, v1], dim=-1)))
        out2 = self.norm[1](x2 + self.end_proj[1](torch.cat([y2, v2], dim=-1)))
        return out1, out2


class ChannelEmbed(nn.Module):
    """FFM stage 2 (map level): ``BN(Conv1x1_{2c->c}(M) + BN(Conv1x1(ReLU(DW3x3(Conv1x1_{2c->c}(M))))))``."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.residual = nn.Conv2d(2 * channels, channels, 1, bias=False)
        self.main = nn.Sequential(
            nn.Conv2d(2 * channels, channels, 1),
            nn.Conv2d(channels, channels, 3, padding=1, groups=channels),
            nn.ReLU(),
            nn.Conv2d(channels, channels, 1),
            nn.BatchNorm2d(channels),
        )
        self.norm = nn.BatchNorm2d(channels)

    def forward(self, merged: Tensor) -> Tensor:
        return self.norm(self.residual(merged) + self.main(merged))


class FFM(nn.Module):
    """Feature Fusion Module (§2.2): :class:`CrossPath` on tokens, then :class:`ChannelEmbed` on the map.

    Args:
        channels: ``c``.
        num_heads: cross-attention heads (1, 2, 5, 8 for stages 1-4).

    Shapes: ``(b, c, h, w), (b, c, h, w)`` -> the fused ``(b, c, h, w)`` map sent to the decoder.
    The norms are BatchNorm2d (CMX converts them with ``nn.SyncBatchNorm.convert_sync_batchnorm`` under DDP).
    """

    def __init__(self, channels: int, *, num_heads: int = 1) -> None:
        super().__init__()
        self.channels, self.num_heads = channels, num_heads
        self.cross = CrossPath(channels, num_heads)
        self.channel_embed = ChannelEmbed(channels)

    def forward(self, x1: Tensor, x2: Tensor) -> Tensor:
        _check_pair(x1, x2, self.channels, "FFM")
        h, w = x1.shape[-2:]
        t1, t2 = self.cross(x1.flatten(2).transpose(1, 2), x2.flatten(2).transpose(1, 2))
        merged = rearrange(torch.cat([t1, t2], dim=-1), "b (h w) c -> b c h w", h=h, w=w)
        return self.channel_embed(merged)

    def extra_repr(self) -> str:
        return f"channels={self.channels}, num_heads={self.num_heads}"
