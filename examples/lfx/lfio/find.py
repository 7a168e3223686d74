"""Finding the light fields under ``--input`` and reading the views a checkpoint takes from each.

An input is a view folder (:mod:`.names`), an array file (:mod:`.arrays`), an image holding a mosaic
or, with ``--lenslet N``, a lenslet image (:mod:`.images`), or a DUTLF-V2 focal-stack ``.mat`` with its
all-in-focus image. A folder that is none of these is searched recursively; in a DUTLF-V2 root the
parts the checkpoint's representation does not use are skipped. A folder whose names cannot be read
(two readings, say) becomes an :class:`Item` carrying its error, so a batch reports it and goes on.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

from torch import Tensor

from ..data import read_fs_views
from ..data.common import _natural
from .arrays import ARRAY_EXTS, open_array
from .grids import Grid, take_views
from .images import IMAGE_EXTS, lenslet_views, mosaic_views, read_image
from .names import DUTLF_PART, detect_views
from .spec import InputError, ReadOptions, Spec

__all__ = ["Item", "find_inputs", "read_input"]

_MOSAIC_GRID = (9, 9)  # DUTLF-V2's


@dataclass
class Item:
    """One light field to predict on: ``kind`` is ``views``, ``array``, ``image`` (mosaic or lenslet),
    ``focal`` or ``error`` (a folder that could not be read; ``error`` says why)."""

    path: Path
    kind: str
    rel: Path  # output path relative to --out, without suffix
    error: str | None = None


def _is_focal_mat(path: Path) -> bool:
    """A DUTLF-V2 focal stack: a MATLAB v5 file whose only 3-d array is ``img``, H x W x 36."""
    import scipy.io

    try:
        found = {name: shape for name, shape, _ in scipy.io.whosmat(path)}
    except Exception:  # v7.3 (HDF5) and unreadable files are not DUTLF-V2 focal stacks
        return False
    return len(found.get("img", ())) == 3 and found["img"][2] == 36


def _file_kind(path: Path, spec: Spec) -> str | None:
    suffix = path.suffix.lower()
    if suffix == ".mat" and (spec.representation == "fs" or _is_focal_mat(path)):
        return "focal"
    if suffix in ARRAY_EXTS:
        return "array"
    if suffix in IMAGE_EXTS:
        return "image"
    return None


def find_inputs(path: Path, spec: Spec, options: ReadOptions = ReadOptions()) -> list[Item]:
    """The light fields at ``path``: the file or view folder itself, or those in a folder of many.

    Raises:
        InputError: no such path, an unsupported file, or nothing usable in the folder.
    """
    if not path.exists():
        raise InputError(f"{path}: no such file or folder, expected a light field or a folder of them")
    if path.is_file():
        kind = _file_kind(path, spec)
        if kind is None:
            raise InputError(f"{path}: unsupported file type {path.suffix or '(none)'}, expected an image "
                             f"({'/'.join(IMAGE_EXTS)}), an array file ({'/'.join(ARRAY_EXTS)}) or a folder of views")
        return [Item(path, kind, Path(path.stem))]
    if detect_views(path, options):
        return [Item(path, "views", Path(path.name))]
    items: list[Item] = []
    _collect(path, Path(), spec, options, items)
    if not items:
        raise InputError(f"{path}: no light field found, expected a folder of views (e.g. u_v.png, input_CamNNN.png), "
                         f"mosaic or lenslet images, array files ({'/'.join(ARRAY_EXTS)}) or focal-stack .mat files")
    return items


def _skip_part(folder: Path, representation: str) -> bool:
    m = DUTLF_PART.match(folder.name)
    return bool(m) and m.group(2).lower() != ("focals" if representation == "fs" else "array")


def _collect(folder: Path, rel: Path, spec: Spec, options: ReadOptions, items: list[Item]) -> None:
    for child in sorted(folder.iterdir(), key=lambda p: _natural(p.name)):
        if child.name.startswith("."):
            continue
        if child.is_dir():
            if _skip_part(child, spec.representation):
                continue
            try:
                views = detect_views(child, options)
            except InputError as err:
                items.append(Item(child, "error", rel / child.name, str(err)))
                continue
            if views:
                items.append(Item(child, "views", rel / child.name))
            else:
                _collect(child, rel / child.name, spec, options, items)
        elif (kind := _file_kind(child, spec)) is not None:
            if kind == "image" and spec.representation == "fs":
                continue  # all-in-focus images beside .mat files are read with them
            items.append(Item(child, kind, rel / child.stem))


# ----------------------------------------------------------------------------- reading one input


def _all_in_focus(mat: Path) -> Path:
    candidates = []
    m = re.match(r"^(.*)_focals$", mat.parent.name, re.IGNORECASE)
    if m:
        candidates.append(mat.parent.parent / f"{m.group(1)}_images" / f"{mat.stem}.jpg")
    candidates += [mat.with_suffix(".jpg"), mat.with_suffix(".png")]
    for path in candidates:
        if path.is_file():
            return path
    raise InputError(f"{mat}: no all-in-focus image, which the checkpoint's focal-stack input starts with; "
                     "expected " + " or ".join(str(p) for p in candidates))


def _grid(item: Item, options: ReadOptions) -> tuple[Grid, object]:
    """The item's angular grid and a handle to close after reading (HDF5 files), or None."""
    if item.kind == "views":
        reading = detect_views(item.path, options)
        if reading is None:
            raise InputError(f"{item.path}: no view files found")
        views = {key: (lambda p=path: read_image(p)) for key, path in reading.files.items()}
        return Grid(item.path, reading.shape, views, reading.describe(), reading.name_of), None
    if item.kind == "array":
        lf, handle = open_array(item.path, options.key, options.axes)
        views = {(u, v): (lambda u=u, v=v: lf.view(u, v)) for u in range(lf.shape[0]) for v in range(lf.shape[1])}
        return Grid(item.path, lf.shape, views, f"a {lf.shape[0]}x{lf.shape[1]} array, axes {lf.axes}"), handle
    image = read_image(item.path)
    if options.lenslet:
        n = options.lenslet
        tiles, what = lenslet_views(image, n, item.path), f"a lenslet image of {n}x{n} views (--lenslet {n})"
        shape = (n, n)
    else:
        shape = tuple(options.grid or _MOSAIC_GRID)
        tiles, what = mosaic_views(image, shape, item.path), f"a {shape[0]}x{shape[1]} mosaic"
    return Grid(item.path, shape, {k: (lambda t=t: t) for k, t in tiles.items()}, what), None


def read_input(item: Item, spec: Spec, options: ReadOptions = ReadOptions()) -> Tensor:
    """The views the checkpoint takes, ``(S, 3, H, W)`` float32 in [0, 1] at the input's native size.

    Raises:
        InputError: the input is unreadable, of the other representation, or lacks a view (named).
    """
    if item.kind == "error":
        raise InputError(item.error)
    if item.kind == "focal":
        if spec.representation != "fs":
            raise InputError(f"{item.path}: a focal stack, but the checkpoint takes sub-aperture views "
                             "(representation 'sai'); give a folder of views, an array file or a mosaic")
        return read_fs_views(_all_in_focus(item.path), item.path, spec.slices).float() / 255
    if spec.representation == "fs":
        raise InputError(f"{item.path}: sub-aperture views, but the checkpoint takes focal stacks (representation "
                         "'fs'); give a focal-stack .mat (key 'img', H x W x 36) with its all-in-focus image")
    grid, handle = _grid(item, options)
    try:
        return take_views(grid, spec.offsets, options.center)
    finally:
        if handle is not None:
            handle.close()

