"""Predict with a trained LFX (segmentation or SOD) on your own light fields.

    python examples/predict_lfx.py --checkpoint runs/lfx_urbanlf_syn/best.pt --input LF --out preds/

The checkpoint is a ``last.pt`` / ``best.pt`` of ``train_lfx_urbanlf.py`` or ``train_lfx_dutlf.py``
(read with ``weights_only=True``). Its config says what the model takes: task, classes, representation
(``sai`` views or ``fs`` focal inputs), the views' coordinates or the focal slices, the input size and
the normalisation (``config["inference"]``). Checkpoints written before it was recorded still load: the
task is then read from the head (one channel is SOD) and the inputs from the run's flags, and a line
says so.

Inputs (``--input``: one light field, or a folder of them, searched recursively):

- a folder of views, detected by the numbers in its file names: a fixed prefix and suffix around one or
  two integer fields that vary, any zero padding, any base. Two fields are (row, column), counted from
  their smallest value (``1_1.png`` .. ``9_9.png``, ``view_01_01.png``, ``2067_01_01.png``, the 3x3 crop
  ``09_08.png`` .. ``11_10.png``); other fields may be constant or unique per file (Stanford's
  ``out_RR_CC_<x>_<y>_.png``). One field is a flat row-major index over a square grid of 3x3 or more
  (``input_Cam000`` .. ``input_Cam080``, ``image_040``) or over ``--grid U V``. Names with two readings are an error listing
  both; ``--names PATTERN`` picks one (``{u}``, ``{v}``: row, column; ``{i}``: flat index; ``*``: any other
  field), ``--layout urbanlf|hci|rowcol`` forces a known naming, ``--layout files`` reads every image of
  the folder as a light field of its own;
- an array file: ``.h5``/``.hdf5``, ``.mat`` (v5 or v7.3), ``.npy``/``.npz``, the array under ``LF``,
  ``lf``, ``data`` or ``light_field`` (``--key NAME``), axes ``(U, V, H, W, C)``, ``(U, V, C, H, W)`` or
  ``(H, W, U, V, C)`` detected (``--axes`` to state them), uint8, uint16 or float values; the Light
  Field Toolbox's 4th (weight) channel is dropped;
- an image: a view mosaic (DUTLF-V2's ``*_array/<name>.jpg``; view (u, v) is the tile at row u, column v;
  9x9 unless ``--grid U V``), or with ``--lenslet N`` a lenslet image (view (u, v) = pixels ``[u::N, v::N]``);
- a DUTLF-V2 focal-stack ``.mat`` (key ``img``, H x W x 36), with its all-in-focus image
  (``../<split>_images/<name>.jpg``, or ``<name>.jpg`` / ``<name>.png`` beside it).

8- and 16-bit PNG and TIFF are read at full precision and scaled to [0, 1] by their stored bit depth;
grayscale is replicated to RGB. Views are taken by their offset from the grid's center: view (u, v) of the
checkpoint's 9x9 set is the view (u - 4, v - 4) from the center, so any grid holding those views serves;
an even grid has no middle view and needs ``--center U V`` (0-based row, column in the grid as found).
Geometry: (u, v) = (row from the top, column from the left) in every form, as ``fopasm.lightfield``
counts them; fopasm's disparity is the shift per view step, HCI's published disparity (nearer points
positive) is its negative.

Per input, under ``--out`` (subfolders keep their relative path):

- ``<name>.png``: at the input's native size, the class index per pixel (uint8, 0-based in the model's
  class order; ``--id-offset 1`` writes UrbanLF's stored ids 1..14) for segmentation, or the saliency
  0-255 for SOD (upsampled logits through a sigmoid, as evaluation scores). SOD views are resized to the
  training size first, as ``DUTLFV2(size=...)`` does; segmentation runs at the native size;
- ``overlays/<name>.png``: the center view (all-in-focus image for focal stacks) blended with the class
  colours (UrbanLF's palette for 14 classes) or with the saliency in red.

With many inputs, one that cannot be read is reported as ``skipped <path>: <reason>`` on stderr and the
rest go on; the run ends with ``N predicted, M skipped`` and exit status 1 if any was skipped.
``--fail-fast`` (and a single input) stops at the first with one line ``error: ...`` and exit status 2
(``--debug`` shows the traceback).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from PIL import Image
from torch import Tensor, nn
from tqdm.auto import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parent))  # `import lfx` when run as a script

from lfx import engine
from lfx.cli import USER_ERRORS, ArgumentParser, run_main
from lfx.data import ANGULAR, dutlf_view_set, focal_indices, normalize_views, resize_views
from lfx.figures import label_colours
from lfx.lfio import LAYOUTS, InputError, Item, ReadOptions, Spec, detect_views, find_inputs, first_line, read_input
from lfx.metrics import prepare_sod_prediction

from fopasm import FoPASMError
from fopasm.lightfield import view_set

__all__ = ["InputError", "Item", "ReadOptions", "Spec", "detect_views", "find_inputs", "load_model", "main",
           "predict", "read_input"]

#: UrbanLF's class colours (its README), in class order: used for 14-class overlays.
URBANLF_PALETTE = (
    (168, 198, 168), (198, 0, 0), (202, 154, 198), (0, 0, 0), (100, 198, 198), (198, 100, 0), (52, 42, 198),
    (154, 52, 192), (198, 0, 168), (0, 198, 0), (198, 186, 90), (108, 107, 161), (156, 200, 26), (158, 179, 202),
)  # fmt: skip


# ----------------------------------------------------------------------------- the checkpoint


def _spec_from_config(info: dict, num_classes: int, path: Path) -> Spec:
    """The :class:`Spec` a checkpoint's ``config["inference"]`` records."""
    if info["num_classes"] != num_classes:
        raise InputError(f"{path}: config records {info['num_classes']} classes, the head has {num_classes}")
    norm = info["normalization"]
    coords = [tuple(c) for c in info["coords"]] if info["coords"] is not None else None
    size = tuple(info["input_size"]) if info["input_size"] else None
    return Spec(info["task"], info["representation"], num_classes, coords, info["slices"], size,
                class_names=list(info["class_names"]), angular=tuple(info["angular"]), mean=tuple(norm["mean"]),
                std=tuple(norm["std"]), aux_norm=norm["aux_norm"])


def _spec_from_flags(cfg: dict, num_classes: int) -> Spec:
    """The :class:`Spec` of a checkpoint written before ``config["inference"]``: task from the head,
    views from the run's flags, the loaders' defaults (ImageNet statistics on every view)."""
    task = "sod" if num_classes == 1 else "seg"
    representation = cfg.get("representation") or "sai"
    coords = slices = None
    if representation == "fs":
        slices = focal_indices(int(cfg["views"]) - 1)
    elif task == "seg":
        coords = view_set(cfg["views"], ANGULAR)
    else:
        coords = dutlf_view_set(cfg["views"])
    size = tuple(cfg["size"]) if task == "sod" and cfg.get("size") else None
    return Spec(task, representation, num_classes, coords, slices, size)


def load_model(path: Path, device: torch.device) -> tuple[nn.Module, Spec]:
    """Rebuild the model a training checkpoint describes and load its weights.

    Raises:
        InputError: no such file, or not a checkpoint of ``lfx.engine.fit``.
    """
    if not path.is_file():
        raise InputError(f"{path}: no such checkpoint, expected a last.pt or best.pt of a training run")
    try:
        ckpt = engine.load_checkpoint(path)
    except Exception as err:  # unpickling errors have many types; all mean "not a usable checkpoint"
        raise InputError(f"{path}: unreadable checkpoint ({first_line(err)})") from None
    if not isinstance(ckpt, dict) or not {"model", "config"} <= set(ckpt):
        raise InputError(f"{path}: not a training checkpoint, expected a dict with 'model' and 'config'")
    cfg, state = ckpt["config"], ckpt["model"]
    head = state.get("head.classifier.weight")
    if head is None:
        raise InputError(f"{path}: no LFX head (head.classifier.weight) in the checkpoint's model")
    num_classes = int(head.shape[0])
    if "inference" in cfg:
        spec = _spec_from_config(cfg["inference"], num_classes, path)
    else:
        spec = _spec_from_flags(cfg, num_classes)
        print(f"note: {path} records no inference config (written before checkpoints did); task, classes and "
              f"inputs taken from its head and run flags: {spec.task}, {num_classes} classes, {spec.representation}",
              file=sys.stderr)
    args = argparse.Namespace(**{**cfg, "pretrained": None})
    model = engine.build_model(args, spec.task, num_views=spec.num_views, num_classes=num_classes)
    model.load_state_dict(state)
    return model.to(device).eval(), spec


# ----------------------------------------------------------------------------- predicting


@torch.no_grad()
def predict(model: nn.Module, spec: Spec, views: Tensor, device: torch.device) -> np.ndarray:
    """The label map (uint8 class indices) or saliency map (uint8 0..255) at the views' native size.

    ``views``: ``(S, 3, H, W)`` float in [0, 1].
    """
    hw = tuple(views.shape[-2:])
    x = views.float()
    if spec.size is not None and spec.size != hw:
        x = resize_views(x, spec.size)
    x = normalize_views(x, spec.aux_norm, spec.mean, spec.std)  # as the checkpoint's loaders did
    logits = model(x[None].to(device), need_loss=False).logits.float()
    if spec.task == "sod":
        return prepare_sod_prediction(logits, hw, as_uint8=True).cpu().numpy()
    return logits[0].argmax(0).to(torch.uint8).cpu().numpy()


def overlay(center: Tensor, pred: np.ndarray, spec: Spec) -> np.ndarray:
    """The center view ``(3, H, W)`` in [0, 1] blended with the class colours or the saliency in red."""
    img = center.permute(1, 2, 0).numpy().astype(np.float32)
    if spec.task == "sod":
        alpha = 0.6 * pred.astype(np.float32)[..., None] / 255
        colour = np.array([1.0, 0.0, 0.0], dtype=np.float32)
    else:
        alpha = 0.5
        if spec.num_classes == len(URBANLF_PALETTE):
            colour = np.asarray(URBANLF_PALETTE, dtype=np.float32)[pred] / 255
        else:
            colour = label_colours(pred, spec.num_classes).astype(np.float32)
    return np.clip(np.round(255 * ((1 - alpha) * img + alpha * colour)), 0, 255).astype(np.uint8)


def _predict_one(item: Item, model: nn.Module, spec: Spec, args: argparse.Namespace, device: torch.device) -> Path:
    views = read_input(item, spec, args.read)
    try:
        pred = predict(model, spec, views, device)
    except FoPASMError as err:  # e.g. views too small for the model: name the input
        raise InputError(f"{item.path}: {err}") from None
    label = pred + args.id_offset if spec.task == "seg" else pred
    out = args.out / item.rel.with_suffix(".png")
    over = args.out / "overlays" / item.rel.with_suffix(".png")
    for path, array in ((out, label.astype(np.uint8)), (over, overlay(views[0], pred, spec))):
        path.parent.mkdir(parents=True, exist_ok=True)
        Image.fromarray(array).save(path)
    return out


def run(args: argparse.Namespace) -> tuple[list[Path], list[tuple[Path, str]]]:
    """Predict on every input; returns the maps written and the ``(path, reason)`` of those skipped."""
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    device = torch.device(("cuda" if torch.cuda.is_available() else "cpu") if args.device == "auto" else args.device)
    model, spec = load_model(args.checkpoint, device)
    if spec.task == "seg" and not 0 <= spec.num_classes - 1 + args.id_offset <= 255:
        raise InputError(f"--id-offset {args.id_offset} puts class ids outside a uint8 PNG's 0..255")
    items = find_inputs(args.input, spec, args.read)
    fail_fast = args.fail_fast or len(items) == 1
    written, skipped = [], []
    for item in tqdm(items, desc="predict", unit="lf", disable=None):
        try:
            written.append(_predict_one(item, model, spec, args, device))
        except USER_ERRORS as err:
            if fail_fast:
                raise
            reason = " ".join(str(err).split())
            reason = reason[len(str(item.path)) + 2:] if reason.startswith(f"{item.path}: ") else reason
            tqdm.write(f"skipped {item.path}: {reason}", file=sys.stderr)
            skipped.append((item.path, reason))
    return written, skipped


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    parser = ArgumentParser(description=__doc__.split("\n\n")[0], epilog=__doc__.split("\n\n", 2)[2],
                            formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--checkpoint", type=Path, required=True, help="last.pt or best.pt of a training run")
    parser.add_argument("--input", type=Path, required=True,
                        help="a light field (views folder, array file, mosaic or lenslet image, focal .mat) or a "
                             "folder of them")
    parser.add_argument("--out", type=Path, required=True, help="folder for <name>.png and overlays/<name>.png")
    g = parser.add_argument_group("reading the light fields (default: detected)")
    g.add_argument("--layout", choices=("auto", *LAYOUTS, "files"), default="auto",
                   help="view-folder naming: urbanlf ({u}_{v}.png), hci (input_Cam{i}.png), rowcol ({u}_{v}.<ext>); "
                        "files: every image is a light field of its own")
    g.add_argument("--names", default=None, metavar="PATTERN",
                   help="view file names, {u} {v} = row, column or {i} = flat index, * = any other field "
                        "(e.g. 'view_{u}_{v}.png', 'out_{u}_{v}_*_*_.png')")
    g.add_argument("--grid", type=int, nargs=2, default=None, metavar=("U", "V"),
                   help="the angular grid of a flat-indexed view folder or of a mosaic (default: square / 9x9)")
    g.add_argument("--center", type=int, nargs=2, default=None, metavar=("U", "V"),
                   help="0-based row and column of the center view (needed for even grids)")
    g.add_argument("--key", default=None, help="the array's name in .h5/.mat/.npz files (default: LF, lf, data, "
                                               "light_field or the only one)")
    g.add_argument("--axes", default=None, help="axis order of array files, e.g. uvhwc, uvchw, hwuvc (default: detected)")
    g.add_argument("--lenslet", type=int, default=None, metavar="N",
                   help="images are lenslet / macro-pixel images of N x N views")
    parser.add_argument("--id-offset", type=int, default=0,
                        help="added to segmentation class indices in the label PNG (1: UrbanLF's stored ids)")
    parser.add_argument("--fail-fast", action="store_true",
                        help="stop at the first input that cannot be read (exit status 2) instead of skipping it")
    parser.add_argument("--device", default="auto", help="auto (cuda if available), cpu, cuda, cuda:1, ...")
    parser.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: torch's default)")
    parser.add_argument("--debug", action="store_true", help="show the traceback of an error")
    args = parser.parse_args(argv)
    if args.lenslet is not None and args.lenslet < 1:
        parser.error(f"--lenslet must be >= 1, got {args.lenslet}")
    if args.grid is not None and min(args.grid) < 1:
        parser.error(f"--grid must be two positive ints, got {args.grid[0]} {args.grid[1]}")
    if args.axes is not None and sorted(args.axes) not in (sorted("uvhwc"), sorted("uvhw")):
        parser.error(f"--axes {args.axes}: expected the letters u v h w (and c) once each, e.g. uvhwc")
    args.read = ReadOptions(args.layout, args.names, tuple(args.grid) if args.grid else None,
                            tuple(args.center) if args.center else None, args.key, args.axes, args.lenslet)
    return args


def _main(argv: Sequence[str] | None) -> int:
    args = parse_args(argv)
    written, skipped = run(args)
    print(f"{len(written)} predicted, {len(skipped)} skipped (maps and overlays in {args.out})")
    return 1 if skipped else 0


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command: 0, 1 if inputs were skipped, 2 for an error (one line ``error: ...`` on stderr)."""
    return run_main(_main, argv)


if __name__ == "__main__":
    sys.exit(main())
