"""Evaluation metrics of the LFX examples: UrbanLF segmentation and DUTLF-V2 salient object detection.

- :class:`SegMetrics` follows the UrbanLF protocol (architecture.md §4.4, §5): a confusion matrix at the
  full resolution of the center view, logits upsampled to the label, labels never resized, 255 ignored;
  mIoU, mAcc, Acc and fwIoU as CMX/OAFuser compute them, CMNeXt's absent-class rule as an option (§3.4).
- :class:`SODMetrics` computes MAE, S-measure (α = 0.5), E-measure and F-measure (β² = 0.3) with
  max/mean/adaptive variants, with the definitions of pysodmetrics 1.6.2 (architecture.md §6.2), at
  the GT's native size. The 256-threshold curves come from one cumulative histogram per image.

Both accumulate sums only, so :meth:`all_reduce` over ``torch.distributed`` gives the numbers of a
single-process run.
"""

from .seg import SegMetrics
from .sod import SODMetrics, prepare_sod_prediction

__all__ = ["SODMetrics", "SegMetrics", "prepare_sod_prediction"]
