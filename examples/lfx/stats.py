"""Confidence intervals over seeds for the ablation tables: Student-t means and paired differences.

With ``n`` seeds ``x_1..x_n`` of one metric, the 95% interval of the mean is

    mean ± t_{0.975, n-1} * s / sqrt(n),      s = sample standard deviation (ddof 1)

and a row is compared with the baseline by the same interval over the per-seed differences
``d_i = row_i - baseline_i`` (a paired design: seed ``i`` of every row saw the same data order and
initialisation of the shared parts, so the seed-to-seed spread cancels in ``d_i``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple

from scipy.stats import t as student_t

__all__ = ["Interval", "mean_ci", "paired_ci"]


class Interval(NamedTuple):
    """A mean and the half-width of its confidence interval (NaN with fewer than two values)."""

    mean: float
    half_width: float
    n: int

    def format(self, digits: int = 3, signed: bool = False) -> str:
        """``"0.123 ± 0.045"`` (``"+0.010 ± 0.004"`` with ``signed``); ``"0.123"`` for one value."""
        fmt = f"{{:{'+' if signed else ''}.{digits}f}}"
        if math.isnan(self.half_width):
            return fmt.format(self.mean)
        return f"{fmt.format(self.mean)} ± {self.half_width:.{digits}f}"


def mean_ci(values: Sequence[float], confidence: float = 0.95) -> Interval:
    """The mean of ``values`` and the half-width of its two-sided Student-t interval.

    Args:
        values: one number per seed.
        confidence: the interval's coverage (0.95).

    Returns:
        :class:`Interval`; ``half_width`` is NaN for a single value (no spread to estimate).

    Raises:
        ValueError: no values, a non-finite value or a confidence outside (0, 1).

    Example:
        >>> round(mean_ci([1.0, 2.0, 3.0]).half_width, 4)  # t_{0.975,2} = 4.3027, s = 1
        2.4841
    """
    xs = [float(v) for v in values]
    if not xs:
        raise ValueError("mean_ci needs at least one value, got none")
    if not all(math.isfinite(v) for v in xs):
        raise ValueError(f"mean_ci needs finite values, got {xs}")
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")
    n = len(xs)
    mean = sum(xs) / n
    if n < 2:
        return Interval(mean, math.nan, n)
    sd = math.sqrt(sum((v - mean) ** 2 for v in xs) / (n - 1))
    return Interval(mean, float(student_t.ppf(0.5 + confidence / 2, n - 1)) * sd / math.sqrt(n), n)


def paired_ci(values: Sequence[float], baseline: Sequence[float], confidence: float = 0.95) -> Interval:
    """Mean and interval of the per-seed differences ``values[i] - baseline[i]``.

    Raises:
        ValueError: the two lists differ in length (pair them by seed first).

    Example:
        >>> round(paired_ci([0.30, 0.32], [0.28, 0.29]).mean, 4)
        0.025
    """
    if len(values) != len(baseline):
        raise ValueError(f"paired_ci needs one baseline value per value (matched seeds), got {len(values)} "
                         f"values and {len(baseline)} baseline values")
    return mean_ci([a - b for a, b in zip(values, baseline)], confidence)
