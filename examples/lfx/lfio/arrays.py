"""Light fields stored as one array: HDF5 (``.h5``/``.hdf5``), MATLAB ``.mat`` (v5 through scipy, v7.3
through h5py), ``.npy`` and ``.npz``.

The array is found under ``LF``, ``lf``, ``data`` or ``light_field`` (or ``--key NAME``; the only array
of a file with one). Its axis order is detected among ``(U, V, H, W, C)`` (the HCI release, LF
super-resolution and depth codes, the Light Field Toolbox's ``LF``), ``(U, V, C, H, W)`` (PyTorch
codes) and ``(H, W, U, V, C)``, each also without ``C`` (grayscale): the angular axes are the pair of
equal sizes of at most 32, smaller than the spatial ones; ``--axes uvhwc`` (any order of the letters
``u v h w c``, ``c`` optional) states it. MATLAB v7.3 files are HDF5 holding the array with its axes
reversed (column-major); they are read back in MATLAB's order. Values: uint8 ``/255``, uint16
``/65535``, float in [0, 1] as they are or in 0-255 ``/255`` (told by the center view's largest
value). A 4th channel is dropped (the Light Field Toolbox's weight channel), one channel replicated to RGB. Views are read one at a time from HDF5
files, so a large light field is never loaded whole.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from .spec import InputError, first_line

__all__ = ["ARRAY_EXTS", "KEYS", "ArrayLightField", "detect_axes", "open_array"]

ARRAY_EXTS = (".h5", ".hdf5", ".mat", ".npy", ".npz")
KEYS = ("LF", "lf", "data", "light_field")
_MAX_ANGULAR = 32
_AXES_3 = ("uvhwc", "uvchw", "hwuvc")  # the detected orders; without "c" for grayscale


def detect_axes(shape: tuple[int, ...], path: Path) -> str:
    """The axis order of an array of ``shape`` among the detected ones.

    Raises:
        InputError: no order fits, or several do (the message names ``--axes``).
    """
    orders = _AXES_3 if len(shape) == 5 else tuple(a.replace("c", "") for a in _AXES_3[::2]) if len(shape) == 4 else ()
    fits = []
    for axes in orders:
        size = dict(zip(axes, shape))
        if size["u"] != size["v"] or not 1 < size["u"] <= _MAX_ANGULAR or min(size["h"], size["w"]) <= size["u"]:
            continue
        if "c" in size and size["c"] not in (1, 3, 4):
            continue
        fits.append(axes)
    if len(fits) == 1:
        return fits[0]
    what = f"both {fits[0]} and {fits[1]}" if fits else "none of uvhwc, uvchw, hwuvc (or uvhw, hwuv)"
    raise InputError(f"{path}: an array of shape {tuple(shape)} fits {what}; state its axis order with --axes "
                     "(letters u v h w c, e.g. --axes uvhwc)")


def _check_axes(axes: str, ndim: int, path: Path) -> str:
    if sorted(axes) not in (sorted("uvhwc"), sorted("uvhw")) or len(axes) != ndim:
        raise InputError(f"{path}: --axes {axes} does not fit an array of {ndim} dimensions; expected the letters "
                         "u v h w (and c) once each, as many as the array's dimensions")
    return axes


class ArrayLightField:
    """One light field in an array (numpy or an open HDF5 dataset), views read on demand.

    ``axes`` name the dimensions of the stored array (already reversed for MATLAB v7.3), ``shape`` is
    the angular grid ``(U, V)``.
    """

    def __init__(self, array: Any, axes: str, path: Path, reversed_axes: bool = False) -> None:
        self.array, self.path, self.reversed = array, path, reversed_axes
        self.divisor: float | None = None  # floats: 1 or 255, told by the first view read (the center)
        self.axes = axes
        self.stored = axes[::-1] if reversed_axes else axes
        size = dict(zip(axes, array.shape[::-1] if reversed_axes else array.shape))
        self.shape = (size["u"], size["v"])
        self.channels = size.get("c", 1)
        if self.channels not in (1, 3, 4):
            raise InputError(f"{path}: {self.channels} channels (axes {axes}), expected 1, 3 or 4 (RGB + weight)")
        kind = np.dtype(array.dtype)
        if kind not in (np.uint8, np.uint16) and kind.kind != "f":
            raise InputError(f"{path}: values of type {kind}, expected uint8, uint16 or float")

    def view(self, u: int, v: int) -> Tensor:
        """View ``(u, v)`` as ``(3, H, W)`` float32 in [0, 1]."""
        index = tuple(u if a == "u" else v if a == "v" else slice(None) for a in self.stored)
        x = np.asarray(self.array[index])
        rest = [a for a in self.stored if a not in "uv"]
        x = np.transpose(x, [rest.index(a) for a in ("c", "h", "w") if a in rest])
        if "c" not in rest:
            x = x[None]
        x = x[:3] if x.shape[0] >= 3 else np.repeat(x[:1], 3, axis=0)
        return torch.from_numpy(np.ascontiguousarray(self._scale(x)))

    def _scale(self, x: np.ndarray) -> np.ndarray:
        if x.dtype == np.uint8:
            return x.astype(np.float32) / 255
        if x.dtype == np.uint16:
            return x.astype(np.float32) / 65535
        x = x.astype(np.float32)
        if not np.isfinite(x).all():
            raise InputError(f"{self.path}: the light field holds NaN or inf values")
        top = float(x.max()) if x.size else 0.0
        if top > 255 * (1 + 1e-6):
            raise InputError(f"{self.path}: float values up to {top:g}, expected [0, 1] or 0-255")
        if self.divisor is None:
            self.divisor = 255.0 if top > 1 + 1e-6 else 1.0
        return np.clip(x / self.divisor, 0, 1)


def _pick(names: list[str], key: str | None, path: Path) -> str:
    if key is not None:
        if key not in names:
            raise InputError(f"{path}: no array '{key}' (--key), found {names}")
        return key
    for k in KEYS:  # at the root or in a group
        found = [n for n in names if n == k or n.endswith(f"/{k}")]
        if len(found) == 1:
            return found[0]
    if len(names) == 1:
        return names[0]
    raise InputError(f"{path}: no array named {', '.join(KEYS)} among {names}; name it with --key NAME")


def _h5_arrays(group: Any, prefix: str = "") -> list[str]:
    import h5py

    names = []
    for name, item in group.items():
        if isinstance(item, h5py.Dataset) and item.ndim >= 4:
            names.append(prefix + name)
        elif isinstance(item, h5py.Group) and not name.startswith("#"):
            names += _h5_arrays(item, f"{prefix}{name}/")
    return names


def _load(path: Path, key: str | None) -> tuple[Any, Any, bool]:
    """The array (numpy, or an HDF5 dataset), the open HDF5 file or None, and whether its axes are reversed."""
    suffix = path.suffix.lower()
    if suffix == ".npy":
        return np.load(path, mmap_mode="r", allow_pickle=False), None, False
    if suffix == ".npz":
        with np.load(path, allow_pickle=False) as z:
            return z[_pick([k for k in z.files if z[k].ndim >= 4], key, path)], None, False
    if suffix == ".mat" and not _is_hdf5(path):
        import scipy.io

        mat = scipy.io.loadmat(path)
        return mat[_pick([k for k, v in mat.items() if not k.startswith("__") and np.ndim(v) >= 4], key, path)], None, False
    import h5py

    handle = h5py.File(path, "r")
    try:
        return handle[_pick(_h5_arrays(handle), key, path)], handle, suffix == ".mat"  # MATLAB v7.3: column-major
    except BaseException:
        handle.close()
        raise


def open_array(path: Path, key: str | None = None, axes: str | None = None) -> tuple[ArrayLightField, Any]:
    """The light field in an array file and a handle to close when done (or None).

    Raises:
        InputError: unreadable; no array under the known names or ``key``; an unknown axis order.
    """
    try:
        array, handle, reversed_axes = _load(path, key)
    except InputError:
        raise
    except ImportError as err:
        raise InputError(f"{path}: reading {path.suffix} files needs {err.name} (pip install 'fopasm[examples]')") from None
    except Exception as err:  # numpy, scipy and h5py raise many types; all mean "not a readable array file"
        raise InputError(f"{path}: unreadable {path.suffix} file ({first_line(err)})") from None
    try:
        shape = tuple(array.shape[::-1] if reversed_axes else array.shape)
        order = _check_axes(axes, len(shape), path) if axes else detect_axes(shape, path)
        return ArrayLightField(array, order, path, reversed_axes), handle
    except BaseException:
        if handle is not None:
            handle.close()
        raise


def _is_hdf5(path: Path) -> bool:
    """MATLAB v7.3 files are HDF5: a 512-byte user block, then the HDF5 signature."""
    with open(path, "rb") as f:
        head = f.read(520)
    return head[512:520] == b"\x89HDF\r\n\x1a\n" or head[:8] == b"\x89HDF\r\n\x1a\n"
