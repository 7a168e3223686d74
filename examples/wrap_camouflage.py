"""Evidence that fopasm.wrap delivers light-field information: camouflaged objects on synthetic light fields.

In ``lfx.synthetic``'s camouflage scenes every layer shows one shared texture, so the center view
alone carries nothing about the objects; only parallax between views reveals them. The same backbone
(timm ``pvt_v2_b0``, random init, trained from scratch) and the same light decoder are trained twice:
on the center view alone, and wrapped with ``fopasm.wrap`` (5 views: the center and its 4 cross
neighbours of a 3x3 grid, ``aux_path="shared"`` by default, the default zero-initialised fusion) with the
decoder on ``.center``. Reported: foreground IoU on held-out scenes (intersection and union summed
over the test set, threshold 0.5).

Run from the repository root::

    python examples/wrap_camouflage.py --seeds 0 1 --steps 300

The scenes use a stronger depth contrast than the renderer's default (objects 3-4.5 px/view in front of
a background at +0.5-1 px/view, see ``--disparity-gap``): at the renderer's default (1.5-2.5 px/view,
background sign random) neither model learns the task within a few CPU minutes.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import timm
import torch
import torch.nn.functional as F
from torch import nn

sys.path.insert(0, str(Path(__file__).resolve().parent))
from lfx.synthetic import render, sample_scene

from fopasm.adapters import adapter_parameter_counts
from fopasm.wrap import wrap

CROSS = [(1, 1), (0, 1), (2, 1), (1, 0), (1, 2)]  # center first, then its 4 neighbours in a 3x3 grid


def make_data(n: int, seed: int, size: int, **scene: object) -> tuple[torch.Tensor, torch.Tensor]:
    """``n`` camouflage scenes: views (n, 5, 3, size, size) and foreground masks (n, 1, size, size)."""
    rng = np.random.default_rng(seed)
    views, masks = [], []
    for _ in range(n):
        lf = render(sample_scene(rng, (size, size), camouflage=True, **scene), angular=(3, 3))
        views.append(torch.stack([lf.views[u, v] for u, v in CROSS]))
        masks.append(lf.mask[None].float())
    return torch.stack(views), torch.stack(masks)


class Decoder(nn.Module):
    """A light all-MLP decoder: 1x1 projections of the four maps, upsampled to stride 4, summed, one logit."""

    def __init__(self, channels: list[int], dim: int = 32) -> None:
        super().__init__()
        self.proj = nn.ModuleList(nn.Conv2d(c, dim, 1) for c in channels)
        self.out = nn.Sequential(nn.BatchNorm2d(dim), nn.ReLU(), nn.Conv2d(dim, 1, 1))

    def forward(self, feats: list[torch.Tensor], size: tuple[int, int]) -> torch.Tensor:
        top = feats[0].shape[-2:]
        x = sum(F.interpolate(p(f), size=top, mode="bilinear", align_corners=False) for p, f in zip(self.proj, feats))
        return F.interpolate(self.out(x), size=size, mode="bilinear", align_corners=False)


class CenterOnly(nn.Module):
    """The baseline: the backbone's four maps of the center view."""

    def __init__(self, backbone: nn.Module) -> None:
        super().__init__()
        self.backbone = backbone

    def forward(self, views: torch.Tensor) -> tuple[list[torch.Tensor], torch.Tensor]:
        return self.backbone(views[:, 0]), views.new_zeros(())


class MeanFusion(nn.Module):
    """Diagnostic fusion without parameters: the center plus the auxiliary views' mean (unit gain)."""

    def forward(self, center: torch.Tensor, aux: torch.Tensor) -> torch.Tensor:
        return center + aux.mean(dim=1)


class Wrapped(nn.Module):
    def __init__(self, backbone: nn.Module, fusion: str, aux_path: str) -> None:
        super().__init__()
        fuse = (lambda c: MeanFusion()) if fusion == "mean" else fusion
        self.lf = wrap(backbone, num_views=len(CROSS), aux_path=aux_path, fusion=fuse)

    def forward(self, views: torch.Tensor) -> tuple[list[torch.Tensor], torch.Tensor]:
        out = self.lf(views)
        return out.center, out.reg_loss


def soft_dice(logits: torch.Tensor, masks: torch.Tensor) -> torch.Tensor:
    """1 - soft Dice: keeps the minority foreground from being predicted away early in training."""
    p = logits.sigmoid()
    return 1 - (2 * (p * masks).sum() + 1) / (p.sum() + masks.sum() + 1)


def iou(logits: torch.Tensor, masks: torch.Tensor) -> float:
    pred, gt = logits > 0, masks > 0.5
    return float((pred & gt).sum() / (pred | gt).sum().clamp(min=1))


def run(kind: str, seed: int, data, args) -> dict:
    torch.manual_seed(seed)
    backbone = timm.create_model("pvt_v2_b0", features_only=True)
    encoder = Wrapped(backbone, args.fusion, args.aux_path) if kind == "wrapped" else CenterOnly(backbone)
    decoder = Decoder(backbone.feature_info.channels())
    params = list(encoder.parameters()) + list(decoder.parameters())
    optim = torch.optim.AdamW(params, lr=args.lr, weight_decay=1e-4)
    (xtr, ytr), (xte, yte) = data
    gen = torch.Generator().manual_seed(seed)
    start = time.perf_counter()
    encoder.train(), decoder.train()
    for _ in range(args.steps):
        idx = torch.randint(len(xtr), (args.batch,), generator=gen)
        feats, reg = encoder(xtr[idx])
        logits = decoder(feats, xtr.shape[-2:])
        loss = F.binary_cross_entropy_with_logits(logits, ytr[idx]) + soft_dice(logits, ytr[idx]) + reg
        optim.zero_grad(set_to_none=True)
        loss.backward()
        optim.step()
    train_s = time.perf_counter() - start
    encoder.eval(), decoder.eval()
    with torch.no_grad():
        logits = torch.cat([decoder(encoder(xte[i:i + 16])[0], xte.shape[-2:]) for i in range(0, len(xte), 16)])
    result = {"kind": kind, "seed": seed, "steps": args.steps, "fusion": args.fusion, "aux_path": args.aux_path, "iou": iou(logits, yte), "train_s": round(train_s, 1)}
    if kind == "wrapped":
        result.update({f"{k}_params": v for k, v in adapter_parameter_counts(encoder.lf).items()})
    return result


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--batch", type=int, default=8)
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--fusion", default="light", help="light, full, none (fopasm.wrap) or mean (diagnostic)")
    parser.add_argument("--aux-path", default="shared", choices=["downsample", "shared"])
    parser.add_argument("--kinds", nargs="+", default=["center-only", "wrapped"])
    parser.add_argument("--size", type=int, default=64)
    parser.add_argument("--train", type=int, default=256)
    parser.add_argument("--test", type=int, default=64)
    parser.add_argument("--disparity-gap", type=float, nargs=2, default=(3.0, 4.5),
                        help="how much nearer the objects are than the background, px/view (renderer default 1.5 2.5)")
    parser.add_argument("--background-disparity", type=float, nargs=2, default=(0.5, 1.0),
                        help="|disparity| of the background, px/view (renderer default 1.0 1.5)")
    parser.add_argument("--background-sign", type=float, default=1.0,
                        help="+1 or -1 fixes the background's sign; 0 draws it at random (renderer default)")
    args = parser.parse_args(argv)
    scene = {"disparity_gap": tuple(args.disparity_gap), "background_disparity": tuple(args.background_disparity),
             "background_sign": args.background_sign or None}
    torch.set_num_threads(1)
    results = []
    for seed in args.seeds:
        # scenes depend on the seed too: a different training set and test set per seed
        data = (make_data(args.train, 1000 + seed, args.size, **scene),
                make_data(args.test, 2000 + seed, args.size, **scene))
        fg = float(data[1][1].mean())
        for kind in args.kinds:
            r = run(kind, seed, data, args) | {"test_foreground_fraction": round(fg, 3)}
            print(json.dumps(r), flush=True)
            results.append(r)
    for kind in args.kinds:
        ious = [r["iou"] for r in results if r["kind"] == kind]
        print(f"{kind:12s} foreground IoU: " + ", ".join(f"{v:.3f}" for v in ious) + f"  (mean {np.mean(ious):.3f})")


if __name__ == "__main__":
    main()
