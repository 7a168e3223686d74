"""The SegFormer all-MLP decoder as CMNeXt configures it (architecture.md Part B §1.4 and §3.3).

e_i = Linear_{C_i -> E}(c_i) per token, upsampled bilinearly to c1's size (align_corners=False)
y   = ReLU(BN(Conv1x1_{4E -> E, no bias}([e4, e3, e2, e1])))
out = Conv1x1_{E -> classes}(Dropout2d(0.1)(y))                     at 1/4 of the input resolution
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from fopasm import FoPASMError

__all__ = ["MLPHead"]


class MLPHead(nn.Module):
    """SegFormer/CMNeXt MLP head over four stage maps.

    Args:
        in_channels: ``(C1, C2, C3, C4)``.
        embed_dim: ``E`` (CMNeXt: 256 for B0/B1, 512 for B2+).
        num_classes: output channels (1 for salient object detection).
        dropout: Dropout2d rate before the classifier (0.1).

    Shapes:
        four maps ``(b, C_i, h_i, w_i)`` (strides 4, 8, 16, 32) -> ``(b, num_classes, h_1, w_1)``.
    """

    def __init__(
        self, in_channels: Sequence[int], embed_dim: int, num_classes: int, *, dropout: float = 0.1
    ) -> None:
        super().__init__()
        if embed_dim < 1 or num_classes < 1:
            raise FoPASMError(f"embed_dim and num_classes must be >= 1, got {embed_dim} and {num_classes}")
        self.in_channels, self.embed_dim, self.num_classes = tuple(in_channels), embed_dim, num_classes
        self.proj = nn.ModuleList([nn.Linear(c, embed_dim) for c in self.in_channels])
        self.fuse = nn.Sequential(
            nn.Conv2d(len(self.in_channels) * embed_dim, embed_dim, 1, bias=False),  # bias dropped before BN
            nn.BatchNorm2d(embed_dim),
            nn.ReLU(),
        )
        self.dropout = nn.Dropout2d(dropout)
        self.classifier = nn.Conv2d(embed_dim, num_classes, 1)

    def forward(self, features: Sequence[Tensor]) -> Tensor:
        if len(features) != len(self.proj):
            raise FoPASMError(f"MLPHead expects {len(self.proj)} stage maps, got {len(features)}")
        size = features[0].shape[-2:]
        embedded = []
        for feature, proj in zip(features, self.proj):
            e = proj(feature.flatten(2).transpose(1, 2)).transpose(1, 2).unflatten(2, feature.shape[-2:])
            embedded.append(
                e if e.shape[-2:] == size else F.interpolate(e, size, mode="bilinear", align_corners=False)
            )
        y = self.fuse(torch.cat(embedded[::-1], dim=1))  # order [c4, c3, c2, c1], as SegFormer
        return self.classifier(self.dropout(y))

    def extra_repr(self) -> str:
        return f"in_channels={self.in_channels}, embed_dim={self.embed_dim}, num_classes={self.num_classes}"
