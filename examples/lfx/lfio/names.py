"""View folders found by their file names: a fixed prefix and suffix around one or two integer fields
that vary, any zero padding, any base.

A name is split into text and number fields (``out_00_03_-381.909_1103.376_.png``: ``out_``, ``00``,
``_``, ``03``, ``_``, ``-381.909``, ...; signed decimals are one field). Image files with the same text
between their fields form a group. In a group, an integer field is *constant* (one value), *unique* (a
value per file) or *repeating*. A group reads as

- a **row/column grid** when exactly two integer fields repeat: (row, column) in the order they appear,
  each counted from its smallest value (``09_08.png`` of a 3x3 crop of a 17x17 grid is row 1, column 0);
  other fields must be constant or unique (Stanford gantry's camera positions);
- a **flat row-major index** when no field repeats and one unique field covers most of its range:
  over a square grid of 3x3 or more (``input_Cam000`` .. ``input_Cam080``: 9x9, views may be missing), or
  over the grid ``--grid U V`` states.

Every reading is written as a pattern (``view_{u}_{v}.png``, ``input_Cam{i}.png``, ``out_{u}_{v}_*_*_.png``)
that ``--names`` takes to pick it; two readings in one folder are an error listing both.
"""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from .images import IMAGE_EXTS
from .spec import InputError, ReadOptions

__all__ = ["DUTLF_PART", "LAYOUTS", "Reading", "detect_views", "read_names"]

#: ``--layout`` names and the patterns they stand for.
LAYOUTS = {"urbanlf": "{u}_{v}.png", "hci": "input_Cam{i}.png", "rowcol": "{u}_{v}.*"}
_FIELD = re.compile(r"(-?\d+\.\d+|\d+)")
#: DUTLF-V2's per-split folders: never view folders (their files are separate light fields).
DUTLF_PART = re.compile(r"^(train|test)_(images|masks|depth|array|focals)$", re.IGNORECASE)


@dataclass
class Reading:
    """A folder's views: 0-based ``(row, column)`` -> file, on a grid of ``shape``, named by ``pattern``."""

    pattern: str
    files: dict[tuple[int, int], Path]
    shape: tuple[int, int]
    base: tuple[int, ...]  # the smallest index of each field ({u}, {v}) or ({i},)
    widths: tuple[int | None, ...]  # the zero padding of each field, None if it varies

    def describe(self) -> str:
        first, last = (self.files[k].name for k in (min(self.files), max(self.files)))
        return f"{self.shape[0]}x{self.shape[1]} views {self.pattern} ({first} .. {last})"

    def name_of(self, key: tuple[int, int]) -> str:
        """The file name view ``key`` would have (or its row and column where the names have other fields)."""
        if "*" in self.pattern or None in self.widths:
            return f"(row {key[0]}, column {key[1]})"
        if "{i}" in self.pattern:
            values = {"i": self.base[0] + key[0] * self.shape[1] + key[1]}
        else:
            values = {"u": self.base[0] + key[0], "v": self.base[1] + key[1]}
        name = self.pattern
        for (k, value), width in zip(values.items(), self.widths):
            name = name.replace(f"{{{k}}}", f"{value:0{width}d}")
        return name


def _images(folder: Path) -> list[Path]:
    return sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_EXTS
                  and not p.name.startswith("."))


def _width(texts: Sequence[str]) -> int | None:
    widths = {len(t) for t in texts}
    return widths.pop() if len(widths) == 1 else None


def _grid_reading(pattern: str, files: list[Path], fields: list[list[str]], grid: tuple[int, int] | None,
                  folder: Path) -> Reading | None:
    """The reading of ``files`` whose index fields are ``fields`` (one per file: [u, v] or [i])."""
    values = [[int(t) for t in f] for f in fields]
    base = tuple(min(col) for col in zip(*values))
    widths = tuple(_width(col) for col in zip(*fields))
    if len(base) == 2:
        keys = [(a - base[0], b - base[1]) for a, b in values]
        shape = (1 + max(k[0] for k in keys), 1 + max(k[1] for k in keys))
    else:
        flat = [i - base[0] for (i,) in values]
        if grid is None:  # the indices span a square of 3x3 or more (views may be missing)
            side = math.isqrt(max(flat) + 1)
            if side * side != max(flat) + 1 or side < 3:
                return None
            grid = (side, side)
        if max(flat) >= grid[0] * grid[1]:
            raise InputError(f"{folder}: index {base[0] + max(flat)} in {pattern} is beyond --grid {grid[0]} "
                             f"{grid[1]} ({grid[0] * grid[1]} views counted from {base[0]})")
        keys = [divmod(i, grid[1]) for i in flat]
        shape = tuple(grid)
    found: dict[tuple[int, int], Path] = {}
    for key, path in zip(keys, files):
        if key in found:
            raise InputError(f"{folder}: {found[key].name} and {path.name} are the same view "
                             f"(row {key[0]}, column {key[1]}) in {pattern}; keep one")
        found[key] = path
    return Reading(pattern, found, shape, base, widths)


def _group_readings(texts: tuple[str, ...], files: list[Path], fields: list[list[str]],
                    grid: tuple[int, int] | None, folder: Path) -> list[Reading]:
    """The readings of one group of names (same text between the fields)."""
    n = len(files)
    kinds = []
    for col in zip(*fields):
        decimal = any("." in t for t in col)
        distinct = len({float(t) if decimal else int(t) for t in col})
        kinds.append("decimal" if decimal else "constant" if distinct == 1 else "unique" if distinct == n
                     else "repeating")
    repeating = [j for j, k in enumerate(kinds) if k == "repeating"]
    if len(repeating) == 2:
        index_sets = [(repeating, ("u", "v"))]
    elif not repeating:
        index_sets = [([j], ("i",)) for j, k in enumerate(kinds) if k == "unique" and _dense(_col(fields, j))]
    else:  # one repeating field, or three and more (e.g. scene, row, column): no grid we can tell
        example = _pattern(texts, dict(zip(repeating[-2:], ("u", "v"))))
        raise InputError(f"{folder}: {n} images named like {files[0].name} have {len(repeating)} number fields that "
                         "repeat, where a view folder has two (row, column) or one flat index; name them with "
                         f"--names (e.g. --names '{example}', * for any other field) or use --layout files")
    readings = []
    for index, names in index_sets:
        pattern = _pattern(texts, dict(zip(index, names)))
        reading = _grid_reading(pattern, files, [[f[j] for j in index] for f in fields], grid, folder)
        if reading is not None:
            readings.append(reading)
    return readings


def _pattern(texts: tuple[str, ...], marks: dict[int, str]) -> str:
    """The ``--names`` pattern of a group: field ``j`` as ``{marks[j]}``, the other fields as ``*``."""
    return texts[0] + "".join((f"{{{marks[j]}}}" if j in marks else "*") + text for j, text in enumerate(texts[1:]))


def _col(fields: list[list[str]], j: int) -> list[str]:
    return [f[j] for f in fields]


def _dense(col: list[str]) -> bool:
    """Distinct integers covering more than half of the range from the smallest to the largest (a flat
    index with a few views missing, not a photo counter)."""
    values = {int(t) for t in col}
    return len(values) == len(col) and 2 * len(col) > max(values) - min(values) + 1


def detect_views(folder: Path, options: ReadOptions = ReadOptions()) -> Reading | None:
    """The folder's views as its names (or ``--names`` / ``--layout``) give them; ``None`` if it holds none.

    Raises:
        InputError: names with two readings (the message lists both and the flag that picks one); a
            one-field series that needs ``--grid``; images none of which a forced pattern matches.
    """
    if options.layout == "files" or DUTLF_PART.match(folder.name):
        return None
    pattern = options.names or LAYOUTS.get(options.layout)
    if pattern is not None:  # a folder without images (of folders, say) is no view folder; one with others is an error
        return read_names(folder, pattern, options.grid) if _images(folder) else None
    groups: dict[tuple[str, ...], list[tuple[Path, list[str]]]] = {}
    for path in _images(folder):
        parts = _FIELD.split(path.name)
        if len(parts) > 1:
            groups.setdefault(tuple(parts[0::2]), []).append((path, parts[1::2]))
    readings = []
    for texts, members in groups.items():
        if len(members) < 2:
            continue
        files, fields = [m[0] for m in members], [m[1] for m in members]
        found = _group_readings(texts, files, fields, options.grid, folder)
        if not found and options.grid is None:
            _check_series(folder, files, fields)
        readings += found
    if len(readings) > 1:
        listed = "; ".join(r.describe() for r in readings)
        raise InputError(f"{folder}: the file names admit {len(readings)} readings: {listed}; pick one with "
                         f"--names, e.g. --names '{readings[0].pattern}' (or --layout files: each image a "
                         "light field of its own)")
    return readings[0] if readings else None


def _check_series(folder: Path, files: list[Path], fields: list[list[str]]) -> None:
    """A densely numbered series of images that does not span a square: views of a grid the
    names do not give, or separate light fields; ask rather than guess."""
    n = len(files)
    for j in range(len(fields[0])):
        col = _col(fields, j)
        if n >= 4 and not any("." in t for t in col) and _dense(col):
            raise InputError(
                f"{folder}: {n} numbered images ({files[0].name} .. {files[-1].name}) do not span a square grid "
                f"of 3x3 or more views: give the grid with --grid U V, or --layout files to read each image as "
                "a light field of its own (mosaic or lenslet image)")


def _compile(pattern: str) -> tuple[re.Pattern, list[str]]:
    keys, out = [], []
    for token in re.split(r"(\{[uvi]\}|\*)", pattern):
        if token in ("{u}", "{v}", "{i}"):
            keys.append(token[1])
            out.append(r"(\d+)")
        elif token == "*":
            out.append(r".*?")
        else:
            out.append(re.escape(token))
    if sorted(keys) not in (["u", "v"], ["i"]):
        raise InputError(f"--names {pattern!r}: expected {{u}} and {{v}} (row, column) or {{i}} (flat index), "
                         "each once, e.g. --names 'view_{u}_{v}.png' or --names 'Cam_{i}.png'")
    return re.compile("".join(out) + "$", re.IGNORECASE), keys


def read_names(folder: Path, pattern: str, grid: tuple[int, int] | None = None) -> Reading:
    """The views of ``folder`` named by ``pattern`` (``{u}``/``{v}``: row, column; ``{i}``: flat index).

    Raises:
        InputError: no file matches, or the matches do not form a grid.
    """
    regex, keys = _compile(pattern)
    files, fields = [], []
    for path in _images(folder):
        if m := regex.match(path.name):
            files.append(path)
            groups = dict(zip(keys, m.groups()))
            fields.append([groups[k] for k in ("i",)] if keys == ["i"] else [groups["u"], groups["v"]])
    if not files:
        some = ", ".join(p.name for p in _images(folder)[:3]) or "no image files"
        raise InputError(f"{folder}: no file named as {pattern} (found {some}); drop --layout/--names to detect "
                         "the names")
    reading = _grid_reading(pattern, files, fields, grid, folder)
    if reading is None:
        raise InputError(f"{folder}: {len(files)} files named as {pattern} are not a square grid of views; give "
                         "the grid with --grid U V")
    return reading
