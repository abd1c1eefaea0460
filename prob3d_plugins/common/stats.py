"""Small statistics for benchmark tables: means with Student-t intervals, paired differences."""

from __future__ import annotations

import math
from typing import Sequence


def mean_interval(values: Sequence[float], level: float = 0.95) -> tuple[float, float]:
    """(mean, half width of the two-sided Student-t confidence interval at ``level``) of ``values``; the half width
    is NaN for fewer than two values. NaN entries are dropped."""
    from scipy.stats import t as student_t

    xs = [float(v) for v in values if v is not None and not math.isnan(float(v))]
    if not xs:
        return float("nan"), float("nan")
    mean = sum(xs) / len(xs)
    if len(xs) < 2:
        return mean, float("nan")
    sd = math.sqrt(sum((x - mean) ** 2 for x in xs) / (len(xs) - 1))
    return mean, float(student_t.ppf(0.5 + level / 2, len(xs) - 1)) * sd / math.sqrt(len(xs))


def paired_difference(a: Sequence[float], b: Sequence[float], level: float = 0.95) -> tuple[float, float, int]:
    """(mean of a - b, t-interval half width, number of pairs) over the pairs where both are defined."""
    diffs = [
        float(x) - float(y)
        for x, y in zip(a, b, strict=True)
        if x is not None and y is not None and not math.isnan(float(x)) and not math.isnan(float(y))
    ]
    mean, half = mean_interval(diffs, level)
    return mean, half, len(diffs)


def format_interval(mean: float, half: float, fmt: str = "{:+.3f}") -> str:
    """``mean [lo, hi]`` (``mean`` alone when the interval is undefined); ``*`` marks an interval without 0."""
    if math.isnan(mean):
        return "n/a"
    if math.isnan(half):
        return fmt.format(mean)
    star = "*" if (mean - half > 0 or mean + half < 0) else ""
    return f"{fmt.format(mean)} [{fmt.format(mean - half)}, {fmt.format(mean + half)}]{star}"
