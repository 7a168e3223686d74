"""Light fields as users have them, found and read for a trained model: folders of sub-aperture images
(UrbanLF ``u_v.png``, HCI ``input_CamNNN.png``, ``row_col`` names), 9x9 view mosaics (DUTLF-V2's arrays) and
focal-stack ``.mat`` files with their all-in-focus image. ``examples/predict_lfx.py`` documents the layouts.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

from torch import Tensor

from .data import ANGULAR, read_fs_views, read_mosaic, read_views

__all__ = ["CENTER", "IMAGE_EXTS", "InputError", "Item", "LAYOUTS", "Spec", "detect_layout", "find_inputs",
           "read_input"]

IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
LAYOUTS = ("urbanlf", "hci", "rowcol")
LAYOUT_NAMES = {"urbanlf": "u_v.png, u, v in 1..9", "hci": "input_Cam000.png .. input_Cam080.png",
                "rowcol": "<row>_<col>.png, 0- or 1-based"}
_ROWCOL = re.compile(r"^(\d+)_(\d+)$")
_URBANLF = re.compile(r"^([1-9])_([1-9])\.png$")
_HCI = re.compile(r"^input_Cam(\d{3})\.png$")
_DUTLF_PART = re.compile(r"^(train|test)_(images|masks|depth|array|focals)$", re.IGNORECASE)
CENTER = (ANGULAR[0] // 2, ANGULAR[1] // 2)


class InputError(ValueError):
    """An input or checkpoint that cannot be used; the message names the file and what was expected."""


@dataclass
class Spec:
    """What the checkpoint's model takes: its task, representation, views and input size."""

    task: str  # "seg" or "sod"
    representation: str  # "sai" or "fs"
    num_classes: int
    coords: list[tuple[int, int]] | None  # SAI: 0-based (u, v) on the 9x9 grid, center first
    slices: list[int] | None  # FS: focal slices after the all-in-focus image
    size: tuple[int, int] | None  # SOD: the training size the views are resized to; seg: native

    @property
    def num_views(self) -> int:
        return len(self.coords) if self.coords is not None else 1 + len(self.slices)


# ----------------------------------------------------------------------------- finding light fields


@dataclass
class Item:
    """One light field to predict on: ``kind`` is a SAI layout name, ``"mosaic"`` or ``"focal"``."""

    path: Path
    kind: str
    rel: Path  # output path relative to --out, without suffix


def _grid_files(folder: Path, layout: str) -> dict[tuple[int, int], Path]:
    """The folder's views in ``layout`` as 0-based ``(row, col)`` -> file (empty if none match)."""
    files = [p for p in folder.iterdir() if p.is_file()]
    grid: dict[tuple[int, int], Path] = {}
    if layout == "hci":
        for p in files:
            if (m := _HCI.match(p.name)) and int(m.group(1)) < ANGULAR[0] * ANGULAR[1]:
                grid[divmod(int(m.group(1)), ANGULAR[1])] = p
        return grid
    if layout == "urbanlf":
        for p in files:
            if m := _URBANLF.match(p.name):
                grid[(int(m.group(1)) - 1, int(m.group(2)) - 1)] = p
        return grid
    found: dict[tuple[int, int], list[Path]] = {}
    for p in files:
        if p.suffix.lower() in IMAGE_EXTS and (m := _ROWCOL.match(p.stem)):
            found.setdefault((int(m.group(1)), int(m.group(2))), []).append(p)
    if not found:
        return {}
    dup = next((ps for ps in found.values() if len(ps) > 1), None)
    if dup:
        raise InputError(f"{folder}: {', '.join(p.name for p in dup)} are the same view; keep one")
    base = min(min(r for r, _ in found), min(c for _, c in found))
    if base not in (0, 1):
        raise InputError(
            f"{folder}: row_col view indices start at {base}, expected 0 (0-based) or 1 (1-based); "
            f"found {', '.join(sorted(p[0].name for p in found.values())[:4])}, ..."
        )
    return {(r - base, c - base): ps[0] for (r, c), ps in found.items()}


def detect_layout(folder: Path, forced: str = "auto") -> tuple[str, dict[tuple[int, int], Path]] | None:
    """The SAI layout of a sample folder and its views, or ``None`` when the folder is not one."""
    for layout in LAYOUTS if forced == "auto" else (forced,):
        grid = _grid_files(folder, layout)
        # auto: UrbanLF's names only when every row_col file is one (else the generic 0/1-based layout)
        if layout == "urbanlf" and forced == "auto" and len(_grid_files(folder, "rowcol")) != len(grid):
            continue
        if grid:
            return layout, grid
    return None


def _sample_layout(folder: Path, layout: str) -> str | None:
    """The folder's SAI layout if it is a sample folder; an error if it is one in another than the forced layout."""
    found = detect_layout(folder, layout)
    if found:
        return found[0]
    if layout != "auto" and (other := detect_layout(folder)):
        raise InputError(
            f"{folder}: views named in the {other[0]} layout, not as --layout {layout} expects "
            f"({LAYOUT_NAMES[layout]}); drop --layout to detect it"
        )
    return None


def _skip_dutlf_part(folder: Path, representation: str) -> bool:
    m = _DUTLF_PART.match(folder.name)
    if not m:
        return False
    return m.group(2).lower() != ("focals" if representation == "fs" else "array")


def find_inputs(path: Path, spec: Spec, layout: str = "auto") -> list[Item]:
    """The light fields at ``path``: the file or sample folder itself, or those in a folder of many.

    Raises:
        InputError: nothing usable there.
    """
    if not path.exists():
        raise InputError(f"{path}: no such file or folder, expected a light field or a folder of them")
    if path.is_file():
        return [Item(path, _file_kind(path), Path(path.stem))]
    if _sample_layout(path, layout):
        return [Item(path, "sai", Path(path.name))]
    items: list[Item] = []
    _collect(path, Path(), spec, layout, items)
    if not items:
        raise InputError(
            f"{path}: no light field found, expected a folder of views (u_v.png, input_CamNNN.png or "
            "row_col images), 9x9 mosaic images or focal-stack .mat files"
        )
    return items


def _collect(folder: Path, rel: Path, spec: Spec, layout: str, items: list[Item]) -> None:
    for child in sorted(folder.iterdir(), key=lambda p: _natural(p.name)):
        if child.name.startswith("."):
            continue
        if child.is_dir():
            if _skip_dutlf_part(child, spec.representation):
                continue
            if _sample_layout(child, layout):
                items.append(Item(child, "sai", rel / child.name))
            else:
                _collect(child, rel / child.name, spec, layout, items)
        elif child.suffix.lower() == ".mat" or child.suffix.lower() in IMAGE_EXTS:
            if child.suffix.lower() in IMAGE_EXTS and spec.representation == "fs":
                continue  # all-in-focus images beside .mat files are read with them
            items.append(Item(child, _file_kind(child), rel / child.stem))


def _natural(name: str) -> list:
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", name)]


def _file_kind(path: Path) -> str:
    suffix = path.suffix.lower()
    if suffix == ".mat":
        return "focal"
    if suffix in IMAGE_EXTS:
        return "mosaic"
    raise InputError(
        f"{path}: unsupported file type {suffix or '(none)'}, expected a 9x9 mosaic image "
        f"({'/'.join(IMAGE_EXTS)}), a focal-stack .mat or a folder of views"
    )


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
    raise InputError(
        f"{mat}: no all-in-focus image, which the checkpoint's focal-stack input starts with; expected "
        + " or ".join(str(p) for p in candidates)
    )


def read_input(item: Item, spec: Spec, layout: str = "auto") -> Tensor:
    """The views the checkpoint takes, ``(S, 3, H, W)`` uint8 at the input's native size."""
    if item.kind == "focal":
        if spec.representation != "fs":
            raise InputError(
                f"{item.path}: a focal stack, but the checkpoint takes sub-aperture views (representation "
                "'sai'); give a folder of views or a 9x9 mosaic"
            )
        return read_fs_views(_all_in_focus(item.path), item.path, spec.slices)
    if spec.representation == "fs":
        raise InputError(
            f"{item.path}: sub-aperture views, but the checkpoint takes focal stacks (representation 'fs'); "
            "give a focal-stack .mat (key 'img', H x W x 36) with its all-in-focus image"
        )
    if item.kind == "mosaic":
        return read_mosaic(item.path, spec.coords)
    found = detect_layout(item.path, layout)
    if found is None:
        raise InputError(f"{item.path}: no views named as the {layout} layout expects")
    name, grid = found
    rows = 1 + max(r for r, _ in grid)
    cols = 1 + max(c for _, c in grid)
    if name == "rowcol" and (rows % 2 == 0 or cols % 2 == 0):
        raise InputError(
            f"{item.path}: a {rows}x{cols} grid of row_col views has no center view; expected an odd number "
            "of rows and columns"
        )
    center = (rows // 2, cols // 2) if name == "rowcol" else CENTER
    paths = []
    for u, v in spec.coords:
        key = (center[0] + u - CENTER[0], center[1] + v - CENTER[1])
        if key not in grid:
            raise InputError(
                f"{item.path}: no view {_view_name(name, key, grid)} ({name} layout), which the checkpoint's "
                f"view set needs (view ({u}, {v}) of 9x9, center {center})"
            )
        paths.append(grid[key])
    return read_views(paths)


def _view_name(layout: str, key: tuple[int, int], grid: dict[tuple[int, int], Path]) -> str:
    if layout == "hci":
        return f"input_Cam{key[0] * ANGULAR[1] + key[1]:03d}.png"
    if layout == "urbanlf":
        return f"{key[0] + 1}_{key[1] + 1}.png"
    return f"(row {key[0]}, column {key[1]}, counted from the first present)"
