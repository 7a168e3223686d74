"""Train and evaluate LFX (CMNeXt + FoP-ASM) for light-field salient object detection on DUTLF-V2.

``--representation sai`` feeds sub-aperture views cut from the 9x9 mosaic, ``fs`` the all-in-focus
image followed by focal slices. With no --data-root (or with --synthetic) a small synthetic camouflage
set is rendered in DUTLF-V2's layout (cached and seeded) and trained on from random initialisation:

    python examples/train_lfx_dutlf.py --representation fs --out runs/dutlf_fs_syn
    python examples/train_lfx_dutlf.py --data-root data/DUTLF-V2 --representation sai --pretrained mit_b2.pth
    torchrun --nproc_per_node=4 examples/train_lfx_dutlf.py --data-root ... --out ...

Loss: BCE + IoU on one logit channel (+ FoP-ASM's reg_loss). Evaluation at the GT's native size:
MAE, S-measure (alpha 0.5), max/mean/adaptive E- and F-measure (beta^2 0.3), as pysodmetrics computes them.
"""

from __future__ import annotations

import argparse
import json
import random
import sys
import time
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
from lfx.data import DUTLFV2, RandomScaleCropFlip, read_gray
from lfx.dry_run import dry_run
from lfx.metrics import SODMetrics, prepare_sod_prediction
from lfx.scenes import SOD_SCENES, describe
from lfx.synthetic import write_dutlf

# Real data: architecture.md §6.1 (LF Tracy's 256x256) with the CMNeXt optimiser; synthetic: a CPU budget.
REAL = {"variant": "b2", "size": [256, 256], "epochs": 100, "batch_size": 8, "lr": 6e-5, "warmup_epochs": 2,
        "eval_every": 1}
SYNTHETIC = {"variant": "b0", "size": [64, 64], "epochs": 40, "batch_size": 8, "lr": 1e-3, "warmup": 40,
             "eval_every": 5, "num_samples": 160}
METRIC_KEYS = ("MAE", "Sm", "maxE", "meanE", "adpE", "maxF", "meanF", "adpF")

EPILOG = f"""recipes (flags left unset take these):
  real data (--data-root): MiT-{REAL['variant']} (pass --pretrained mit_b2.pth), views and masks resized to
    {REAL['size'][0]}x{REAL['size'][1]} with random scale 1-1.5, crop and h-flip, batch {REAL['batch_size']}, {REAL['epochs']} epochs, AdamW lr {REAL['lr']},
    weight decay 0.01 (none on 1-D parameters), warm-up {REAL['warmup_epochs']} epochs then poly 0.9 per iteration;
    evaluation at the GT's native size.
  synthetic (no --data-root, or --synthetic): {SYNTHETIC['num_samples']} training + {SYNTHETIC['num_samples'] // 4} test camouflage scenes at
    {SYNTHETIC['size'][0]}x{SYNTHETIC['size'][1]}, MiT-{SYNTHETIC['variant']} from random init, batch {SYNTHETIC['batch_size']}, {SYNTHETIC['epochs']} epochs, AdamW lr {SYNTHETIC['lr']},
    warm-up {SYNTHETIC['warmup']} steps then poly 0.9, zoom 1-1.5x + crop + h-flip; evaluation every {SYNTHETIC['eval_every']} epochs.
  --scene NAME picks the synthetic scenes:
{describe(SOD_SCENES)}
  DUTLF-V2 has no validation split: evaluation runs on Test, and best.pt is the lowest test MAE seen, so
  it is selected on the test set; report the last epoch's numbers (last.pt) for an unbiased test score.
"""


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = ArgumentParser(description=__doc__.split("\n\n")[0], epilog=EPILOG,
                            formatter_class=argparse.RawDescriptionHelpFormatter)
    engine.add_common_args(parser)
    parser.add_argument("--representation", choices=("sai", "fs"), default="fs",
                        help="sai: views from the 9x9 mosaic; fs: all-in-focus image + focal slices")
    parser.add_argument("--scene", choices=sorted(SOD_SCENES), default="default",
                        help="synthetic scenes (see below; ignored with real data)")
    parser.add_argument("--views", type=int, default=5,
                        help="inputs per sample incl. the center/all-in-focus image (sai: 1, 5, 9, 33 or 81; fs: 1..13)")
    args = parser.parse_args(argv)
    engine.check_args(parser, args)
    args.synthetic = args.synthetic or args.data_root is None
    recipe = SYNTHETIC if args.synthetic else REAL
    for key in ("variant", "size", "epochs", "batch_size", "lr", "eval_every"):
        if getattr(args, key) is None:
            setattr(args, key, recipe[key])
    if args.synthetic and args.num_samples is None:
        args.num_samples = SYNTHETIC["num_samples"]
    if args.out is None:
        args.out = Path("runs") / f"lfx_dutlf_{args.representation}{'_syn' if args.synthetic else ''}"
    if args.views < 1:
        parser.error(f"--views must be >= 1, got {args.views}")
    return args


class NativeMasks(Dataset):
    """Adds ``mask_native`` (H0, W0) uint8 0/255, the GT file as stored, to each sample of a DUTLF-V2 set
    whose views (and ``mask``) may be resized: SOD metrics are computed at the GT's native size."""

    def __init__(self, dataset: DUTLFV2) -> None:
        self.dataset = dataset

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, index: int) -> dict:
        sample = self.dataset[index]
        path = self.dataset.dirs["masks"] / f"{sample['name']}.png"
        return {**sample, "mask_native": torch.from_numpy(read_gray(path))}


class SODTask(engine.Task):
    """BCE + IoU loss on the saliency logit; SOD metrics at the GT's native size (best.pt: lowest MAE)."""

    monitor = "MAE"
    higher_is_better = False
    curve_metrics = ("MAE", "maxF")
    eval_split = "test"  # DUTLF-V2 has no validation split
    target_key, figure_task = "mask", "sod"

    def __init__(self, num_figures: int = 4) -> None:
        self.num_figures = num_figures
        self.chance: dict[str, float] | None = None

    def loss(self, logits: Tensor, batch: dict[str, Any]) -> Tensor:
        target = batch["mask"].unsqueeze(1).to(logits.dtype)
        bce = F.binary_cross_entropy_with_logits(logits, target)
        prob = logits.sigmoid()
        inter = (prob * target).sum(dim=(2, 3))
        union = (prob + target - prob * target).sum(dim=(2, 3))
        iou = 1 - (inter + 1) / (union + 1)  # +1: an empty mask predicted empty costs nothing
        return bce + iou.mean()

    @torch.no_grad()
    def evaluate(self, model: nn.Module, loader: DataLoader, runtime: engine.Runtime) -> dict[str, Any]:
        model.eval()
        metrics, baseline = SODMetrics(), SODMetrics()
        for batch in loader:
            with runtime.autocast():
                logits = model(batch["views"].to(runtime.device), need_loss=False).logits
            for logit, gt in zip(logits.float(), batch["mask_native"]):
                # uint8 like a saved saliency PNG, which is what the reference (pysodmetrics) scores
                metrics.update(prepare_sod_prediction(logit, tuple(gt.shape), as_uint8=True).cpu(), gt)
                baseline.update(torch.zeros(gt.shape), gt)  # "nothing is salient"
        result = metrics.all_reduce().compute()
        if self.chance is None:
            base = baseline.all_reduce().compute()
            self.chance = {"chance_MAE": base["MAE"], "chance_Sm": base["Sm"], "chance_maxF": base["maxF"]}
        return result

    def figure_prediction(self, logits: Tensor) -> np.ndarray:
        return logits[0].sigmoid().cpu().numpy()


def build_datasets(args: argparse.Namespace, runtime: engine.Runtime) -> tuple[Dataset, Dataset, int]:
    """Training and test sets (the test set with native-size masks) and the number of views."""
    size = tuple(args.size)
    if args.synthetic:
        n_test = max(4, args.num_samples // 4)
        scene = SOD_SCENES[args.scene].render  # the default's cache key predates --scene and is unchanged
        tag = f"{args.scene}-{engine.scene_tag(scene)}" if args.scene != "default" else ""
        root = engine.synthetic_root(args, runtime, "dutlf", {"train": args.num_samples, "test": n_test}, size,
                                     lambda r, splits, sz, seed: write_dutlf(r, splits, size=sz, seed=seed, **scene),
                                     tag=tag)
        # zoom 1-1.5x, crop back to the rendered size, h-flip (against memorising the few scenes)
        train_tf = RandomScaleCropFlip(scale=(1.0, 1.5), crop=size, label_fill=0)
    else:
        root = args.data_root
        train_tf = RandomScaleCropFlip(scale=(1.0, 1.5), crop=size, label_fill=0)
    common = {"representation": args.representation, "views": args.views, "size": size}
    train = DUTLFV2(root, "train", transform=train_tf, **common)
    test = DUTLFV2(root, "test", **common)
    return train, NativeMasks(test), args.views


def inference_config(args: argparse.Namespace, train_set: Dataset) -> dict[str, Any]:
    """What the model trained on ``train_set`` takes, for its checkpoints' ``config["inference"]``."""
    return engine.inference_config(
        "sod", ["salient object"], args.representation, coords=getattr(train_set, "coords", None),
        slices=getattr(train_set, "slices", None), input_size=args.size, aux_norm=train_set.aux_norm)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    started = time.time()
    args = parse_args(argv)
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    if args.dry_run:
        counts = (5, 9, 33, 81) if args.representation == "sai" else (5, 9, 13)  # --fit-memory's view counts
        return {"dry_run": dry_run(args, "sod", args.views, None, SODTask().loss, "mask", torch.float32,
                                   view_sets={f"--views {n}": n for n in counts})}
    runtime = engine.setup_runtime(args.device, args.amp)
    train_set, test_set, num_views = build_datasets(args, runtime)
    if args.warmup is None:
        args.warmup = (SYNTHETIC["warmup"] if args.synthetic
                       else REAL["warmup_epochs"] * engine.steps_per_epoch(len(train_set), args, runtime))
    random.seed(args.seed)
    torch.manual_seed(args.seed)
    np.random.seed(args.seed)
    model = engine.build_model(args, "sod", num_views=num_views, num_classes=None)
    if runtime.is_main:
        params = sum(p.numel() for p in model.parameters())
        print(f"{args.model} MiT-{args.variant}, {args.representation} with {num_views} inputs, "
              f"{params / 1e6:.2f}M parameters; {len(train_set)} train / {len(test_set)} test samples; "
              f"device {runtime.device}, {runtime.world_size} process(es), amp {args.amp}")
    task = SODTask(args.num_figures)
    result = engine.fit(args, model, train_set, test_set, task, runtime, inference_config(args, train_set))
    if runtime.is_main:
        print(engine.report(result, METRIC_KEYS, task.chance))
        result["summary"] = engine.write_summary(result, METRIC_KEYS, task.chance, time.time() - started, task="sod",
                                                 model=args.model, representation=args.representation,
                                                 synthetic=args.synthetic)
        print("summary: " + json.dumps(result["summary"]))
    if runtime.distributed:
        torch.distributed.destroy_process_group()
    return result


if __name__ == "__main__":
    sys.exit(run_main(main))
