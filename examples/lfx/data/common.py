"""What the UrbanLF and DUTLF-V2 loaders share: normalisation constants, the image readers, the joint
scale/crop/flip augmentation and the views' normalisation (architecture.md 5, 6.1)."""

from __future__ import annotations

import re
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image
from torch import Tensor

from fopasm import FoPASMError
from fopasm.lightfield import scale_crop_flip

__all__ = [
    "ANGULAR",
    "IGNORE_INDEX",
    "IMAGENET_MEAN",
    "IMAGENET_STD",
    "DatasetError",
    "RandomScaleCropFlip",
    "normalize_views",
    "read_gray",
    "read_rgb",
    "read_views",
    "resize_views",
]

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
IGNORE_INDEX = 255
#: The angular grid of both datasets' light fields (rows u, columns v).
ANGULAR = (9, 9)


class DatasetError(FoPASMError):
    """A dataset file that is unreadable, of the wrong size or holds unexpected values (the message names it)."""


# ----------------------------------------------------------------------------- file readers


def _need(path: Path, what: str) -> Path:
    if not path.is_file():
        raise FileNotFoundError(f"{path}: missing, expected {what}")
    return path


def read_rgb(path: str | Path) -> Tensor:
    """An image file as ``(3, H, W)`` uint8 RGB; an alpha channel is dropped.

    Raises:
        FileNotFoundError: no such file. DatasetError: not a readable 8-bit image.
    """
    path = _need(Path(path), "an RGB image")
    try:
        with Image.open(path) as im:
            im.load()
            if im.mode not in ("RGB", "RGBA", "L", "LA", "P"):
                raise DatasetError(f"{path}: image mode {im.mode!r}, expected 8-bit RGB(A)")
            arr = np.asarray(im.convert("RGB"))
    except DatasetError:
        raise
    except (OSError, SyntaxError, ValueError) as err:
        raise DatasetError(f"{path}: unreadable image ({err})") from None
    return torch.from_numpy(arr.copy()).permute(2, 0, 1)


def read_gray(path: str | Path) -> np.ndarray:
    """A mask image as ``(H, W)`` uint8 (RGB masks are converted to luminance)."""
    path = _need(Path(path), "a mask image (0/255)")
    try:
        with Image.open(path) as im:
            return np.asarray(im.convert("L")).copy()
    except (OSError, SyntaxError, ValueError) as err:
        raise DatasetError(f"{path}: unreadable mask image ({err})") from None



# ----------------------------------------------------------------------------- transforms


class RandomScaleCropFlip:
    """One random scale, crop and horizontal flip for all views and the label of a sample.

    Angular-correct for SAI samples (the flip swaps the mirrored views, ``fopasm.lightfield.flip_views``);
    focal stacks keep their slice order. The label is resized with nearest neighbour and padded with
    ``label_fill``.

    Args:
        scale: range of the resize factor (uniform).
        crop: ``(h, w)`` of the output; ``None``: the input's own size.
        flip_p: probability of the horizontal flip.
        label_fill: label value of padded pixels (255 = ignore for UrbanLF; 0 for DUTLF-V2 masks).
        generator: a ``torch.Generator`` for reproducible draws (default: torch's global RNG, which
            ``DataLoader`` seeds per worker).
    """

    def __init__(
        self,
        scale: tuple[float, float] = (0.5, 2.0),
        crop: tuple[int, int] | None = None,
        flip_p: float = 0.5,
        label_fill: int = IGNORE_INDEX,
        generator: torch.Generator | None = None,
    ) -> None:
        if not 0 < scale[0] <= scale[1]:
            raise FoPASMError(f"scale must be (lo, hi) with 0 < lo <= hi, got scale={scale}")
        if not 0 <= flip_p <= 1:
            raise FoPASMError(f"flip_p must be in [0, 1], got flip_p={flip_p}")
        self.scale, self.crop, self.flip_p, self.label_fill, self.generator = (
            scale,
            crop,
            flip_p,
            label_fill,
            generator,
        )

    def _rand(self) -> float:
        return float(torch.rand((), generator=self.generator))

    def __call__(self, sample: dict) -> dict:
        key = "label" if "label" in sample else "mask"
        views, label = sample["views"], sample[key]
        h, w = views.shape[-2:]
        ch, cw = self.crop or (h, w)
        s = self.scale[0] + (self.scale[1] - self.scale[0]) * self._rand()
        rh, rw = max(1, round(h * s)), max(1, round(w * s))
        top = int(self._rand() * (max(rh, ch) - ch + 1))
        left = int(self._rand() * (max(rw, cw) - cw + 1))
        flip = self._rand() < self.flip_p
        coords = sample.get("coords") if sample["representation"] == "sai" else None
        views, label = scale_crop_flip(
            views, label, scale=s, crop=(ch, cw), offset=(top, left), flip=flip, coords=coords,
            angular=ANGULAR, label_fill=self.label_fill,
        )  # fmt: skip
        return {**sample, "views": views, key: label}

    def __repr__(self) -> str:
        return f"RandomScaleCropFlip(scale={self.scale}, crop={self.crop}, flip_p={self.flip_p})"



def read_views(paths: Sequence[str | Path]) -> Tensor:
    """Image files of one light field's views as ``(S, 3, H, W)`` uint8, in the order given.

    Raises:
        FileNotFoundError: a file is missing. DatasetError: unreadable, or not all of the first (center)
            view's size.
    """
    imgs: list[Tensor] = []
    for path in paths:
        img = read_rgb(path)
        if imgs and img.shape != imgs[0].shape:
            raise DatasetError(
                f"{path}: view is {img.shape[1]}x{img.shape[2]}, the center view is "
                f"{imgs[0].shape[1]}x{imgs[0].shape[2]} ({Path(paths[0]).name})"
            )
        imgs.append(img)
    return torch.stack(imgs)


def normalize_views(views: Tensor, aux_norm: str = "imagenet", mean: Sequence[float] = IMAGENET_MEAN,
                    std: Sequence[float] = IMAGENET_STD) -> Tensor:
    """Standardise ``views (S, 3, H, W)`` in [0, 1] as the loaders do: ``(x - mean) / std`` (ImageNet
    statistics) on the center (view 0); on the others too (``"imagenet"``) or left in [0, 1] (``"unit"``,
    CMNeXt's handling of auxiliary views)."""
    mean = torch.tensor(mean, dtype=views.dtype).view(3, 1, 1)
    std = torch.tensor(std, dtype=views.dtype).view(3, 1, 1)
    if aux_norm == "imagenet":
        return (views - mean) / std
    return torch.cat([(views[:1] - mean) / std, views[1:]])


def resize_views(views: Tensor, size: tuple[int, int]) -> Tensor:
    """``views (S, 3, H, W)`` float resized to ``size`` (bilinear, antialiased), as ``DUTLFV2(size=...)`` does."""
    return F.interpolate(views, size=tuple(size), mode="bilinear", align_corners=False, antialias=True)


def _normalize(views: Tensor, normalize: bool, aux_norm: str) -> Tensor:
    return normalize_views(views, aux_norm) if normalize else views


def _check_options(transform, augment: bool, aux_norm: str) -> None:
    if aux_norm not in ("imagenet", "unit"):
        raise FoPASMError(f"aux_norm must be 'imagenet' or 'unit', got aux_norm={aux_norm!r}")
    if transform is not None and augment:
        raise FoPASMError("pass either transform= or augment=True, not both")



def _natural(name: str) -> list:
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", name)]

