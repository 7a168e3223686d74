"""A light field's angular grid, whatever it was read from, and the views a checkpoint takes from it.

The checkpoint's views are taken by their offset from the center: view ``(u, v)`` of its 9x9 view set
is the view ``(u - 4, v - 4)`` away from the grid's center, so a 5x5, 13x13 or 17x17 grid (or a 3x3
crop for ``cross5``) serves as long as it holds those views. An odd grid's center is its middle view;
an even grid has none and needs ``--center U V`` (0-based row and column in the grid as found).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import Tensor

from .spec import InputError

__all__ = ["Grid", "grid_center", "take_views"]


@dataclass
class Grid:
    """The views of one light field: ``views[(row, col)]`` reads view ``(row, col)`` (0-based) as
    ``(3, H, W)`` float32 in [0, 1]; ``shape`` is the grid ``(U, V)``; ``what`` says what was found
    (for errors) and ``name_of`` names a view (a file name where views are files)."""

    path: Path
    shape: tuple[int, int]
    views: dict[tuple[int, int], Callable[[], Tensor]]
    what: str
    name_of: Callable[[tuple[int, int]], str] = lambda key: f"(row {key[0]}, column {key[1]})"


def grid_center(grid: Grid, center: tuple[int, int] | None = None) -> tuple[int, int]:
    """The center view of ``grid``: ``center`` (``--center``) if given, else the middle of an odd grid.

    Raises:
        InputError: an even grid without ``center``, or a ``center`` outside the grid.
    """
    rows, cols = grid.shape
    if center is not None:
        if not (0 <= center[0] < rows and 0 <= center[1] < cols):
            raise InputError(f"{grid.path}: --center {center[0]} {center[1]} is outside the {rows}x{cols} grid "
                             f"({grid.what}); expected 0-based row < {rows}, column < {cols}")
        return tuple(center)
    if rows % 2 == 0 or cols % 2 == 0:
        hint = f"{rows // 2} {cols // 2}"
        raise InputError(f"{grid.path}: a {rows}x{cols} grid ({grid.what}) has no middle view; name the center with "
                         f"--center U V (0-based row and column in this grid, e.g. --center {hint})")
    return rows // 2, cols // 2


def take_views(grid: Grid, offsets: Sequence[tuple[int, int]], center: tuple[int, int] | None = None) -> Tensor:
    """The views at ``offsets`` from the grid's center as ``(S, 3, H, W)`` float32.

    Raises:
        InputError: a view the offsets need is not in the grid (named, with the grid found), or views of
            different sizes.
    """
    cu, cv = grid_center(grid, center)
    out: list[Tensor] = []
    for du, dv in offsets:
        key = (cu + du, cv + dv)
        if key not in grid.views:
            present = f", {len(grid.views)} of {grid.shape[0] * grid.shape[1]} present" if (
                len(grid.views) < grid.shape[0] * grid.shape[1]) else ""
            raise InputError(f"{grid.path}: no view {grid.name_of(key)}, which the checkpoint needs at offset "
                             f"({du:+d}, {dv:+d}) from the center (row {cu}, column {cv}); found {grid.what}{present}")
        view = grid.views[key]()
        if out and view.shape != out[0].shape:
            raise InputError(f"{grid.path}: view {grid.name_of(key)} is {view.shape[1]}x{view.shape[2]}, the center "
                             f"view is {out[0].shape[1]}x{out[0].shape[2]}")
        out.append(view)
    return torch.stack(out)
