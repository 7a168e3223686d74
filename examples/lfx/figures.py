"""PNG figures of the training scripts (matplotlib, Agg backend), made to be read without the code:

- predictions: per sample the center view, what one auxiliary view adds (its difference to the center,
  where a camouflaged object's edges show), the ground truth and the prediction, with a class legend;
- angular markers: Phi of one auxiliary view at every stage, upsampled to the image, with the
  ground-truth outline over it and a colour bar (the LFX paper's Fig. 2, on one's own data);
- training curves: task loss and reg_loss per epoch, and the validation metric per evaluation beside
  the all-background level.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # headless: no display on training machines

import matplotlib.pyplot as plt
import matplotlib.ticker
import numpy as np
import torch
import torch.nn.functional as F
from matplotlib.patches import Patch
from torch import Tensor

from .data import IMAGENET_MEAN, IMAGENET_STD

__all__ = [
    "label_colours",
    "save_curves_figure",
    "save_marker_figure",
    "save_model_markers",
    "save_prediction_figure",
    "to_image",
]

PANEL_INCH = 2.0  # at 100 dpi every panel is 200 px a side or more, whatever the sample size
DPI = 100


def to_image(view: Tensor) -> np.ndarray:
    """A normalised view ``(3, H, W)`` back to a displayable ``(H, W, 3)`` array in [0, 1]."""
    x = view.detach().float().cpu().numpy()
    if x.min() < 0 or x.max() > 1:  # ImageNet-standardised (the loaders' default)
        x = x * np.array(IMAGENET_STD)[:, None, None] + np.array(IMAGENET_MEAN)[:, None, None]
    return np.clip(x.transpose(1, 2, 0), 0, 1)


def _cmap(num_classes: int):
    return plt.get_cmap("tab20" if num_classes > 10 else "tab10")


def label_colours(labels: np.ndarray, num_classes: int, ignore_index: int = 255) -> np.ndarray:
    """Class ids ``(H, W)`` as RGB ``(H, W, 3)``: tab10/tab20 colours per class, ignored pixels black."""
    cmap = _cmap(num_classes)
    rgb = cmap(np.clip(labels, 0, num_classes - 1) % cmap.N)[..., :3]
    rgb[labels == ignore_index] = 0
    return rgb


def view_difference(center: Tensor, view: Tensor) -> np.ndarray:
    """``|view - center|`` averaged over RGB, ``(H, W)`` in [0, 1], in image space (normalisation undone)."""
    return np.abs(to_image(view) - to_image(center)).mean(axis=2)


def _outline(ax, target: np.ndarray, colour: str = "white") -> None:
    """Draw the boundary of every labelled non-background region of ``target`` (class ids or a 0/1 mask)."""
    fg = ((target > 0) & (target != 255)).astype(float)
    if 0 < fg.sum() < fg.size:
        ax.contour(fg, levels=[0.5], colors=colour, linewidths=1.2)


def save_prediction_figure(
    path: Path,
    images: Sequence[Tensor],
    targets: Sequence[np.ndarray],
    preds: Sequence[np.ndarray],
    *,
    task: str,
    num_classes: int = 1,
    class_names: Sequence[str] | None = None,
    diffs: Sequence[np.ndarray] | None = None,
    diff_title: str = "aux view - center",
    names: Sequence[str] | None = None,
    title: str | None = None,
) -> Path:
    """One row per sample: the center view, ``|aux - center|`` (if given), the ground truth, the prediction.

    Args:
        path: the PNG to write.
        images: center views ``(3, H, W)``.
        targets: labels ``(H, W)`` (class ids, 255 ignored) for ``"seg"``, masks in {0, 1} for ``"sod"``.
        preds: class ids (``"seg"``) or saliency in [0, 1] (``"sod"``), ``(H, W)``, the targets' size.
        task: ``"seg"`` or ``"sod"``.
        num_classes: classes of the colour map (``"seg"``).
        class_names: names for the legend (``"seg"``); default ``class 0..``.
        diffs: per sample ``|aux view - center|`` ``(H, W)`` (see :func:`view_difference`).
        diff_title: the column title of ``diffs``.
        names: sample names for the row titles.
        title: the figure's title.

    Returns:
        ``path``.
    """
    n = len(images)
    cols = 4 if diffs is not None else 3
    fig, axes = plt.subplots(n, cols, figsize=(PANEL_INCH * cols, PANEL_INCH * n + 0.9), squeeze=False)
    for i in range(n):
        shown = [(to_image(images[i]), "center view", {})]
        if diffs is not None:
            shown.append((diffs[i], diff_title, {"cmap": "magma", "vmin": 0, "vmax": max(float(diffs[i].max()), 1e-6)}))
        if task == "seg":
            shown += [(label_colours(targets[i], num_classes), "ground truth", {}),
                      (label_colours(preds[i], num_classes), "prediction", {})]
        else:
            gray = {"cmap": "gray", "vmin": 0, "vmax": 1}
            shown += [(targets[i], "ground truth", gray), (preds[i], "prediction (saliency)", gray)]
        for j, (img, col_title, kwargs) in enumerate(shown):
            ax = axes[i, j]
            ax.imshow(img, interpolation="nearest", **kwargs)
            ax.set_title(f"{names[i]}: {col_title}" if names and j == 0 else col_title, fontsize=8)
            ax.axis("off")
    if task == "seg":
        labels = class_names or [f"class {k}" for k in range(num_classes)]
        cmap = _cmap(num_classes)
        handles = [Patch(color=cmap(k % cmap.N), label=f"{k}: {labels[k]}") for k in range(num_classes)]
        fig.legend(handles=handles, loc="lower center", ncol=min(num_classes, 4), fontsize=8, frameon=False)
    if title:
        fig.suptitle(title, fontsize=9)
    fig.tight_layout(rect=(0, 0.6 / (PANEL_INCH * n + 0.9) if task == "seg" else 0, 1, 1))
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return Path(path)


def save_marker_figure(
    path: Path,
    markers: Sequence[Tensor | None],
    image: Tensor,
    target: np.ndarray | None = None,
    *,
    view_name: str = "aux view 1",
) -> Path:
    """Phi of one auxiliary view at every stage with FoP-ASM, upsampled to the image, with the outline.

    Args:
        path: the PNG to write.
        markers: per stage ``(1 or 2, h_k, w_k)`` for the chosen view, or None (no block / no marker at
            that stage); two channels (``merge="cat"``) are shown summed, which is the ``"add"`` marker.
        image: the center view ``(3, H, W)``, drawn first.
        target: the ground truth ``(H, W)`` whose outline is drawn over every panel.
        view_name: which auxiliary view the markers are of (the column titles).

    Returns:
        ``path``.

    Raises:
        ValueError: no stage has a marker.
    """
    rows = [(k, m) for k, m in enumerate(markers) if m is not None]
    if not rows:
        raise ValueError("no stage has an angular marker (FoP-ASM off, or marker=False): nothing to draw")
    h, w = image.shape[-2:]
    cols = 1 + len(rows)
    fig, axes = plt.subplots(1, cols, figsize=(PANEL_INCH * cols + 0.4 * len(rows), PANEL_INCH + 0.6), squeeze=False)
    axes = axes[0]
    axes[0].imshow(to_image(image))
    if target is not None:
        _outline(axes[0], target)
    axes[0].set_title("center view + object outline", fontsize=8)
    axes[0].axis("off")
    for ax, (k, m) in zip(axes[1:], rows):
        phi = m.detach().float().sum(dim=0, keepdim=True)[None].cpu()  # (1, 1, h_k, w_k)
        up = F.interpolate(phi, size=(h, w), mode="bilinear", align_corners=False)[0, 0].numpy()
        shown = ax.imshow(up, cmap="viridis")
        if target is not None:
            _outline(ax, target)
        ax.set_title(f"stage {k + 1} ({m.shape[-2]}x{m.shape[-1]})", fontsize=8)
        ax.axis("off")
        fig.colorbar(shown, ax=ax, fraction=0.046, pad=0.03).ax.tick_params(labelsize=6)
    fig.suptitle(f"FoP angular marker Phi of {view_name}, upsampled to the image; white: ground-truth outline",
                 fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return Path(path)


@torch.no_grad()
def save_model_markers(
    model: object, views: Tensor, path: Path, target: np.ndarray | None = None, view: int = 0,
    view_name: str | None = None,
) -> Path | None:
    """Draw the angular markers Phi a model computes for one sample ``views`` (S, 3, H, W), if it has any.

    Args:
        view: which auxiliary view (0-based among the S - 1).

    Returns the PNG's path, or None for a model without FoP markers (CMNeXt, MiT alone).
    """
    if not hasattr(model, "angular_markers"):
        return None
    markers = model.angular_markers(views[None])
    if all(m is None for m in markers):
        return None
    return save_marker_figure(path, [None if m is None else m[0, view].cpu() for m in markers], views[0].cpu(),
                              target, view_name=view_name or f"aux view {view + 1}")


def read_metrics(path: Path) -> list[dict]:
    """The records of a ``metrics.jsonl``; the last record per epoch counts (a resumed epoch is rewritten)."""
    by_epoch: dict[int, dict] = {}
    for line in Path(path).read_text().splitlines():
        if line.strip():
            rec = json.loads(line)
            by_epoch[rec["epoch"]] = rec
    return [by_epoch[e] for e in sorted(by_epoch)]


def save_curves_figure(
    path: Path, records: Sequence[dict], metrics: Sequence[str], chance: dict[str, float] | None = None,
    *, split: str = "validation", title: str | None = None,
) -> Path:
    """Training curves: task loss and reg_loss per epoch; each validation metric per evaluation.

    Args:
        path: the PNG to write.
        records: ``metrics.jsonl`` records (see :func:`read_metrics`).
        metrics: the validation metrics to plot, one panel each (e.g. ``["mIoU"]`` or ``["MAE", "maxF"]``).
        chance: ``{"chance_<metric>": value}``: the all-background level, drawn as a dashed line.
        split: the evaluated split's name, for the legend (``"validation"``, ``"test"``).
        title: the figure's title.

    Returns:
        ``path``.
    """
    cols = 1 + len(metrics)
    fig, axes = plt.subplots(1, cols, figsize=(3.4 * cols, 2.8), squeeze=False)
    axes = axes[0]
    epochs = [r["epoch"] for r in records]
    axes[0].plot(epochs, [r["task_loss"] for r in records], label="task loss", color="C0")
    axes[0].plot(epochs, [r["reg_loss"] for r in records], label="reg_loss (lambda L_reg)", color="C1")
    axes[0].set_xlabel("epoch")
    axes[0].set_ylabel("training loss")
    axes[0].set_yscale("log")
    for ax in axes:
        ax.xaxis.set_major_locator(matplotlib.ticker.MaxNLocator(integer=True))
    axes[0].legend(fontsize=7)
    for ax, key in zip(axes[1:], metrics):
        pts = [(r["epoch"], r[key]) for r in records if r.get(key) is not None]
        if pts:
            ax.plot(*zip(*pts), marker="o", color="C2", label=f"{split} {key}")
        level = (chance or {}).get(f"chance_{key}")
        if level is not None:
            ax.axhline(level, color="gray", linestyle="--", label="all-background level")
        ax.set_xlabel("epoch")
        ax.set_ylabel(key)
        ax.legend(fontsize=7)
    if title:
        fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return Path(path)
