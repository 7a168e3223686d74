"""Predict with a trained LFX (segmentation or SOD) on your own light fields.

    python examples/predict_lfx.py --checkpoint runs/lfx_urbanlf_syn/best.pt --input LF --out preds/

The checkpoint is a ``last.pt`` / ``best.pt`` of ``train_lfx_urbanlf.py`` or ``train_lfx_dutlf.py``
(read with ``weights_only=True``). Its saved run config says what to rebuild and feed: the model
(``--model``, ``--variant``), the views (UrbanLF: a view set such as ``cross5``; DUTLF-V2: a number of
SAIs or of focal inputs) and the representation (``sai`` or ``fs``). The task is read from the head:
one output channel is SOD, more are segmentation classes.

Inputs (``--input``: one light field, or a folder of them, searched recursively):

- a folder of sub-aperture images, its naming detected (or forced with ``--layout``):
  ``urbanlf``: ``u_v.png``, u, v in 1..9 (u = row, v = column), ``5_5.png`` the center;
  ``hci``: the HCI 4D benchmark's ``input_Cam000.png`` .. ``input_Cam080.png``, row-major 9x9
  (``Cam040`` the center);
  ``rowcol``: ``<row>_<col>.<png|jpg|bmp|tif>`` with any zero padding (``003_004.png``, ``3_4.png``); 0- or
  1-based, told by the smallest index present; the grid's extent in each direction must be odd and its
  middle is the center;
- a 9x9 view mosaic image (DUTLF-V2's ``<split>_array/<name>.jpg``: view (u, v) is the tile at row u,
  column v; height and width divisible by 9);
- a focal stack ``.mat`` (key ``img``, H x W x 36 = 12 RGB slices, DUTLF-V2's ``<split>_focals``), with its
  all-in-focus image, which a focal-stack checkpoint takes as its first input: ``../<split>_images/<name>.jpg``
  as DUTLF-V2 lays it out, or ``<name>.jpg`` / ``<name>.png`` beside the ``.mat``.

Views are taken relative to the center: view (u, v) of the checkpoint's 9x9 view set is the grid's view
(u - 4, v - 4) away from its center, so any grid that holds the needed views works (a 9x9 grid as is).
In a DUTLF-V2 root or split, the folders the checkpoint's representation does not use (``*_images``,
``*_masks``, ``*_depth`` and ``*_array`` or ``*_focals``) are skipped.

Inputs are read and normalised as the training loaders do (``lfx.data``: /255, ImageNet statistics on
every view); SOD checkpoints resize the views to their training ``--size`` as ``DUTLFV2(size=...)`` does,
segmentation runs at the native size as UrbanLF is evaluated. Per input, under ``--out``:

- ``<name>.png``: at the input's native size, the class index per pixel (uint8, 0-based in the model's
  class order, e.g. ``lfx.data.URBANLF_CLASSES``; ``--id-offset 1`` writes UrbanLF's stored ids 1..14) for
  segmentation, or the saliency 0-255 for SOD (upsampled logits through a sigmoid, as evaluation scores);
- ``overlays/<name>.png``: the center view (all-in-focus image for focal stacks) blended with the class
  colours (UrbanLF's palette for 14 classes) or with the saliency in red.

Inputs found in subfolders keep their relative path. A bad input stops the run with one line
``error: <file>: ...`` on stderr and exit status 2 (``--debug`` shows the traceback).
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
from lfx.cli import ArgumentParser, run_main
from lfx.data import ANGULAR, dutlf_view_set, focal_indices, normalize_views, resize_views
from lfx.figures import label_colours
from lfx.inputs import LAYOUTS, InputError, Item, Spec, detect_layout, find_inputs, read_input
from lfx.metrics import prepare_sod_prediction

from fopasm import FoPASMError
from fopasm.lightfield import view_set

__all__ = ["InputError", "Item", "Spec", "detect_layout", "find_inputs", "load_model", "main", "predict", "read_input"]

#: UrbanLF's class colours (its README), in class order: used for 14-class overlays.
URBANLF_PALETTE = (
    (168, 198, 168), (198, 0, 0), (202, 154, 198), (0, 0, 0), (100, 198, 198), (198, 100, 0), (52, 42, 198),
    (154, 52, 192), (198, 0, 168), (0, 198, 0), (198, 186, 90), (108, 107, 161), (156, 200, 26), (158, 179, 202),
)  # fmt: skip


# ----------------------------------------------------------------------------- the checkpoint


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
        raise InputError(f"{path}: unreadable checkpoint ({str(err).splitlines()[0]})") from None
    if not isinstance(ckpt, dict) or not {"model", "config"} <= set(ckpt):
        raise InputError(f"{path}: not a training checkpoint, expected a dict with 'model' and 'config'")
    cfg, state = ckpt["config"], ckpt["model"]
    head = state.get("head.classifier.weight")
    if head is None:
        raise InputError(f"{path}: no LFX head (head.classifier.weight) in the checkpoint's model")
    num_classes = int(head.shape[0])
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
    spec = Spec(task, representation, num_classes, coords, slices, size)
    args = argparse.Namespace(**{**cfg, "pretrained": None})
    model = engine.build_model(args, task, num_views=spec.num_views, num_classes=num_classes)
    model.load_state_dict(state)
    return model.to(device).eval(), spec


# ----------------------------------------------------------------------------- predicting


@torch.no_grad()
def predict(model: nn.Module, spec: Spec, views: Tensor, device: torch.device) -> np.ndarray:
    """The label map (uint8 class indices) or saliency map (uint8 0..255) at the views' native size."""
    hw = tuple(views.shape[-2:])
    x = views.float() / 255
    if spec.size is not None and spec.size != hw:
        x = resize_views(x, spec.size)
    x = normalize_views(x, "imagenet")  # the training scripts' loaders' default
    logits = model(x[None].to(device)).logits.float()
    if spec.task == "sod":
        return prepare_sod_prediction(logits, hw, as_uint8=True).cpu().numpy()
    return logits[0].argmax(0).to(torch.uint8).cpu().numpy()


def overlay(center: Tensor, pred: np.ndarray, spec: Spec) -> np.ndarray:
    """The center view ``(3, H, W)`` uint8 blended with the class colours or the saliency in red."""
    img = center.permute(1, 2, 0).numpy().astype(np.float32) / 255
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


def run(args: argparse.Namespace) -> list[Path]:
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    device = torch.device(("cuda" if torch.cuda.is_available() else "cpu") if args.device == "auto" else args.device)
    model, spec = load_model(args.checkpoint, device)
    items = find_inputs(args.input, spec, args.layout)
    if spec.task == "seg" and not 0 <= spec.num_classes - 1 + args.id_offset <= 255:
        raise InputError(f"--id-offset {args.id_offset} puts class ids outside a uint8 PNG's 0..255")
    written = []
    for item in tqdm(items, desc="predict", unit="lf", disable=None):
        views = read_input(item, spec, args.layout)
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
        written.append(out)
    return written


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    parser = ArgumentParser(description=__doc__.split("\n\n")[0], epilog=__doc__.split("\n\n", 2)[2],
                            formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--checkpoint", type=Path, required=True, help="last.pt or best.pt of a training run")
    parser.add_argument("--input", type=Path, required=True,
                        help="a light field (views folder, mosaic image, focal .mat) or a folder of them")
    parser.add_argument("--out", type=Path, required=True, help="folder for <name>.png and overlays/<name>.png")
    parser.add_argument("--layout", choices=("auto", *LAYOUTS), default="auto",
                        help="naming of sub-aperture image folders (default: detected)")
    parser.add_argument("--id-offset", type=int, default=0,
                        help="added to segmentation class indices in the label PNG (1: UrbanLF's stored ids)")
    parser.add_argument("--device", default="auto", help="auto (cuda if available), cpu, cuda, cuda:1, ...")
    parser.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: torch's default)")
    parser.add_argument("--debug", action="store_true", help="show the traceback of an error")
    return parser.parse_args(argv)


def _main(argv: Sequence[str] | None) -> None:
    args = parse_args(argv)
    written = run(args)
    print(f"wrote {len(written)} prediction(s) and overlays to {args.out}")


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command; a bad input or checkpoint is one line ``error: ...`` on stderr and status 2."""
    return run_main(_main, argv)


if __name__ == "__main__":
    sys.exit(main())
