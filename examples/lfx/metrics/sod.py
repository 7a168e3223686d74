"""Salient object detection metrics with the definitions of pysodmetrics 1.6.2 (architecture.md §6.2).

MAE, S-measure (α = 0.5), E-measure and F-measure (β² = 0.3) with max/mean/adaptive variants, at the
GT's native size. The 256-threshold curves come from one cumulative histogram per image.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from ._dist import all_reduce_sum, distributed

__all__ = ["SODMetrics", "prepare_sod_prediction"]

# numpy's and MATLAB's eps, the constant the SOD reference implementations add to denominators
_EPS = float(np.spacing(1))


def _to_numpy(x: Tensor | np.ndarray, name: str) -> np.ndarray:
    if isinstance(x, Tensor):
        x = x.detach().cpu()
        # numpy has no bfloat16; float16 is upcast as well so every float path is float64 below
        return (x.double() if x.is_floating_point() else x).numpy()
    if isinstance(x, np.ndarray):
        return x
    raise TypeError(f"{name} must be a numpy array or torch tensor, got {type(x).__name__}")


def _saliency(pred: np.ndarray) -> np.ndarray:
    """(h, w) uint8 0..255 or float [0, 1] map -> float64 [0, 1], min-max normalised unless constant."""
    if pred.dtype == np.bool_ or not (
        np.issubdtype(pred.dtype, np.integer) or np.issubdtype(pred.dtype, np.floating)
    ):
        raise TypeError(
            f"pred must be a uint8 (0..255) or float ([0, 1]) saliency map, got dtype {pred.dtype}"
        )
    lo, hi = pred.min(), pred.max()
    if np.issubdtype(pred.dtype, np.integer):
        if lo < 0 or hi > 255:
            raise ValueError(f"integer pred must lie in 0..255, found values in [{lo}, {hi}]")
        p = pred / 255  # MATLAB's im2double
    else:
        if not (lo >= 0 and hi <= 1):  # also catches NaN
            raise ValueError(
                f"float pred must lie in [0, 1], found values in [{lo}, {hi}]; "
                "apply a sigmoid first (prepare_sod_prediction does)"
            )
        p = pred.astype(np.float64, copy=False)
    lo, hi = p.min(), p.max()
    # MATLAB's mapminmax; a constant map is left as it is
    return (p - lo) / (hi - lo) if hi != lo else p


def _mask(gt: np.ndarray) -> np.ndarray:
    """(h, w) mask -> bool: bool as is, {0, 1} integers as is, other uint8 masks > 128, floats > 0.5."""
    if gt.dtype == np.bool_:
        return gt
    lo, hi = gt.min(), gt.max()
    if np.issubdtype(gt.dtype, np.integer):
        if lo < 0 or hi > 255:
            raise ValueError(f"integer gt must lie in 0..255 (or be 0/1), found values in [{lo}, {hi}]")
        return gt == 1 if hi <= 1 else gt > 128
    if np.issubdtype(gt.dtype, np.floating):
        if not (lo >= 0 and hi <= 1):
            raise ValueError(
                f"float gt must lie in [0, 1], found values in [{lo}, {hi}]; pass uint8 0/255 masks"
            )
        return gt > 0.5
    raise TypeError(f"gt must be a bool, integer (0/255 or 0/1) or float mask, got dtype {gt.dtype}")


def _object_score(x: np.ndarray) -> float:
    """Fan et al.'s object similarity 2·x̄ / (x̄² + 1 + σ_x + eps) with the sample std (ddof 1)."""
    mean = x.mean()
    std = x.std(ddof=1) if x.size > 1 else 0.0
    return 2 * mean / (mean * mean + 1 + std + _EPS)


def _ssim(p: np.ndarray, g: np.ndarray) -> float:
    """The S-measure's SSIM' of one quadrant (variances with an N - 1 denominator)."""
    n1 = p.size - 1 + _EPS
    mx, my = p.mean(), g.mean()
    dx, dy = p - mx, g - my
    var_x, var_y, cov = (dx * dx).sum() / n1, (dy * dy).sum() / n1, (dx * dy).sum() / n1
    num = 4 * mx * my * cov
    den = (mx * mx + my * my) * (var_x + var_y)
    if num != 0:
        return num / (den + _EPS)
    return 1.0 if den == 0 else 0.0


def _s_measure(p: np.ndarray, g: np.ndarray, n_fg: int, alpha: float) -> float:
    n = p.size
    if n_fg == 0:
        return 1 - p.mean()
    if n_fg == n:
        return p.mean()
    mu = n_fg / n
    s_object = mu * _object_score(p[g]) + (1 - mu) * _object_score(1 - p[~g])
    # split at the GT centroid, rounded, +1 as MATLAB's 1-based ranges include their end
    h, w = g.shape
    cy = int(np.round(np.arange(h) @ np.count_nonzero(g, axis=1) / n_fg)) + 1
    cx = int(np.round(np.arange(w) @ np.count_nonzero(g, axis=0) / n_fg)) + 1
    s_region = 0.0
    for rows in (slice(0, cy), slice(cy, h)):
        for cols in (slice(0, cx), slice(cx, w)):
            quad = p[rows, cols]
            # a centroid on the last row/column leaves an empty quadrant of weight 0; pysodmetrics
            # (and the MATLAB original) turn it into NaN·0 = NaN, it contributes 0 here
            if quad.size:
                s_region += quad.size / n * _ssim(quad, g[rows, cols])
    return max(0.0, alpha * s_object + (1 - alpha) * s_region)


def _e_measure(tp: np.ndarray, pos: np.ndarray, n_fg: int, n: int) -> np.ndarray:
    """Enhanced-alignment measure from counts, for any number of thresholds at once.

    With a binary map the alignment matrix takes only four values (one per TP/FP/FN/TN cell), so the
    sum over pixels is a count-weighted sum of four terms.

    Args:
        tp: (t,) predicted-positive pixels inside the GT.
        pos: (t,) predicted-positive pixels.
        n_fg: GT pixels; n: all pixels.
    """
    if n_fg == 0:
        total = n - pos
    elif n_fg == n:
        total = pos.astype(np.float64)
    else:
        fp, fn = pos - tp, n_fg - tp
        tn = n - pos - fn
        pred_fg, pred_bg = 1 - pos / n, -pos / n  # demeaned binary prediction, (t,) each
        gt_fg, gt_bg = 1 - n_fg / n, -n_fg / n
        total = 0.0
        for count, a, b in (
            (tp, pred_fg, gt_fg),
            (fp, pred_fg, gt_bg),
            (fn, pred_bg, gt_fg),
            (tn, pred_bg, gt_bg),
        ):
            align = 2 * a * b / (a * a + b * b + _EPS)
            total = total + count * (align + 1) ** 2 / 4
    return total / (n - 1 + _EPS)


def _f_measure(tp: np.ndarray, pos: np.ndarray, n_fg: int, beta2: float) -> np.ndarray:
    """F_β from counts; no predicted positive gives precision 0, a zero numerator gives F = 0."""
    precision = tp / np.where(pos == 0, 1, pos)
    recall = tp / max(n_fg, 1)
    num = (1 + beta2) * precision * recall
    return num / np.where(num == 0, 1, beta2 * precision + recall)


class SODMetrics:
    """MAE, S-measure, E-measure and F-measure over a set of images, as pysodmetrics 1.6.2 defines them.

    Per image: the map is divided by 255 (uint8) and min-max normalised unless constant, the GT
    binarised; E and F are evaluated at the 256 thresholds t = 0..255 on ``uint8(255·p)`` (p ≥ t) and
    at the adaptive threshold ``min(2·mean(p), 1)``. Over images: the curves are averaged first, then
    ``maxE``/``maxF`` are the maximum and ``meanE``/``meanF`` the mean of the mean curve; ``adpE``/
    ``adpF``, ``MAE`` and ``Sm`` are means of the per-image values.

    One deliberate difference: when the GT centroid lies on the last row or column, one S-measure
    quadrant is empty; pysodmetrics returns NaN for that image, here the empty quadrant (weight 0)
    contributes 0.

    Args:
        alpha: S-measure balance between object and region terms.
        beta2: β² of the F-measure (pysodmetrics calls it ``beta``).

    Example:
        >>> m = SODMetrics()
        >>> gt = np.zeros((8, 8), np.uint8); gt[2:6, 2:6] = 255
        >>> m.update(gt, gt)
        >>> m.compute()["MAE"], m.compute()["maxF"]
        (0.0, 1.0)
    """

    _SCALARS = ("MAE", "Sm", "adpE", "adpF")

    def __init__(self, *, alpha: float = 0.5, beta2: float = 0.3) -> None:
        if not 0 <= alpha <= 1:
            raise ValueError(f"alpha must lie in [0, 1], got {alpha}")
        if beta2 <= 0:
            raise ValueError(f"beta2 (β²) must be positive, got {beta2}")
        self.alpha, self.beta2 = float(alpha), float(beta2)
        self.reset()

    def reset(self) -> None:
        """Forget all images."""
        # [count, MAE, Sm, adpE, adpF, E curve (256), F curve (256)], sums over images
        self._state = np.zeros(5 + 2 * 256, dtype=np.float64)
        self._reduced = False

    @property
    def num_images(self) -> int:
        return int(self._state[0])

    def update(self, pred: Tensor | np.ndarray, gt: Tensor | np.ndarray) -> None:
        """Score one image.

        Args:
            pred: saliency map ``(h, w)`` at the GT's native size: uint8 0..255 or float in [0, 1]
                (tensor or array). Use :func:`prepare_sod_prediction` for network logits.
            gt: mask ``(h, w)``: uint8 0/255 (binarised with > 128 as pysodmetrics does), bool, or
                integers 0/1; float masks in [0, 1] are binarised with > 0.5.

        Raises:
            TypeError: unsupported container or dtype.
            ValueError: shapes differ or are not 2-d, fewer than 2 pixels (E divides by h·w - 1), or
                values out of range. Nothing is recorded then.
        """
        pred, gt = _to_numpy(pred, "pred"), _to_numpy(gt, "gt")
        if pred.ndim != 2 or pred.shape != gt.shape:
            raise ValueError(
                f"pred and gt must be (h, w) maps of one size, got {pred.shape} and {gt.shape}; "
                "resize predictions to the GT's native size (prepare_sod_prediction does)"
            )
        if pred.size < 2:
            raise ValueError(
                f"SOD metrics need at least 2 pixels (E-measure divides by h*w - 1), got {pred.shape}"
            )
        p, g = _saliency(pred), _mask(gt)
        n, n_fg = p.size, int(np.count_nonzero(g))

        # one histogram over (gt, level) pairs; reversed cumulative sums count p >= t for every t
        levels = (p * 255).astype(np.uint8).ravel()
        hist = np.bincount(levels + g.ravel() * np.intp(256), minlength=512)
        tp = np.cumsum(hist[:255:-1])[::-1]
        pos = tp + np.cumsum(hist[255::-1])[::-1]

        binary = p >= min(2 * p.mean(), 1.0)
        tp_adp, pos_adp = np.count_nonzero(binary & g), np.count_nonzero(binary)

        s = self._state
        s[0] += 1
        s[1] += np.abs(p - g).mean()
        s[2] += _s_measure(p, g, n_fg, self.alpha)
        s[3] += _e_measure(np.asarray(tp_adp), np.asarray(pos_adp), n_fg, n)
        s[4] += _f_measure(np.asarray(tp_adp), np.asarray(pos_adp), n_fg, self.beta2)
        s[5:261] += _e_measure(tp, pos, n_fg, n)
        s[261:] += _f_measure(tp, pos, n_fg, self.beta2)

    def all_reduce(self) -> SODMetrics:
        """Sum the accumulated statistics over all ``torch.distributed`` processes (no-op otherwise).

        Raises:
            RuntimeError: called twice without :meth:`reset`.
        """
        if distributed():
            if self._reduced:
                raise RuntimeError("all_reduce() was already called; call reset() before the next evaluation")
            self._state = all_reduce_sum(torch.from_numpy(self._state.copy())).numpy()
            self._reduced = True
        return self

    sync = all_reduce

    def curves(self) -> dict[str, np.ndarray]:
        """Mean E- and F-measure curves over images, ``(256,)`` each, indexed by the threshold 0..255."""
        count = self._check_images()
        return {"E": self._state[5:261] / count, "F": self._state[261:] / count}

    def compute(self) -> dict[str, float]:
        """``MAE``, ``Sm``, ``maxE``, ``meanE``, ``adpE``, ``maxF``, ``meanF``, ``adpF`` as fractions in [0, 1].

        Raises:
            RuntimeError: no image has been scored.
        """
        count = self._check_images()
        out = {name: float(v / count) for name, v in zip(self._SCALARS, self._state[1:5])}
        for name, curve in self.curves().items():
            out[f"max{name}"], out[f"mean{name}"] = float(curve.max()), float(curve.mean())
        return {k: out[k] for k in ("MAE", "Sm", "maxE", "meanE", "adpE", "maxF", "meanF", "adpF")}

    def _check_images(self) -> float:
        if self._state[0] == 0:
            raise RuntimeError("SODMetrics: no image scored yet; call update(pred, gt) first")
        return self._state[0]

    def __repr__(self) -> str:
        return f"SODMetrics(alpha={self.alpha}, beta2={self.beta2}, num_images={self.num_images})"


@torch.no_grad()
def prepare_sod_prediction(logits: Tensor, gt_size: tuple[int, int], *, as_uint8: bool = False) -> Tensor:
    """Turn one image's saliency logits into the map :class:`SODMetrics` expects, at the GT's size.

    The logits are upsampled bilinearly (``align_corners=False``) to ``gt_size`` and then passed
    through a sigmoid, as common SOD test scripts do.

    Args:
        logits: ``(1, 1, h, w)``, ``(1, h, w)`` or ``(h, w)`` floating logits.
        gt_size: ``(H, W)`` of the ground-truth mask.
        as_uint8: return ``round(255·p)`` as uint8, as if the map had been saved to PNG.

    Returns:
        ``(H, W)`` float32 map in [0, 1] (or uint8), on the logits' device.

    Raises:
        TypeError: non-tensor or non-floating logits.
        ValueError: a batch or channel other than 1, or a bad ``gt_size``.

    Example:
        >>> prepare_sod_prediction(torch.zeros(1, 1, 4, 4), (6, 8)).shape
        torch.Size([6, 8])
    """
    if not isinstance(logits, Tensor) or not logits.is_floating_point():
        raise TypeError(
            f"logits must be a floating torch tensor, got {getattr(logits, 'dtype', type(logits).__name__)}"
        )
    if logits.dim() not in (2, 3, 4) or any(d != 1 for d in logits.shape[:-2]):
        raise ValueError(
            f"logits must be one map (1, 1, h, w), (1, h, w) or (h, w), got shape {tuple(logits.shape)}"
        )
    size = tuple(int(v) for v in gt_size)
    if len(size) != 2 or min(size) < 1:
        raise ValueError(f"gt_size must be (H, W) with positive sides, got {gt_size!r}")
    x = logits.reshape(1, 1, *logits.shape[-2:]).float()
    if x.shape[-2:] != size:
        x = F.interpolate(x, size=size, mode="bilinear", align_corners=False)
    p = x.sigmoid()[0, 0]
    return torch.round(p * 255).to(torch.uint8) if as_uint8 else p
