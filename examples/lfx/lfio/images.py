"""Image files read at their stored precision, and the light fields one image holds.

8-bit images are read with Pillow; 16-bit PNGs with pypng and 16-bit TIFFs with tifffile (Pillow
reads 16-bit colour images as 8 bits). Values are scaled to [0, 1] by the stored bit depth (``/255``
or ``/65535``); grayscale is replicated to RGB and an alpha channel dropped. One image holds a whole
light field as a **mosaic** (DUTLF-V2's ``*_array``: view ``(u, v)`` is the tile at row ``u``, column
``v``) or as a **lenslet / macro-pixel** image (each N x N pixel block holds the N x N views of one
point: view ``(u, v)`` is ``pixels[u::N, v::N]``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from PIL import Image
from torch import Tensor

from .spec import InputError, first_line

__all__ = ["IMAGE_EXTS", "lenslet_views", "mosaic_views", "read_image"]

IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _png_bit_depth(path: Path) -> int | None:
    """The bit depth in a PNG's IHDR chunk (bytes 24), or None for another format."""
    with open(path, "rb") as f:
        head = f.read(26)
    return head[24] if head[:8] == _PNG_SIGNATURE and len(head) == 26 else None


def _read_png16(path: Path) -> np.ndarray:
    import png  # pypng: Pillow reads 16-bit colour PNGs as 8 bits

    width, height, rows, info = png.Reader(filename=str(path)).read()
    planes = info["planes"]
    return np.vstack([np.asarray(r, dtype=np.uint16) for r in rows]).reshape(height, width, planes)


def _read_tiff(path: Path) -> np.ndarray:
    import tifffile

    return tifffile.imread(path)


def _to_unit(arr: np.ndarray, path: Path) -> np.ndarray:
    if arr.dtype == np.uint8:
        return arr.astype(np.float32) / 255
    if arr.dtype == np.uint16:
        return arr.astype(np.float32) / 65535
    if arr.dtype == bool:
        return arr.astype(np.float32)
    raise InputError(f"{path}: pixels of type {arr.dtype}, expected 8- or 16-bit unsigned integers")


def _rgb(arr: np.ndarray, path: Path) -> np.ndarray:
    """``(H, W)`` or ``(H, W, C)`` as ``(H, W, 3)``: gray replicated, alpha dropped."""
    if arr.ndim == 2:
        arr = arr[..., None]
    if arr.ndim != 3 or arr.shape[2] not in (1, 2, 3, 4):
        raise InputError(f"{path}: image of shape {arr.shape}, expected H x W with 1 to 4 channels")
    if arr.shape[2] in (1, 2):  # gray (+ alpha)
        return np.repeat(arr[..., :1], 3, axis=2)
    return arr[..., :3]


def read_image(path: str | Path) -> Tensor:
    """An image file as ``(3, H, W)`` float32 RGB in [0, 1], scaled by its stored bit depth.

    Raises:
        InputError: no such file, unreadable, or of a pixel type other than 8/16-bit.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: missing, expected an image file")
    try:
        if path.suffix.lower() in (".tif", ".tiff"):
            arr = _read_tiff(path)
        elif _png_bit_depth(path) == 16:
            arr = _read_png16(path)
        else:
            with Image.open(path) as im:
                im.load()
                if im.mode in ("I;16", "I;16B", "I;16L"):
                    arr = np.asarray(im).astype(np.uint16)
                else:
                    arr = np.asarray(im.convert("RGBA" if "A" in im.mode else "RGB"))
    except InputError:
        raise
    except ImportError as err:
        raise InputError(f"{path}: reading 16-bit images needs {err.name} (pip install 'fopasm[examples]')") from None
    except Exception as err:  # each decoder has its own error types; all mean "not a readable image"
        raise InputError(f"{path}: unreadable image ({first_line(err)})") from None
    return torch.from_numpy(np.ascontiguousarray(_rgb(_to_unit(arr, path), path))).permute(2, 0, 1)


def mosaic_views(image: Tensor, grid: tuple[int, int], path: Path) -> dict[tuple[int, int], Tensor]:
    """The ``grid`` tiles of a view mosaic ``(3, H, W)`` as ``(u, v) -> (3, H / U, W / V)``."""
    _, h, w = image.shape
    if h % grid[0] or w % grid[1]:
        raise InputError(f"{path}: mosaic is {h}x{w}, not divisible into {grid[0]}x{grid[1]} views "
                         "(--grid U V for another grid, --lenslet N for a lenslet image)")
    th, tw = h // grid[0], w // grid[1]
    return {(u, v): image[:, u * th:(u + 1) * th, v * tw:(v + 1) * tw] for u in range(grid[0]) for v in range(grid[1])}


def lenslet_views(image: Tensor, n: int, path: Path) -> dict[tuple[int, int], Tensor]:
    """The ``n x n`` views of a lenslet image ``(3, H, W)``: view ``(u, v)`` is ``image[:, u::n, v::n]``,
    cropped to whole macro-pixels (``H // n`` x ``W // n``)."""
    _, h, w = image.shape
    if h < n or w < n:
        raise InputError(f"{path}: image is {h}x{w}, smaller than one {n}x{n} macro-pixel (--lenslet {n})")
    image = image[:, : h - h % n, : w - w % n]
    return {(u, v): image[:, u::n, v::n] for u in range(n) for v in range(n)}
