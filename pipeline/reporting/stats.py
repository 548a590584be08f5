"""The statistics behind the report: means with t intervals, and paired t-tests."""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from scipy import stats

__all__ = ["MIN_TEST_N", "Estimate", "mean_ci", "paired", "stars"]

MIN_TEST_N = 3
"""Fewest pairs a paired test is run on; below it the report says that no test was run."""


class Estimate(NamedTuple):
    """A mean with its two-sided confidence interval and, for differences, a paired test."""

    mean: float
    low: float
    high: float
    n: int
    p: float = math.nan
    """Two-sided p-value of the paired t-test (NaN: no test run, see `tested`)."""

    @property
    def half_width(self) -> float:
        return (self.high - self.low) / 2.0

    @property
    def tested(self) -> bool:
        return not math.isnan(self.p)


def mean_ci(values, alpha: float = 0.05) -> Estimate:
    """Mean and the t interval of confidence 1 - alpha (NaN bounds when n < 2; all NaN when
    there are no values: a run with no estimate of a concept, e.g. no climbs in its test rows)."""
    x = np.asarray(values, np.float64)
    if len(x) == 0:
        return Estimate(math.nan, math.nan, math.nan, 0)
    n, mean = len(x), float(np.mean(x))
    if n < 2:
        return Estimate(mean, math.nan, math.nan, n)
    half = float(stats.t.ppf(1.0 - alpha / 2.0, n - 1) * np.std(x, ddof=1) / math.sqrt(n))
    return Estimate(mean, mean - half, mean + half, n)


def paired(after, before, alpha: float = 0.05) -> Estimate:
    """Mean difference after - before over pairs, its t interval, and the paired t-test's p
    (only with at least MIN_TEST_N pairs that are not all equal)."""
    d = np.asarray(after, np.float64) - np.asarray(before, np.float64)
    est = mean_ci(d, alpha)
    if len(d) < MIN_TEST_N or np.ptp(d) == 0.0:
        return est
    return est._replace(p=float(stats.ttest_rel(after, before).pvalue))


def stars(p: float) -> str:
    """Significance marks: * p < 0.05, ** p < 0.01, *** p < 0.001."""
    if math.isnan(p):
        return ""
    return "***" if p < 0.001 else "**" if p < 0.01 else "*" if p < 0.05 else ""
