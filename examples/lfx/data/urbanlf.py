"""UrbanLF (semantic segmentation, 9x9 sub-aperture images) in its raw layout (architecture.md 5)::

    <root>/<split>/Image<k>/<u>_<v>.png   # u, v in 1..9 (u = row, v = column), 5_5.png = center
    <root>/<split>/Image<k>/label.npy     # UrbanLF-Real: center label, ids 1..14, 0 = unlabelled
    <root>/<split>/Image<k>/5_5_label.npy # UrbanLF-Syn: the same for the center (other u_v_label.npy unused)

``u_v.png`` is view ``(u - 1, v - 1)`` in ``fopasm.lightfield``'s (row, column) order, nothing flipped
(geometry: ``lfx.data``).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import torch
from torch import Tensor
from torch.utils.data import Dataset

from fopasm.lightfield import mirror_index, view_set

from .common import (
    ANGULAR,
    IGNORE_INDEX,
    DatasetError,
    RandomScaleCropFlip,
    _check_options,
    _natural,
    _need,
    _normalize,
    read_views,
)

__all__ = [
    "URBANLF_CLASSES",
    "UrbanLF",
    "read_urbanlf_label",
    "read_urbanlf_views",
    "urbanlf_label_file",
    "urbanlf_samples",
]

#: UrbanLF classes in label-id order (id 1 = "bike" -> class 0).
URBANLF_CLASSES = (
    "bike", "building", "fence", "others", "person", "pole", "road",
    "sidewalk", "traffic sign", "vegetation", "vehicle", "bridge", "rider", "sky",
)  # fmt: skip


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


def read_urbanlf_views(folder: str | Path, coords: Sequence[tuple[int, int]]) -> Tensor:
    """The views ``coords`` (0-based ``(u, v)``) of one UrbanLF sample folder as ``(S, 3, H, W)`` uint8,
    read from ``<u+1>_<v+1>.png``.

    Raises:
        FileNotFoundError: a view is missing. DatasetError: unreadable, or views of different sizes.
    """
    folder = Path(folder)
    paths = [
        _need(folder / f"{u + 1}_{v + 1}.png", f"view ({u + 1}, {v + 1}) of the 9x9 light field")
        for u, v in coords
    ]
    return read_views(paths)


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
        views = read_urbanlf_views(folder, self.coords)
        sample = {
            "views": views.float() / 255,
            "representation": "sai",
            "name": folder.name,
            "coords": list(self.coords),
        }
        if self.labels:
            sample["label"] = read_urbanlf_label(
                self.label_files[index], self.num_classes, tuple(views.shape[-2:])
            )
        if self.transform is not None:
            sample = self.transform(sample)
        sample["views"] = _normalize(sample["views"], self.normalize, self.aux_norm)
        return sample
