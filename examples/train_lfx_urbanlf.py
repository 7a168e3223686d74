"""Train and evaluate LFX (CMNeXt + FoP-ASM) for light-field semantic segmentation on UrbanLF.

With no --data-root (or with --synthetic) it renders a small synthetic camouflage light-field set in
UrbanLF's raw layout (cached and seeded; the center view alone shows nothing of the objects, only the
parallax between views does) and trains on it from random initialisation, so the command works on a
fresh machine. Runs in one process or under torchrun with no change:

    python examples/train_lfx_urbanlf.py --out runs/urbanlf_syn
    python examples/train_lfx_urbanlf.py --data-root data/UrbanLF/Syn --pretrained mit_b2.pth --out runs/ulf
    torchrun --nproc_per_node=4 examples/train_lfx_urbanlf.py --data-root ... --out ...

Evaluation follows UrbanLF's protocol: the whole center view at its native resolution, logits
upsampled, labels never resized, 255 ignored; mIoU, mAcc and Acc (absent classes left out of the means).
"""

from __future__ import annotations

import argparse
import json
import random
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch.utils.data import DataLoader, Dataset

sys.path.insert(0, str(Path(__file__).resolve().parent))  # `import lfx` when run as a script

from lfx import engine
from lfx.cli import ArgumentParser, run_main
from lfx.data import IGNORE_INDEX, URBANLF_CLASSES, RandomScaleCropFlip, UrbanLF
from lfx.dry_run import dry_run
from lfx.metrics import SegMetrics
from lfx.scenes import SEG_SCENES, describe
from lfx.synthetic import write_urbanlf

from fopasm.lightfield import VIEW_SETS, view_set

#: The main job's synthetic scenes (``--scene default``, ``lfx.scenes.SEG_SCENES``): camouflaged (the center
#: view is one texture, so it shows nothing of the objects), the background plane at 0.5-1 px/view and 1-3
#: objects 2.5-5.5 px/view nearer, one object class.
SCENE = SEG_SCENES["default"].scene_options
SYN_TYPES = SEG_SCENES["default"].num_types  # object types: classes = background + hidden object
SYN_CLASSES = SEG_SCENES["default"].classes
# Recipes: real data follows CMNeXt/CMX on UrbanLF (architecture.md §3.4, §7.6); the synthetic one is
# sized to finish on 2 CPU cores in under 10 minutes, from random initialisation.
REAL = {"variant": "b2", "size": [480, 640], "epochs": 500, "batch_size": 2, "lr": 6e-5, "warmup_epochs": 10,
        "eval_every": 1}
SYNTHETIC = {"variant": "b0", "size": [64, 64], "epochs": 10, "batch_size": 8, "lr": 1e-3, "warmup": 40,
             "eval_every": 2, "num_samples": 320}

MEASURED = """    Measured in a fresh clone and venv on 2 CPU cores (one thread), commit 7ab1df6: 376 s (on a machine
    running ~1.5x slower than on 12-15), val mIoU 85.70 against an all-background level of 40.16. Seeds 0-2 (commit 01fcafd): LFX 85.63, --model cmnext
    85.95, --model center 40.28 (README)."""

EPILOG = f"""recipes (flags left unset take these):
  real data (--data-root): MiT-{REAL['variant']} (pass --pretrained mit_b2.pth), {REAL['size'][0]}x{REAL['size'][1]}
    crops with random scale 0.5-2 and angular-correct h-flip, batch {REAL['batch_size']}, {REAL['epochs']} epochs,
    AdamW lr {REAL['lr']}, weight decay 0.01 (none on 1-D parameters), warm-up {REAL['warmup_epochs']} epochs then
    poly 0.9 per iteration, CE with ignore 255, loss = CE + FoP-ASM reg_loss (lambda = --reg-weight).
  synthetic (no --data-root, or --synthetic): {SYNTHETIC['num_samples']} training + {SYNTHETIC['num_samples'] // 4}
    validation camouflage scenes at {SYNTHETIC['size'][0]}x{SYNTHETIC['size'][1]}, views {'cross5'} (the center and its 4 neighbours),
    {1 + SYN_TYPES} classes ({', '.join(SYN_CLASSES)}). Each scene: a background plane at
    {SCENE['background_disparity'][0]}-{SCENE['background_disparity'][1]} px/view and 1-3 smooth blobs (12-30% of the image)
    {SCENE['disparity_gap'][0]}-{SCENE['disparity_gap'][1]} px/view nearer, all layers showing one shared texture: the center view is
    that texture alone, so only the parallax between views shows the objects. MiT-{SYNTHETIC['variant']} from random init,
    batch {SYNTHETIC['batch_size']}, {SYNTHETIC['epochs']} epochs ({SYNTHETIC['epochs'] * SYNTHETIC['num_samples'] // SYNTHETIC['batch_size']} steps), AdamW lr {SYNTHETIC['lr']}, warm-up {SYNTHETIC['warmup']} steps then poly 0.9,
    random zoom 1-1.5x + crop + h-flip; validation every {SYNTHETIC['eval_every']} epochs. The run ends with
    summary.json and prints the all-background (chance) level beside the final mIoU; --model center
    (MiT on the center view alone) is the control that cannot see the objects.
{MEASURED}
  --scene NAME picks the synthetic scenes (default: the main job's, above):
{describe(SEG_SCENES)}"""


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = ArgumentParser(description=__doc__.split("\n\n")[0], epilog=EPILOG,
                            formatter_class=argparse.RawDescriptionHelpFormatter)
    engine.add_common_args(parser)
    parser.add_argument("--views", default="cross5", choices=VIEW_SETS,
                        help="sub-aperture view set, center first (cross5 = center + its 4 neighbours)")
    parser.add_argument("--representation", default="sai", help=argparse.SUPPRESS)  # UrbanLF has SAIs only
    parser.add_argument("--scene", choices=sorted(SEG_SCENES), default="default",
                        help="synthetic scenes (see below; ignored with real data)")
    args = parser.parse_args(argv)
    engine.check_args(parser, args)
    synthetic = args.synthetic or args.data_root is None
    args.synthetic = synthetic
    recipe = SYNTHETIC if synthetic else REAL
    for key in ("variant", "size", "epochs", "batch_size", "lr", "eval_every"):
        if getattr(args, key) is None:
            setattr(args, key, recipe[key])
    if synthetic and args.num_samples is None:
        args.num_samples = SYNTHETIC["num_samples"]
    if args.out is None:
        args.out = Path("runs") / ("lfx_urbanlf_syn" if synthetic else "lfx_urbanlf")
    return args


class SegTask(engine.Task):
    """Cross-entropy (ignore 255) for training; mIoU/mAcc/Acc at the center view's full resolution."""

    monitor = "mIoU"
    higher_is_better = True
    curve_metrics = ("mIoU",)

    def __init__(self, num_classes: int, num_figures: int = 4, class_names: Sequence[str] | None = None) -> None:
        self.num_classes, self.num_figures, self.class_names = num_classes, num_figures, class_names
        self.chance: dict[str, float] | None = None

    def loss(self, logits: Tensor, batch: dict[str, Any]) -> Tensor:
        target = batch["label"]
        # mean over labelled pixels, 0 (not NaN) for a crop without any
        total = F.cross_entropy(logits, target, ignore_index=IGNORE_INDEX, reduction="sum")
        return total / (target != IGNORE_INDEX).sum().clamp_min(1)

    @torch.no_grad()
    def evaluate(self, model: nn.Module, loader: DataLoader, runtime: engine.Runtime) -> dict[str, Any]:
        model.eval()
        metrics = SegMetrics(self.num_classes, IGNORE_INDEX)
        counts = torch.zeros(self.num_classes, dtype=torch.float64)
        labels = []
        for batch in loader:
            views = batch["views"].to(runtime.device)
            with runtime.autocast():
                logits = model(views, need_loss=False).logits
            metrics.update(logits.float(), batch["label"].to(runtime.device))
            if self.chance is None:
                valid = batch["label"][batch["label"] != IGNORE_INDEX]
                counts += torch.bincount(valid, minlength=self.num_classes).double()
                labels.append(batch["label"])
        result = metrics.all_reduce().compute()
        if self.chance is None:
            self.chance = _majority_baseline(counts, labels, self.num_classes, runtime)
        return result

    def figure_prediction(self, logits: Tensor) -> np.ndarray:
        return logits.argmax(0).cpu().numpy()

    def figure_options(self) -> dict[str, Any]:
        return {"num_classes": self.num_classes, "class_names": self.class_names}


def _majority_baseline(counts: Tensor, labels: list[Tensor], k: int, runtime: engine.Runtime) -> dict[str, float]:
    """mIoU/mAcc/Acc of predicting the most frequent class everywhere: the level a model stuck on
    "all background" shows."""
    if runtime.distributed:
        torch.distributed.all_reduce(counts)
    majority = int(counts.argmax())
    metrics = SegMetrics(k, IGNORE_INDEX)
    for label in labels:
        metrics.update(torch.full_like(label, majority), label)
    chance = metrics.all_reduce().compute()
    return {f"chance_{key}": chance[key] for key in ("mIoU", "mAcc", "Acc")}


def build_datasets(args: argparse.Namespace, runtime: engine.Runtime) -> tuple[Dataset, Dataset, int]:
    """Training and validation sets and the number of classes."""
    if args.synthetic:
        n_val = max(4, args.num_samples // 4)
        size = tuple(args.size)
        spec = SEG_SCENES[args.scene]
        root = engine.synthetic_root(
            args, runtime, "urbanlf", {"train": args.num_samples, "val": n_val}, size,
            lambda r, splits, sz, seed: write_urbanlf(r, splits, size=sz, seed=seed, **spec.render),
            tag=f"types{spec.num_types}-{engine.scene_tag(spec.scene_options)}")
        num_classes = 1 + spec.num_types
        # zoom 1-1.5x, crop back to the rendered size and h-flip: without it the model memorises the
        # training scenes' textures and stays at chance on new ones
        train_tf = RandomScaleCropFlip(scale=(1.0, 1.5), crop=size)
    else:
        root, num_classes = args.data_root, 14
        train_tf = RandomScaleCropFlip(scale=(0.5, 2.0), crop=tuple(args.size))
    train = UrbanLF(root, "train", views=args.views, transform=train_tf, num_classes=num_classes)
    val = UrbanLF(root, "val", views=args.views, num_classes=num_classes)
    return train, val, num_classes


def class_names(args: argparse.Namespace) -> Sequence[str]:
    """The classes' names in output order: the synthetic scene's, or UrbanLF's."""
    return SEG_SCENES[args.scene].classes if args.synthetic else URBANLF_CLASSES


def inference_config(args: argparse.Namespace, train_set: Dataset) -> dict[str, Any]:
    """What the model trained on ``train_set`` takes, for its checkpoints' ``config["inference"]``."""
    return engine.inference_config("seg", class_names(args), "sai", coords=train_set.coords,
                                   aux_norm=train_set.aux_norm)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    started = time.time()
    args = parse_args(argv)
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    if args.dry_run:
        num_classes = len(class_names(args))
        return {"dry_run": dry_run(args, "seg", len(view_set(args.views)), num_classes, SegTask(num_classes).loss,
                                   "label", torch.int64,
                                   view_sets={name: len(view_set(name)) for name in VIEW_SETS})}
    runtime = engine.setup_runtime(args.device, args.amp)
    train_set, val_set, num_classes = build_datasets(args, runtime)
    if args.warmup is None:  # real recipe: 10 epochs of warm-up
        args.warmup = (SYNTHETIC["warmup"] if args.synthetic
                       else REAL["warmup_epochs"] * engine.steps_per_epoch(len(train_set), args, runtime))
    random.seed(args.seed)
    torch.manual_seed(args.seed)
    np.random.seed(args.seed)
    model = engine.build_model(args, "seg", num_views=len(train_set.coords), num_classes=num_classes)
    if runtime.is_main:
        params = sum(p.numel() for p in model.parameters())
        print(f"{args.model} MiT-{args.variant}, {len(train_set.coords)} views, {num_classes} classes, "
              f"{params / 1e6:.2f}M parameters; {len(train_set)} train / {len(val_set)} val samples; "
              f"device {runtime.device}, {runtime.world_size} process(es), amp {args.amp}")
    task = SegTask(num_classes, args.num_figures, class_names(args))
    result = engine.fit(args, model, train_set, val_set, task, runtime, inference_config(args, train_set))
    if runtime.is_main:
        print(engine.report(result, ("mIoU", "mAcc", "Acc"), task.chance))
        result["summary"] = engine.write_summary(result, ("mIoU", "mAcc", "Acc"), task.chance, time.time() - started,
                                                 task="seg", model=args.model, synthetic=args.synthetic)
        print("summary: " + json.dumps(result["summary"]))
    if runtime.distributed:
        torch.distributed.destroy_process_group()
    return result


if __name__ == "__main__":
    sys.exit(run_main(main))
