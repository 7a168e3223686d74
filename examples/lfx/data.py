"""UrbanLF and DUTLF-V2 as torch Datasets, read from their published layouts (architecture.md 5, 6.1).

UrbanLF (semantic segmentation, 9x9 sub-aperture images)::

    <root>/<split>/Image<k>/<u>_<v>.png   # u, v in 1..9 (u = row, v = column), 5_5.png = center
    <root>/<split>/Image<k>/label.npy     # UrbanLF-Real: center label, ids 1..14, 0 = unlabelled
    <root>/<split>/Image<k>/5_5_label.npy # UrbanLF-Syn: the same for the center (other u_v_label.npy unused)

DUTLF-V2 (salient object detection; focal stacks and a 9x9 view mosaic)::

    <root>/Train/train_images/<name>.jpg  # all-in-focus RGB
    <root>/Train/train_masks/<name>.png   # ground truth, 0/255
    <root>/Train/train_focals/<name>.mat  # key 'img': H x W x 36 uint8, slice k in channels 3k..3k+2
    <root>/Train/train_array/<name>.jpg   # 9x9 mosaic: view (u, v) is the tile at row u, column v
    <root>/Test/test_{images,masks,focals,array}/...

Samples are dicts: ``views`` (S, 3, H, W) float32, center first; ``label`` (H, W) int64 (UrbanLF) or
``mask`` (H, W) float32 in {0, 1} (DUTLF-V2); ``representation`` ``"sai"`` or ``"fs"``; ``name``; and
``coords`` (0-based (u, v) per view, SAI) or ``slices`` (focal slice indices, FS).

Check a downloaded root with ``python -m lfx.data verify <root>`` (run from ``examples/``).
"""

from __future__ import annotations

import argparse
import re
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import scipy.io
import torch
import torch.nn.functional as F
from PIL import Image
from torch import Tensor
from torch.utils.data import Dataset

from fopasm import FoPASMError
from fopasm.lightfield import mirror_index, scale_crop_flip, view_set

__all__ = [
    "DUTLFV2",
    "IGNORE_INDEX",
    "IMAGENET_MEAN",
    "IMAGENET_STD",
    "URBANLF_CLASSES",
    "DatasetError",
    "RandomScaleCropFlip",
    "UrbanLF",
    "verify",
]

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
IGNORE_INDEX = 255
ANGULAR = (9, 9)
#: UrbanLF classes in label-id order (id 1 = "bike" -> class 0).
URBANLF_CLASSES = (
    "bike", "building", "fence", "others", "person", "pole", "road",
    "sidewalk", "traffic sign", "vegetation", "vehicle", "bridge", "rider", "sky",
)  # fmt: skip
DUTLF_SLICES = 12
_SAI_SETS = {1: "center", 5: "cross5", 9: "3x3", 33: "lf33", 81: "lf80"}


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


def read_urbanlf_label(
    path: str | Path, num_classes: int = 14, size: tuple[int, int] | None = None
) -> Tensor:
    """A UrbanLF ``.npy`` label as ``(H, W)`` int64 classes: ids ``1..num_classes`` -> ``0..num_classes-1``,
    0 and 255 (unlabelled) -> ``IGNORE_INDEX``.

    Raises:
        FileNotFoundError: no such file.
        DatasetError: unreadable, not (H, W), not integer-valued, of another ``size`` than the views, or
            with an id outside ``{0, 1..num_classes, 255}``.
    """
    path = _need(Path(path), "a UrbanLF label .npy")
    try:
        lab = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as err:
        raise DatasetError(f"{path}: unreadable .npy ({err})") from None
    if lab.ndim != 2:
        raise DatasetError(f"{path}: label of shape {lab.shape}, expected (H, W)")
    if size is not None and lab.shape != tuple(size):
        raise DatasetError(
            f"{path}: label is {lab.shape[0]}x{lab.shape[1]}, the views are {size[0]}x{size[1]}"
        )
    integral = np.issubdtype(lab.dtype, np.integer)
    if not integral and (not np.issubdtype(lab.dtype, np.floating) or not np.all(np.mod(lab, 1) == 0)):
        raise DatasetError(f"{path}: label dtype {lab.dtype} with non-integer values, expected integer ids")
    lab = lab.astype(np.int64)
    values = np.unique(lab)
    bad = [int(x) for x in values if not (0 <= x <= num_classes or x == 255)]
    if bad:
        raise DatasetError(
            f"{path}: label ids {bad[:10]} outside 1..{num_classes} (0 and 255 = unlabelled); "
            f"found ids {values.tolist()[:20]}; pass num_classes= if the set has more classes"
        )
    out = np.full(lab.shape, IGNORE_INDEX, dtype=np.int64)
    valid = (lab >= 1) & (lab <= num_classes)
    out[valid] = lab[valid] - 1
    return torch.from_numpy(out)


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


def _normalize(views: Tensor, normalize: bool, aux_norm: str) -> Tensor:
    """ImageNet statistics on the center; on the others too (``"imagenet"``) or just /255 (``"unit"``,
    CMNeXt's handling of auxiliary views)."""
    if not normalize:
        return views
    mean = torch.tensor(IMAGENET_MEAN).view(3, 1, 1)
    std = torch.tensor(IMAGENET_STD).view(3, 1, 1)
    if aux_norm == "imagenet":
        return (views - mean) / std
    return torch.cat([(views[:1] - mean) / std, views[1:]])


def _check_options(transform, augment: bool, aux_norm: str) -> None:
    if aux_norm not in ("imagenet", "unit"):
        raise FoPASMError(f"aux_norm must be 'imagenet' or 'unit', got aux_norm={aux_norm!r}")
    if transform is not None and augment:
        raise FoPASMError("pass either transform= or augment=True, not both")


# ----------------------------------------------------------------------------- UrbanLF


def _natural(name: str) -> list:
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", name)]


def urbanlf_samples(root: str | Path, split: str) -> list[Path]:
    """The sample folders of one UrbanLF split, in natural order (Image2 before Image10).

    Raises:
        FileNotFoundError: the split folder is missing. DatasetError: it holds no sample folder.
    """
    folder = Path(root) / split
    if not folder.is_dir():
        found = sorted(p.name for p in Path(root).iterdir() if p.is_dir()) if Path(root).is_dir() else []
        raise FileNotFoundError(
            f"{folder}: UrbanLF split folder not found (expected <root>/{split}/Image<k>/<u>_<v>.png); "
            f"folders in {root}: {found}"
        )
    samples = sorted(
        (p for p in folder.iterdir() if p.is_dir() and not p.name.startswith(".")),
        key=lambda p: _natural(p.name),
    )
    if not samples:
        raise DatasetError(
            f"{folder}: no sample folders, expected {folder}/Image<k>/5_5.png and 81 u_v.png views"
        )
    return samples


def urbanlf_label_file(folder: Path) -> Path | None:
    """``label.npy`` (Real) or ``5_5_label.npy`` (Syn), told apart by which file is present; ``None`` if neither.

    Raises:
        DatasetError: both are present (the variant is ambiguous).
    """
    real, syn = folder / "label.npy", folder / "5_5_label.npy"
    if real.is_file() and syn.is_file():
        raise DatasetError(
            f"{folder}: both label.npy (UrbanLF-Real) and 5_5_label.npy (UrbanLF-Syn); keep one"
        )
    return real if real.is_file() else syn if syn.is_file() else None


class UrbanLF(Dataset):
    """UrbanLF (Real or Syn) in its raw layout: center-first SAIs and the center label.

    Args:
        root: the folder holding the split folders (e.g. ``UrbanLF/Syn`` or ``UrbanLF/real``; its name
            does not matter: Real and Syn are told apart by the label file present in each sample).
        split: ``"train"``, ``"val"`` or ``"test"``.
        views: a view-set name or list of 0-based ``(u, v)`` (``fopasm.lightfield.view_set``).
        transform: a callable on the sample dict (views in [0, 1]), applied before normalisation.
        normalize: standardise with ImageNet statistics.
        aux_norm: ``"imagenet"`` (all views) or ``"unit"`` (auxiliary views left in [0, 1], as CMNeXt).
        num_classes: label ids ``1..num_classes`` are valid (14 for UrbanLF; fewer for synthetic sets).
        labels: read labels (``False`` for the unlabelled test split).
        augment: use ``RandomScaleCropFlip()`` as the transform.

    Sample: ``views`` (S, 3, H, W) float32; ``label`` (H, W) int64 in ``0..num_classes-1`` or 255;
    ``representation`` ``"sai"``; ``name`` (the folder name); ``coords`` (the view list).

    Raises:
        FileNotFoundError: the split, a view or a label file is missing (checked for every sample here).
        DatasetError / FoPASMError: an empty split, ambiguous labels, bad options; when a sample is
            read, a wrong size or an out-of-range label id.

    Example:
        >>> ds = UrbanLF("data/UrbanLF/Syn", "train", views="cross5")  # doctest: +SKIP
        >>> ds[0]["views"].shape  # doctest: +SKIP
        torch.Size([5, 3, 480, 640])
    """

    def __init__(
        self,
        root: str | Path,
        split: str = "train",
        views: str | Sequence[tuple[int, int]] = "cross5",
        transform: Callable[[dict], dict] | None = None,
        normalize: bool = True,
        *,
        aux_norm: str = "imagenet",
        num_classes: int = 14,
        labels: bool = True,
        augment: bool = False,
    ) -> None:
        _check_options(transform, augment, aux_norm)
        self.coords = view_set(views, ANGULAR)
        self.transform = RandomScaleCropFlip() if augment else transform
        if isinstance(self.transform, RandomScaleCropFlip) and self.transform.flip_p > 0:
            mirror_index(self.coords, ANGULAR)  # the flip needs a mirror-symmetric view set
        self.normalize, self.aux_norm, self.num_classes, self.labels = (
            normalize,
            aux_norm,
            num_classes,
            labels,
        )
        self.samples = urbanlf_samples(root, split)
        self.label_files: list[Path | None] = []
        for folder in self.samples:
            for u, v in self.coords:
                _need(folder / f"{u + 1}_{v + 1}.png", f"view ({u + 1}, {v + 1}) of the 9x9 light field")
            label = urbanlf_label_file(folder) if labels else None
            if labels and label is None:
                raise FileNotFoundError(
                    f"{folder}: no label.npy (UrbanLF-Real) or 5_5_label.npy (UrbanLF-Syn); "
                    "pass labels=False for the unlabelled test split"
                )
            self.label_files.append(label)

    @property
    def variant(self) -> str:
        """``"real"``, ``"syn"``, ``"mixed"`` or ``"unlabelled"``, from the label files present."""
        kinds = {
            None if p is None else ("real" if p.name == "label.npy" else "syn") for p in self.label_files
        }
        return "unlabelled" if kinds == {None} else kinds.pop() if len(kinds) == 1 else "mixed"

    def __len__(self) -> int:
        return len(self.samples)

    def __getitem__(self, index: int) -> dict:
        folder = self.samples[index]
        imgs = []
        for u, v in self.coords:
            path = folder / f"{u + 1}_{v + 1}.png"
            img = read_rgb(path)
            if imgs and img.shape != imgs[0].shape:
                raise DatasetError(
                    f"{path}: view is {img.shape[1]}x{img.shape[2]}, the center view is "
                    f"{imgs[0].shape[1]}x{imgs[0].shape[2]}"
                )
            imgs.append(img)
        sample = {
            "views": torch.stack(imgs).float() / 255,
            "representation": "sai",
            "name": folder.name,
            "coords": list(self.coords),
        }
        if self.labels:
            sample["label"] = read_urbanlf_label(
                self.label_files[index], self.num_classes, tuple(imgs[0].shape[1:])
            )
        if self.transform is not None:
            sample = self.transform(sample)
        sample["views"] = _normalize(sample["views"], self.normalize, self.aux_norm)
        return sample


# ----------------------------------------------------------------------------- DUTLF-V2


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
            if isinstance(views, int) and views not in _SAI_SETS:
                raise FoPASMError(
                    f"views={views} has no named SAI set; use one of {sorted(_SAI_SETS)} or a view set"
                )
            self.coords = view_set(_SAI_SETS[views] if isinstance(views, int) else views, ANGULAR)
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
            image_path = self.dirs["images"] / f"{name}.jpg"
            aif = read_rgb(image_path)
            if tuple(aif.shape[1:]) != hw:
                raise DatasetError(
                    f"{image_path}: image is {aif.shape[1]}x{aif.shape[2]}, its mask is {hw[0]}x{hw[1]}"
                )
            parts = [aif[None]]
            if self.slices:
                parts.append(read_focal_stack(self.dirs["focals"] / f"{name}.mat", hw)[self.slices])
            views = torch.cat(parts)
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
            views = F.interpolate(
                views, size=tuple(self.size), mode="bilinear", align_corners=False, antialias=True
            )
            mask_t = F.interpolate(mask_t[None, None], size=tuple(self.size), mode="nearest-exact")[0, 0]
        sample.update(views=views, mask=mask_t)
        if self.transform is not None:
            sample = self.transform(sample)
        sample["views"] = _normalize(sample["views"], self.normalize, self.aux_norm)
        return sample


# ----------------------------------------------------------------------------- verify


def _verify_urbanlf(root: Path, num_classes: int, limit: int | None, problems: list[str]) -> None:
    print(f"UrbanLF at {root} (label ids 1..{num_classes} valid, 0/255 unlabelled)")
    all_views = view_set("lf80", ANGULAR)
    for split in ("train", "val", "test"):
        if not (root / split).is_dir():
            print(f"  {split}: missing")
            continue
        try:
            samples = urbanlf_samples(root, split)
        except (DatasetError, FileNotFoundError) as err:
            problems.append(str(err))
            continue
        sizes, kinds, ids, unlabelled = set(), {"real": 0, "syn": 0}, set(), 0
        for folder in samples[:limit]:
            missing = [
                f"{u + 1}_{v + 1}.png"
                for u, v in all_views
                if not (folder / f"{u + 1}_{v + 1}.png").is_file()
            ]
            if missing:
                problems.append(f"{folder}: missing {len(missing)} of 81 views: {', '.join(missing[:6])}")
            try:
                label = urbanlf_label_file(folder)
                shapes = {tuple(read_rgb(folder / f"{u + 1}_{v + 1}.png").shape[1:])
                          for u, v in all_views if (folder / f"{u + 1}_{v + 1}.png").is_file()}  # fmt: skip
                if len(shapes) > 1:
                    problems.append(f"{folder}: views of different sizes {sorted(shapes)}")
                sizes |= shapes
                if label is None:
                    unlabelled += 1
                    if split != "test":
                        problems.append(f"{folder}: no label.npy or 5_5_label.npy")
                    continue
                kinds["real" if label.name == "label.npy" else "syn"] += 1
                lab = read_urbanlf_label(label, num_classes, shapes.pop() if len(shapes) == 1 else None)
                ids |= {int(i) + 1 for i in lab.unique() if i != IGNORE_INDEX}
            except (DatasetError, FileNotFoundError) as err:
                problems.append(str(err))
        counted = f" (checked {min(limit, len(samples))})" if limit else ""
        size_txt = ", ".join(f"{h}x{w}" for h, w in sorted(sizes)) or "-"
        print(
            f"  {split}: {len(samples)} samples{counted}, views {size_txt}, labels: {kinds['real']} real (label.npy), "
            f"{kinds['syn']} syn (5_5_label.npy), {unlabelled} none; label ids present {sorted(ids)}"
        )


def _verify_dutlf(root: Path, limit: int | None, problems: list[str]) -> None:
    print(f"DUTLF-V2 at {root}")
    for split in ("train", "test"):
        dirs = dutlf_dirs(root, split)
        if not dirs["images"].parent.is_dir():
            print(f"  {split}: missing ({dirs['images'].parent})")
            continue
        absent = [str(d) for d in dirs.values() if not d.is_dir()]
        problems += [f"{d}: folder missing" for d in absent]
        try:
            names = dutlf_names(root, split)
        except (DatasetError, FileNotFoundError) as err:
            problems.append(str(err))
            continue
        sizes, mask_values, ok = set(), set(), {"focals": 0, "array": 0}
        for name in names[:limit]:
            try:
                hw = tuple(read_rgb(dirs["images"] / f"{name}.jpg").shape[1:])
                sizes.add(hw)
                mask = read_gray(dirs["masks"] / f"{name}.png")
                mask_values |= set(np.unique(mask).tolist())
                if mask.shape != hw:
                    problems.append(f"{dirs['masks'] / name}.png: mask is {mask.shape}, the image is {hw}")
            except (DatasetError, FileNotFoundError) as err:
                problems.append(str(err))
                continue
            for part in ("focals", "array"):
                path = dirs[part] / f"{name}{'.mat' if part == 'focals' else '.jpg'}"
                try:
                    tile = read_focal_stack(path, hw) if part == "focals" else read_mosaic(path, [(4, 4)])
                    if part == "array" and tuple(tile.shape[-2:]) != hw:
                        problems.append(
                            f"{path}: mosaic tiles are {tuple(tile.shape[-2:])}, the image is {hw}"
                        )
                    ok[part] += 1
                except (DatasetError, FileNotFoundError) as err:
                    problems.append(str(err))
        binary = mask_values <= {0, 255}
        print(
            f"  {split}: {len(names)} samples, images {', '.join(f'{h}x{w}' for h, w in sorted(sizes)) or '-'}, "
            f"{ok['focals']} focal stacks and {ok['array']} mosaics readable, mask values "
            f"{'0/255' if binary else f'{len(mask_values)} distinct (binarised at > 128)'}"
        )


def verify(
    root: str | Path, dataset: str | None = None, *, num_classes: int = 14, limit: int | None = None
) -> list[str]:
    """Check a dataset root, print counts per split, sizes, label values; return the problems found.

    Args:
        root: a UrbanLF root (with ``train/``, ``val/``, ``test/``) or a DUTLF-V2 root (``Train/``, ``Test/``).
        dataset: ``"urbanlf"`` or ``"dutlf"``; ``None`` guesses from the folders.
        num_classes: valid UrbanLF label ids are ``1..num_classes``.
        limit: check only the first ``limit`` samples of each split.
    """
    root = Path(root)
    if not root.is_dir():
        return [f"{root}: no such folder"]
    if dataset is None:
        if (root / "Train").is_dir() or (root / "Test").is_dir():
            dataset = "dutlf"
        elif any((root / s).is_dir() for s in ("train", "val", "test")):
            dataset = "urbanlf"
        else:
            return [
                f"{root}: neither a UrbanLF root (train/, val/, test/) nor a DUTLF-V2 root (Train/, Test/)"
            ]
    problems: list[str] = []
    if dataset == "urbanlf":
        _verify_urbanlf(root, num_classes, limit, problems)
    elif dataset == "dutlf":
        _verify_dutlf(root, limit, problems)
    else:
        return [f"dataset must be 'urbanlf' or 'dutlf', got {dataset!r}"]
    return problems


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m lfx.data", description="Check a UrbanLF or DUTLF-V2 root."
    )
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("verify", help="count samples, check files, sizes and label values")
    p.add_argument("root")
    p.add_argument("--dataset", choices=["urbanlf", "dutlf"], default=None)
    p.add_argument("--num-classes", type=int, default=14)
    p.add_argument("--limit", type=int, default=None, help="check only the first N samples per split")
    args = parser.parse_args(argv)
    problems = verify(args.root, args.dataset, num_classes=args.num_classes, limit=args.limit)
    if problems:
        print(f"{len(problems)} problem(s):")
        for line in problems:
            print(f"  - {line}")
        return 1
    print("OK")
    return 0


if __name__ == "__main__":
    sys.exit(main())
