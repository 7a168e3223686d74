"""DUTLF-V2 (salient object detection; focal stacks and a 9x9 view mosaic) in its layout (architecture.md 6.1)::

    <root>/Train/train_images/<name>.jpg  # all-in-focus RGB
    <root>/Train/train_masks/<name>.png   # ground truth, 0/255
    <root>/Train/train_focals/<name>.mat  # key 'img': H x W x 36 uint8, slice k in channels 3k..3k+2
    <root>/Train/train_array/<name>.jpg   # 9x9 mosaic: view (u, v) is the tile at row u, column v
    <root>/Test/test_{images,masks,focals,array}/...

The mosaic's tile at row ``u``, column ``v`` is view ``(u, v)`` in ``fopasm.lightfield``'s (row, column)
order, nothing flipped (geometry: ``lfx.data``).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import scipy.io
import torch
import torch.nn.functional as F
from torch import Tensor
from torch.utils.data import Dataset

from fopasm import FoPASMError
from fopasm.lightfield import mirror_index, view_set

from .common import (
    ANGULAR,
    DatasetError,
    RandomScaleCropFlip,
    _check_options,
    _need,
    _normalize,
    read_gray,
    read_rgb,
    resize_views,
)

__all__ = [
    "DUTLFV2",
    "DUTLF_SLICES",
    "dutlf_dirs",
    "dutlf_names",
    "dutlf_view_set",
    "focal_indices",
    "read_focal_stack",
    "read_fs_views",
    "read_mosaic",
]

DUTLF_SLICES = 12
_SAI_SETS = {1: "center", 5: "cross5", 9: "3x3", 33: "lf33", 81: "lf80"}


def read_focal_stack(path: str | Path, size: tuple[int, int] | None = None) -> Tensor:
    """A DUTLF-V2 focal ``.mat`` as ``(12, 3, H, W)`` uint8, slice ``k`` from channels ``3k..3k+2``.

    Raises:
        FileNotFoundError: no such file.
        DatasetError: unreadable (MATLAB v7.3 files need h5py), no key ``img``, not uint8 H x W x 36, or of
            another ``size`` than the image.
    """
    path = _need(Path(path), "a focal stack .mat (key 'img', H x W x 36)")
    try:
        mat = scipy.io.loadmat(path)
    except NotImplementedError:
        raise DatasetError(
            f"{path}: a MATLAB v7.3 (HDF5) file, which scipy.io cannot read; re-save as v7"
        ) from None
    except (OSError, ValueError, TypeError, scipy.io.matlab.MatReadError) as err:
        raise DatasetError(f"{path}: unreadable .mat ({err})") from None
    if "img" not in mat:
        keys = sorted(k for k in mat if not k.startswith("__"))
        raise DatasetError(f"{path}: no key 'img' in the .mat file, found keys {keys}")
    img = mat["img"]
    if img.ndim != 3 or img.shape[2] != 3 * DUTLF_SLICES:
        raise DatasetError(f"{path}: 'img' has shape {img.shape}, expected H x W x {3 * DUTLF_SLICES}")
    if img.dtype != np.uint8:
        raise DatasetError(f"{path}: 'img' has dtype {img.dtype}, expected uint8")
    if size is not None and img.shape[:2] != tuple(size):
        raise DatasetError(
            f"{path}: slices are {img.shape[0]}x{img.shape[1]}, the image is {size[0]}x{size[1]}"
        )
    return torch.from_numpy(img.copy()).reshape(*img.shape[:2], DUTLF_SLICES, 3).permute(2, 3, 0, 1)


def read_mosaic(path: str | Path, coords: Sequence[tuple[int, int]]) -> Tensor:
    """The tiles ``coords`` of a 9x9 view mosaic as ``(S, 3, h, w)`` uint8.

    Raises:
        DatasetError: the mosaic's height or width is not a multiple of 9 (and the errors of ``read_rgb``).
    """
    mosaic = read_rgb(path)
    _, mh, mw = mosaic.shape
    if mh % ANGULAR[0] or mw % ANGULAR[1]:
        raise DatasetError(f"{path}: mosaic is {mh}x{mw}, not divisible into 9x9 views")
    th, tw = mh // ANGULAR[0], mw // ANGULAR[1]
    return torch.stack([mosaic[:, u * th : (u + 1) * th, v * tw : (v + 1) * tw] for u, v in coords])



def dutlf_view_set(views: int | str | Sequence[tuple[int, int]]) -> list[tuple[int, int]]:
    """The 0-based ``(u, v)`` views of a DUTLF-V2 SAI sample, center first: an int picks a named set
    (1: center, 5: cross5, 9: 3x3, 33: lf33, 81: lf80); a view-set name or a list of ``(u, v)`` as they are.

    Raises:
        FoPASMError: an int without a named set, or a bad view set.
    """
    if isinstance(views, int) and views not in _SAI_SETS:
        raise FoPASMError(f"views={views} has no named SAI set; use one of {sorted(_SAI_SETS)} or a view set")
    return view_set(_SAI_SETS[views] if isinstance(views, int) else views, ANGULAR)


def read_fs_views(
    image: str | Path, focals: str | Path | None, slices: Sequence[int], size: tuple[int, int] | None = None
) -> Tensor:
    """A focal-stack sample as ``(1 + len(slices), 3, H, W)`` uint8: the all-in-focus ``image``, then the
    ``slices`` of the ``focals`` ``.mat`` (not read when ``slices`` is empty), near-to-far order kept.

    Args:
        size: ``(H, W)`` the image must have (its mask's size); ``None``: the image's own.

    Raises:
        FileNotFoundError / DatasetError: as ``read_rgb`` and ``read_focal_stack``; an image or slices of
            another size.
    """
    aif = read_rgb(image)
    hw = tuple(aif.shape[1:])
    if size is not None and hw != tuple(size):
        raise DatasetError(f"{image}: image is {hw[0]}x{hw[1]}, its mask is {size[0]}x{size[1]}")
    parts = [aif[None]]
    if slices:
        if focals is None:
            raise DatasetError(f"{image}: {len(slices)} focal slices asked for, but no focal stack given")
        parts.append(read_focal_stack(focals, hw)[list(slices)])
    return torch.cat(parts)


def dutlf_dirs(root: str | Path, split: str) -> dict[str, Path]:
    """The four folders of a DUTLF-V2 split: ``images``, ``masks``, ``focals``, ``array``."""
    if split not in ("train", "test"):
        raise FoPASMError(f"DUTLF-V2 split must be 'train' or 'test', got split={split!r}")
    top = Path(root) / split.capitalize()
    return {part: top / f"{split}_{part}" for part in ("images", "masks", "focals", "array")}


def dutlf_names(root: str | Path, split: str) -> list[str]:
    """Sample names (the stems of ``<split>_images/*.jpg``), sorted.

    Raises:
        FileNotFoundError: the images folder is missing. DatasetError: it holds no .jpg.
    """
    images = dutlf_dirs(root, split)["images"]
    if not images.is_dir():
        raise FileNotFoundError(
            f"{images}: DUTLF-V2 images folder not found (expected <root>/{split.capitalize()}/{split}_images/*.jpg)"
        )
    names = sorted(p.stem for p in images.glob("*.jpg"))
    if not names:
        raise DatasetError(f"{images}: no .jpg images, expected the all-in-focus RGB images <name>.jpg")
    return names


def focal_indices(n: int, total: int = DUTLF_SLICES) -> list[int]:
    """``n`` slice indices spread evenly over ``total`` slices, in order (the middle of each of n bins)."""
    if not 0 <= n <= total:
        raise FoPASMError(f"can pick 0..{total} focal slices, got {n}")
    return [int((k + 0.5) * total / n) for k in range(n)]


class DUTLFV2(Dataset):
    """DUTLF-V2 as focal stacks (``"fs"``) or sub-aperture images cut from the mosaic (``"sai"``).

    Args:
        root: the folder holding ``Train/`` and ``Test/``.
        split: ``"train"`` or ``"test"``.
        representation: ``"fs"``: the all-in-focus image, then ``views - 1`` focal slices chosen evenly
            from the 12 (``focal_indices``), near-to-far order kept; ``"sai"``: views cut from the mosaic,
            the center tile first.
        views: the number of views S; for ``"sai"`` an int picks a named set (1: center, 5: cross5,
            9: 3x3, 33: lf33, 81: lf80), or pass a view-set name or a list of ``(u, v)``.
        transform: a callable on the sample dict (views in [0, 1]), before normalisation.
        normalize: standardise with ImageNet statistics (LF Tracy does this for every slice).
        size: ``(H, W)`` to resize to (bilinear images, nearest masks); ``None`` keeps the native size,
            and then the mosaic's tiles must have the image's size.
        aux_norm: ``"imagenet"`` or ``"unit"`` (see ``UrbanLF``).
        augment: use ``RandomScaleCropFlip(scale=(1.0, 1.5), label_fill=0)`` (no padding, masks stay 0/1).

    Sample: ``views`` (S, 3, H, W) float32; ``mask`` (H, W) float32 in {0, 1} (GT > 128, as pysodmetrics binarises);
    ``representation``; ``name``; ``slices`` (fs) or ``coords`` (sai).

    Raises:
        FileNotFoundError: a folder or a sample's mask / focal / mosaic file is missing (checked here).
        DatasetError / FoPASMError: an empty split, bad options; when read, an unreadable file or a size
            or format mismatch.
    """

    def __init__(
        self,
        root: str | Path,
        split: str = "train",
        representation: str = "fs",
        views: int | str | Sequence[tuple[int, int]] = 5,
        transform: Callable[[dict], dict] | None = None,
        normalize: bool = True,
        *,
        size: tuple[int, int] | None = None,
        aux_norm: str = "imagenet",
        augment: bool = False,
    ) -> None:
        _check_options(transform, augment, aux_norm)
        if representation not in ("fs", "sai"):
            raise FoPASMError(f"representation must be 'fs' or 'sai', got representation={representation!r}")
        self.representation, self.size = representation, size
        if representation == "fs":
            if not isinstance(views, int) or not 1 <= views <= DUTLF_SLICES + 1:
                raise FoPASMError(
                    f"for focal stacks views must be an int in 1..{DUTLF_SLICES + 1}, got views={views!r}"
                )
            self.slices = focal_indices(views - 1)
        else:
            self.coords = dutlf_view_set(views)
        self.transform = RandomScaleCropFlip(scale=(1.0, 1.5), label_fill=0) if augment else transform
        if (
            representation == "sai"
            and isinstance(self.transform, RandomScaleCropFlip)
            and self.transform.flip_p > 0
        ):
            mirror_index(self.coords, ANGULAR)
        self.normalize, self.aux_norm = normalize, aux_norm
        self.dirs = dutlf_dirs(root, split)
        self.names = dutlf_names(root, split)
        aux = ("focals", ".mat") if representation == "fs" else ("array", ".jpg")
        for name in self.names:
            _need(self.dirs["masks"] / f"{name}.png", "the ground-truth mask (0/255 PNG)")
            if representation == "sai" or self.slices:
                _need(
                    self.dirs[aux[0]] / f"{name}{aux[1]}",
                    "the focal stack" if aux[0] == "focals" else "the 9x9 mosaic",
                )

    def __len__(self) -> int:
        return len(self.names)

    def __getitem__(self, index: int) -> dict:
        name = self.names[index]
        mask_path = self.dirs["masks"] / f"{name}.png"
        mask = read_gray(mask_path)
        hw = mask.shape
        sample: dict = {"representation": self.representation, "name": name}
        if self.representation == "fs":
            views = read_fs_views(
                self.dirs["images"] / f"{name}.jpg", self.dirs["focals"] / f"{name}.mat", self.slices, hw
            )
            sample["slices"] = list(self.slices)
        else:
            mosaic_path = self.dirs["array"] / f"{name}.jpg"
            views = read_mosaic(mosaic_path, self.coords)
            if self.size is None and tuple(views.shape[-2:]) != hw:
                raise DatasetError(
                    f"{mosaic_path}: views are {views.shape[-2]}x{views.shape[-1]}, the mask is {hw[0]}x{hw[1]}; "
                    "pass size=(H, W) to resize both"
                )
            sample["coords"] = list(self.coords)
        views = views.float() / 255
        mask_t = torch.from_numpy(mask > 128).float()
        if self.size is not None and tuple(self.size) != hw:
            views = resize_views(views, self.size)
            mask_t = F.interpolate(mask_t[None, None], size=tuple(self.size), mode="nearest-exact")[0, 0]
        sample.update(views=views, mask=mask_t)
        if self.transform is not None:
            sample = self.transform(sample)
        sample["views"] = _normalize(sample["views"], self.normalize, self.aux_norm)
        return sample
