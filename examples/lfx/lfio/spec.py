"""What a checkpoint takes (:class:`Spec`), how the user said to read the inputs (:class:`ReadOptions`)
and the error every reader raises (:class:`InputError`)."""

from __future__ import annotations

from dataclasses import dataclass

from ..data.common import IMAGENET_MEAN, IMAGENET_STD

__all__ = ["InputError", "ReadOptions", "Spec", "first_line"]


class InputError(ValueError):
    """An input or checkpoint that cannot be used; the message names the file and what was expected."""


def first_line(err: BaseException) -> str:
    """The first line of a library's error message (or its type's name), to quote in one of ours."""
    text = str(err).strip()
    return text.splitlines()[0] if text else type(err).__name__


@dataclass
class Spec:
    """What the checkpoint's model takes: task, classes, representation, views and normalisation.

    ``coords`` are 0-based ``(u, v)`` on the checkpoint's ``angular`` grid, the center first; a light
    field of another grid gives the views at the same offsets from its own center (:attr:`offsets`).
    """

    task: str  # "seg" or "sod"
    representation: str  # "sai" or "fs"
    num_classes: int
    coords: list[tuple[int, int]] | None  # SAI
    slices: list[int] | None  # FS: focal slices after the all-in-focus image
    size: tuple[int, int] | None  # the size views are resized to (SOD); None: native (segmentation)
    class_names: list[str] | None = None
    angular: tuple[int, int] = (9, 9)
    mean: tuple[float, ...] = IMAGENET_MEAN
    std: tuple[float, ...] = IMAGENET_STD
    aux_norm: str = "imagenet"  # "imagenet": every view standardised; "unit": the center only

    @property
    def num_views(self) -> int:
        return len(self.coords) if self.coords is not None else 1 + len(self.slices)

    @property
    def offsets(self) -> list[tuple[int, int]]:
        """The views as ``(du, dv)`` from the center of the checkpoint's grid, the center first."""
        cu, cv = self.angular[0] // 2, self.angular[1] // 2
        return [(u - cu, v - cv) for u, v in self.coords or []]


@dataclass
class ReadOptions:
    """The reading flags of ``predict_lfx.py``; ``None`` everywhere means "detect it"."""

    layout: str = "auto"  # auto, urbanlf, hci, rowcol or files (every image a light field of its own)
    names: str | None = None  # a file-name pattern with {u} {v} or {i}, * for other fields
    grid: tuple[int, int] | None = None  # (U, V) of a flat-indexed view folder or of a mosaic
    center: tuple[int, int] | None = None  # 0-based (row, column) of the center view, for even grids
    key: str | None = None  # the array's name in .h5/.mat/.npz files
    axes: str | None = None  # axis order of array files, e.g. "uvhwc"
    lenslet: int | None = None  # N: images are lenslet / macro-pixel images of N x N views
