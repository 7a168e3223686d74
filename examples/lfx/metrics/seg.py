"""Semantic segmentation metrics by the UrbanLF protocol (architecture.md §4.4, §5).

A confusion matrix at the full resolution of the center view, logits upsampled to the label, labels
never resized, 255 ignored; mIoU, mAcc, Acc and fwIoU as CMX/OAFuser compute them, CMNeXt's
absent-class rule as an option (§3.4).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from ._dist import all_reduce_sum, distributed

__all__ = ["SegMetrics"]

_ABSENT_RULES = ("nan", "zero")


class SegMetrics:
    """Confusion-matrix metrics for semantic segmentation (UrbanLF: mIoU, mAcc, Acc; also fwIoU).

    Rows of the confusion matrix are ground-truth classes, columns predicted classes. A class is
    *absent* for IoU when it has neither a GT nor a predicted pixel (0/0), and for its accuracy when it
    has no GT pixel. ``absent="nan"`` (default) leaves such classes out of mIoU and mAcc (nanmean, as
    CMX and OAFuser compute it); ``absent="zero"`` counts them as 0 in a mean over all classes, as
    CMNeXt's ``Metrics`` does. A class predicted but absent from the GT has IoU 0 under both rules.

    Args:
        num_classes: K, the number of classes; valid label values are 0..K-1.
        ignore_index: label value left out of every count (UrbanLF: 255).
        absent: default rule for absent classes, ``"nan"`` or ``"zero"``.
        device: where the (K, K) int64 confusion matrix lives. ``None``: it follows the inputs.

    Raises:
        ValueError: ``num_classes`` < 1 or an unknown ``absent`` rule.

    Example:
        >>> m = SegMetrics(3)
        >>> m.update(torch.tensor([[[0, 1], [2, 2]]]), torch.tensor([[[0, 1], [2, 255]]]))
        >>> m.compute()["mIoU"]
        100.0
    """

    def __init__(
        self,
        num_classes: int,
        ignore_index: int = 255,
        *,
        absent: str = "nan",
        device: torch.device | str | None = None,
    ) -> None:
        if isinstance(num_classes, bool) or not isinstance(num_classes, int) or num_classes < 1:
            raise ValueError(f"num_classes must be a positive int, got {num_classes!r}")
        _check_absent(absent)
        self.num_classes = num_classes
        self.ignore_index = int(ignore_index)
        self.absent = absent
        self._device = None if device is None else torch.device(device)
        self.reset()

    def reset(self) -> None:
        """Zero the confusion matrix (call before each evaluation pass)."""
        k = self.num_classes
        self.confusion = torch.zeros(k, k, dtype=torch.int64, device=self._device or "cpu")
        self._reduced = False

    @torch.no_grad()
    def update(self, pred: Tensor, target: Tensor) -> None:
        """Add a batch to the confusion matrix.

        Args:
            pred: class ids ``(b, h, w)`` (integer dtype), or logits ``(b, k, h', w')`` (floating) at any
                size: they are upsampled bilinearly (``align_corners=False``) to the label's size before
                the argmax, so labels are never resized.
            target: labels ``(b, h, w)``, integer dtype, values in ``[0, k)`` or ``ignore_index``.

        Raises:
            TypeError: non-tensor inputs, or a dtype that does not match the layout.
            ValueError: shape mismatch, or label / class-id values outside ``[0, k)`` (and not the
                ignore index); the message lists the values found. Nothing is counted then.
        """
        if not isinstance(pred, Tensor) or not isinstance(target, Tensor):
            raise TypeError(
                f"pred and target must be torch tensors, got {type(pred).__name__}, {type(target).__name__}"
            )
        if target.dim() != 3:
            raise ValueError(f"target must be (b, h, w) labels, got shape {tuple(target.shape)}")
        if target.is_floating_point() or target.dtype == torch.bool or target.is_complex():
            raise TypeError(f"target must hold integer class ids (int64), got dtype {target.dtype}")
        device = self._device or target.device
        target = target.to(device)
        pred = pred.to(device)
        k = self.num_classes
        if pred.dim() == 4:
            if not pred.is_floating_point():
                raise TypeError(
                    f"4-d pred is read as logits (b, k, h, w) and must be floating, got {pred.dtype}"
                )
            if pred.shape[0] != target.shape[0] or pred.shape[1] != k:
                raise ValueError(
                    f"logits must be (b, {k}, h, w) with b = {target.shape[0]} (target's batch), "
                    f"got shape {tuple(pred.shape)}"
                )
            if pred.shape[-2:] != target.shape[-2:]:
                pred = F.interpolate(
                    pred.float(), size=target.shape[-2:], mode="bilinear", align_corners=False
                )
            pred = pred.argmax(dim=1)
        elif pred.dim() == 3:
            if pred.is_floating_point() or pred.dtype == torch.bool:
                raise TypeError(
                    f"3-d pred is read as class ids (b, h, w) and must be integer, got {pred.dtype}"
                )
            if pred.shape != target.shape:
                raise ValueError(
                    f"pred class ids {tuple(pred.shape)} and target {tuple(target.shape)} differ in shape; "
                    "pass logits (b, k, h, w) to have them upsampled to the label's size"
                )
            _check_ids(pred, k, None, "pred")
        else:
            raise ValueError(
                f"pred must be class ids (b, h, w) or logits (b, k, h, w), got shape {tuple(pred.shape)}"
            )
        _check_ids(target, k, self.ignore_index, "target")
        if self.confusion.device != device:
            self.confusion = self.confusion.to(device)

        keep = target != self.ignore_index
        # one bincount over the flattened (gt, pred) pair index builds the whole matrix
        pairs = target[keep].long() * k + pred[keep].long()
        self.confusion += torch.bincount(pairs, minlength=k * k).view(k, k)

    def all_reduce(self) -> SegMetrics:
        """Sum the confusion matrix over all ``torch.distributed`` processes (no-op when not initialised).

        Call it once, after the last :meth:`update` and before :meth:`compute`, on every rank.

        Raises:
            RuntimeError: called twice without :meth:`reset` (that would count every pixel again).
        """
        if distributed():
            if self._reduced:
                raise RuntimeError("all_reduce() was already called; call reset() before the next evaluation")
            self.confusion = all_reduce_sum(self.confusion)
            self._reduced = True
        return self

    sync = all_reduce

    def compute(self, absent: str | None = None) -> dict[str, float | list[float]]:
        """Metrics from the accumulated confusion matrix, all in percent.

        Args:
            absent: ``"nan"`` or ``"zero"``, overriding the constructor's rule for this call.

        Returns:
            ``mIoU``, ``mAcc``, ``Acc`` (overall pixel accuracy), ``fwIoU`` (frequency-weighted IoU over
            the GT classes present) as floats, and per-class ``IoU`` and ``class_acc`` lists of K floats
            (NaN for absent classes under ``"nan"``, 0 under ``"zero"``).

        Raises:
            ValueError: an unknown ``absent`` rule.
            RuntimeError: no labelled pixel has been counted.
        """
        rule = self.absent if absent is None else absent
        _check_absent(rule)
        hist = self.confusion.detach().cpu().double()
        total = hist.sum()
        if total == 0:
            raise RuntimeError("SegMetrics.compute() before any labelled (non-ignored) pixel was counted")
        tp = hist.diag()
        gt_count = hist.sum(dim=1)
        pred_count = hist.sum(dim=0)
        iou = tp / (gt_count + pred_count - tp)  # 0/0 = NaN marks an absent class
        class_acc = tp / gt_count
        freq = gt_count / total
        fw_iou = (freq[gt_count > 0] * iou[gt_count > 0]).sum()
        if rule == "zero":
            iou, class_acc = iou.nan_to_num(0.0), class_acc.nan_to_num(0.0)
        return {
            "mIoU": 100 * iou.nanmean().item(),
            "mAcc": 100 * class_acc.nanmean().item(),
            "Acc": 100 * (tp.sum() / total).item(),
            "fwIoU": 100 * fw_iou.item(),
            "IoU": (100 * iou).tolist(),
            "class_acc": (100 * class_acc).tolist(),
        }

    def __repr__(self) -> str:
        return f"SegMetrics(num_classes={self.num_classes}, ignore_index={self.ignore_index}, absent={self.absent!r})"


def _check_absent(absent: str) -> None:
    if absent not in _ABSENT_RULES:
        raise ValueError(f"absent must be one of {_ABSENT_RULES}, got {absent!r}")


def _check_ids(ids: Tensor, k: int, ignore_index: int | None, name: str) -> None:
    bad = (ids < 0) | (ids >= k)
    if ignore_index is not None:
        bad &= ids != ignore_index
    if bad.any():
        found = torch.unique(ids[bad])
        shown = ", ".join(str(v) for v in found[:10].tolist()) + (", ..." if found.numel() > 10 else "")
        allowed = f"[0, {k})" + ("" if ignore_index is None else f" or the ignore index {ignore_index}")
        raise ValueError(
            f"{name} holds values outside {allowed}: found {shown}"
            + ("; remap dataset ids first (UrbanLF: id - 1, {0, 255} -> 255)" if name == "target" else "")
        )
