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

Geometry (``fopasm.lightfield``'s conventions): ``u`` is the row of the view on the aperture (from the
top), ``v`` its column (from the left), 0-based: UrbanLF's ``u_v.png`` is view ``(u - 1, v - 1)``, the
DUTLF-V2 mosaic's tile at row ``u``, column ``v`` is view ``(u, v)``, the order HCI's row-major
``input_CamNNN.png`` has too; nothing is flipped on reading. Disparity ``d`` is the shift per view step
(a point at ``(y, x)`` in the center view is at ``(y + d (u - u_c), x + d (v - v_c))`` in view
``(u, v)``); HCI's published disparity, nearer points positive, is ``-d``. The datasets' own disparity
signs were not checked here.

One file per part: ``common`` (constants, image readers, augmentation, normalisation), ``urbanlf``,
``dutlf`` and ``verify``. Check a downloaded root with ``python -m lfx.data verify <root>`` (run from
``examples/``).
"""

from .common import (
    ANGULAR,
    IGNORE_INDEX,
    IMAGENET_MEAN,
    IMAGENET_STD,
    DatasetError,
    RandomScaleCropFlip,
    normalize_views,
    read_gray,
    read_rgb,
    read_views,
    resize_views,
)
from .dutlf import (
    DUTLF_SLICES,
    DUTLFV2,
    dutlf_dirs,
    dutlf_names,
    dutlf_view_set,
    focal_indices,
    read_focal_stack,
    read_fs_views,
    read_mosaic,
)
from .urbanlf import (
    URBANLF_CLASSES,
    UrbanLF,
    read_urbanlf_label,
    read_urbanlf_views,
    urbanlf_label_file,
    urbanlf_samples,
)
from .verify import main, verify

__all__ = [
    "ANGULAR",
    "DUTLFV2",
    "DUTLF_SLICES",
    "IGNORE_INDEX",
    "IMAGENET_MEAN",
    "IMAGENET_STD",
    "URBANLF_CLASSES",
    "DatasetError",
    "RandomScaleCropFlip",
    "UrbanLF",
    "dutlf_dirs",
    "dutlf_names",
    "dutlf_view_set",
    "focal_indices",
    "main",
    "normalize_views",
    "read_focal_stack",
    "read_fs_views",
    "read_gray",
    "read_mosaic",
    "read_rgb",
    "read_urbanlf_label",
    "read_urbanlf_views",
    "read_views",
    "resize_views",
    "urbanlf_label_file",
    "urbanlf_samples",
    "verify",
]
