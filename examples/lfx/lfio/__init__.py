"""Light fields as their makers store them, read for a trained model (``examples/predict_lfx.py``).

One module per concept: :mod:`.names` (view folders found by their file names), :mod:`.grids` (the
angular grid and the views taken by offset from its center), :mod:`.arrays` (``.h5``/``.hdf5``,
``.mat`` v5 and v7.3, ``.npy``/``.npz``), :mod:`.images` (8/16-bit images, mosaics, lenslet images),
:mod:`.find` (what ``--input`` holds, and reading one input) and :mod:`.spec` (what the checkpoint
takes, the reading flags, the error).

Geometry (``fopasm.lightfield``'s conventions): views are indexed ``(u, v)`` = (row, column), row 0 at
the top of the aperture and column 0 at its left, as UrbanLF's ``u_v.png`` (1-based), DUTLF-V2's
mosaic tiles, HCI's row-major ``input_CamNNN.png`` and the ``(U, V, ...)`` arrays of LF codes index
them; every reader here keeps that order (nothing is flipped). fopasm's disparity ``d`` is the shift
per view step, a point at ``(y, x)`` in the center view being at ``(y + d (u - u_c), x + d (v - v_c))``
in view ``(u, v)``; HCI's published disparity counts nearer points positive and is its negative
(``refocus`` at ``alpha = -d_HCI`` focuses a point of HCI disparity ``d_HCI``).
"""

from .arrays import ARRAY_EXTS, KEYS, ArrayLightField, detect_axes, open_array
from .find import Item, find_inputs, read_input
from .grids import Grid, grid_center, take_views
from .images import IMAGE_EXTS, lenslet_views, mosaic_views, read_image
from .names import LAYOUTS, Reading, detect_views, read_names
from .spec import InputError, ReadOptions, Spec, first_line

__all__ = [
    "ARRAY_EXTS",
    "IMAGE_EXTS",
    "KEYS",
    "LAYOUTS",
    "ArrayLightField",
    "Grid",
    "InputError",
    "Item",
    "ReadOptions",
    "Reading",
    "Spec",
    "detect_axes",
    "detect_views",
    "find_inputs",
    "first_line",
    "grid_center",
    "lenslet_views",
    "mosaic_views",
    "open_array",
    "read_image",
    "read_input",
    "read_names",
    "take_views",
]
