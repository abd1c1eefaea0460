"""Benchmark statistics against scipy's own one-sample t test."""

from __future__ import annotations

import math

import pytest
from scipy import stats

from prob3d_plugins.common.stats import format_interval, mean_interval, paired_difference


def test_interval_equals_scipys_t_confidence_interval():
    values = [0.3, -0.1, 0.45, 0.2, 0.05, 0.6]
    mean, half = mean_interval(values)
    ci = stats.ttest_1samp(values, 0.0).confidence_interval(0.95)
    assert mean - half == pytest.approx(ci.low) and mean + half == pytest.approx(ci.high)


def test_paired_difference_drops_undefined_pairs_and_marks_significance():
    a, b = [1.0, 2.0, float("nan"), 4.0], [0.5, 1.4, 3.0, 3.6]
    mean, half, n = paired_difference(a, b)
    assert n == 3 and mean == pytest.approx((0.5 + 0.6 + 0.4) / 3)
    assert format_interval(mean, half).endswith("*")  # all three differences are positive and close
    assert not format_interval(0.0, 1.0).endswith("*")
    assert math.isnan(mean_interval([1.0])[1]) and format_interval(1.0, float("nan")) == "+1.000"
