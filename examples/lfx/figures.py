"""PNG figures of the training scripts (matplotlib, Agg backend): predictions beside ground truth, and
the FoP angular markers Phi per stage and auxiliary view (the LFX paper's Fig. 2)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # headless: no display on training machines

import matplotlib.pyplot as plt
import numpy as np
from torch import Tensor

from .data import IMAGENET_MEAN, IMAGENET_STD

__all__ = ["label_colours", "save_marker_figure", "save_prediction_figure", "to_image"]


def to_image(view: Tensor) -> np.ndarray:
    """A normalised view ``(3, H, W)`` back to a displayable ``(H, W, 3)`` array in [0, 1]."""
    x = view.detach().float().cpu().numpy()
    if x.min() < 0 or x.max() > 1:  # ImageNet-standardised (the loaders' default)
        x = x * np.array(IMAGENET_STD)[:, None, None] + np.array(IMAGENET_MEAN)[:, None, None]
    return np.clip(x.transpose(1, 2, 0), 0, 1)


def label_colours(labels: np.ndarray, num_classes: int, ignore_index: int = 255) -> np.ndarray:
    """Class ids ``(H, W)`` as RGB ``(H, W, 3)``: tab20 colours per class, ignored pixels black."""
    cmap = plt.get_cmap("tab20" if num_classes > 10 else "tab10")
    rgb = cmap(np.clip(labels, 0, num_classes - 1) % cmap.N)[..., :3]
    rgb[labels == ignore_index] = 0
    return rgb


def save_prediction_figure(
    path: Path,
    images: Sequence[Tensor],
    targets: Sequence[np.ndarray],
    preds: Sequence[np.ndarray],
    *,
    task: str,
    num_classes: int = 1,
    names: Sequence[str] | None = None,
) -> Path:
    """One row per sample: the center view, the ground truth and the prediction.

    Args:
        path: the PNG to write.
        images: center views ``(3, H, W)``.
        targets: labels ``(H, W)`` (class ids, 255 ignored) for ``"seg"``, masks in {0, 1} for ``"sod"``.
        preds: class ids (``"seg"``) or saliency in [0, 1] (``"sod"``), ``(H, W)``, the targets' size.
        task: ``"seg"`` or ``"sod"``.
        num_classes: classes of the colour map (``"seg"``).
        names: sample names for the row titles.

    Returns:
        ``path``.
    """
    n = len(images)
    fig, axes = plt.subplots(n, 3, figsize=(7.5, 2.5 * n), squeeze=False)
    for i in range(n):
        if task == "seg":
            shown = [to_image(images[i]), label_colours(targets[i], num_classes), label_colours(preds[i], num_classes)]
            kwargs = [{}, {}, {}]
        else:
            shown = [to_image(images[i]), targets[i], preds[i]]
            kwargs = [{}, {"cmap": "gray", "vmin": 0, "vmax": 1}, {"cmap": "gray", "vmin": 0, "vmax": 1}]
        for j, (img, title) in enumerate(zip(shown, ("center view", "ground truth", "prediction"))):
            axes[i, j].imshow(img, interpolation="nearest", **kwargs[j])
            axes[i, j].set_title(f"{names[i]}: {title}" if names and j == 0 else title, fontsize=8)
            axes[i, j].axis("off")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return Path(path)


def save_marker_figure(path: Path, markers: Sequence[Tensor | None], image: Tensor | None = None) -> Path:
    """The angular markers Phi of one sample: one row per stage with FoP-ASM, one panel per auxiliary view.

    Args:
        path: the PNG to write.
        markers: per stage ``(S-1, 1 or 2, h_k, w_k)`` or None (no block / no marker at that stage);
            two channels (``merge="cat"``) are shown summed, which is the ``"add"`` marker.
        image: the center view ``(3, H, W)``, drawn first for reference.

    Returns:
        ``path``.

    Raises:
        ValueError: no stage has a marker.
    """
    rows = [(k, m) for k, m in enumerate(markers) if m is not None]
    if not rows:
        raise ValueError("no stage has an angular marker (FoP-ASM off, or marker=False): nothing to draw")
    cols = max(m.shape[0] for _, m in rows) + (image is not None)
    fig, axes = plt.subplots(len(rows), cols, figsize=(2.0 * cols, 2.0 * len(rows)), squeeze=False)
    for r, (k, m) in enumerate(rows):
        maps = m.detach().float().sum(dim=1).cpu().numpy()  # (S-1, h, w)
        offset = 0
        if image is not None:
            axes[r, 0].imshow(to_image(image))
            axes[r, 0].set_title("center", fontsize=8)
            axes[r, 0].axis("off")
            offset = 1
        for j in range(cols - offset):
            ax = axes[r, j + offset]
            ax.axis("off")
            if j < maps.shape[0]:
                ax.imshow(maps[j], cmap="viridis")
                ax.set_title(f"stage {k + 1}, view {j + 1}", fontsize=8)
    fig.suptitle("FoP angular markers Phi", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return Path(path)


def save_model_markers(model: object, views: Tensor, path: Path) -> Path | None:
    """Draw the angular markers Phi a model computes for one sample ``views`` (S, 3, H, W), if it has any.

    Returns the PNG's path, or None for a model without FoP markers (CMNeXt, MiT alone).
    """
    if not hasattr(model, "angular_markers"):
        return None
    markers = model.angular_markers(views[None])
    if all(m is None for m in markers):
        return None
    return save_marker_figure(path, [None if m is None else m[0].cpu() for m in markers], views[0].cpu())
