"""Statistics over seeds: a mean with its Student-t interval, and paired differences.

Experiments here are few seeds each (3-5), so intervals use Student's t with n - 1 degrees of
freedom (wide, as they should be, for 3 seeds: the 95% quantile is 4.30 there), not a
bootstrap, whose percentile interval of 3 values is little more than their range.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Interval:
    """The mean of ``n`` values and its two-sided ``level`` interval [low, high] (NaN where
    n < 2)."""

    mean: float
    low: float
    high: float
    n: int
    level: float = 0.95

    @property
    def excludes_zero(self) -> bool:
        """Whether 0 lies outside the interval (a difference that the seeds resolve)."""
        return self.low > 0 or self.high < 0

    def to_dict(self) -> dict:
        """Plain data for JSON: bounds are ``None`` (not NaN, which JSON lacks) where n < 2."""
        low, high = (None, None) if math.isnan(self.low) else (self.low, self.high)
        return {"mean": self.mean, "low": low, "high": high, "n": self.n,
                "level": self.level, "excludes_zero": self.excludes_zero}


def t_pdf(x: np.ndarray, df: int) -> np.ndarray:
    """Student's t density with ``df`` degrees of freedom."""
    norm = math.exp(math.lgamma((df + 1) / 2) - math.lgamma(df / 2)) / math.sqrt(df * math.pi)
    return norm * (1 + np.asarray(x, dtype=np.float64) ** 2 / df) ** (-(df + 1) / 2)


def t_cdf(x: float, df: int, steps: int = 4000) -> float:
    """P(T <= x): 1/2 plus the density integrated from 0 to x (Simpson's rule)."""
    grid = np.linspace(0.0, abs(x), steps + 1)
    weights = np.ones(steps + 1)
    weights[1:-1:2], weights[2:-1:2] = 4, 2
    area = float(weights @ t_pdf(grid, df)) * abs(x) / (3 * steps)
    return 0.5 + math.copysign(area, x)


def t_quantile(p: float, df: int) -> float:
    """The ``p`` quantile of Student's t (bisection on :func:`t_cdf`), for 0.5 <= p < 1.

    >>> round(t_quantile(0.975, 2), 3), round(t_quantile(0.975, 4), 3)
    (4.303, 2.776)
    """
    if not 0.5 <= p < 1 or df < 1:
        raise ValueError(f"t_quantile needs 0.5 <= p < 1 and df >= 1, got {p}, {df}")
    low, high = 0.0, 1.0
    while t_cdf(high, df) < p:
        low, high = high, 2 * high
    for _ in range(60):
        mid = (low + high) / 2
        low, high = (mid, high) if t_cdf(mid, df) < p else (low, mid)
    return (low + high) / 2


def mean_interval(values: Sequence[float], level: float = 0.95) -> Interval:
    """The mean of ``values`` and its Student-t ``level`` interval.

    >>> iv = mean_interval([1.0, 2.0, 3.0])
    >>> iv.mean, round(iv.low, 3), round(iv.high, 3)
    (2.0, -0.484, 4.484)
    """
    x = np.asarray(values, dtype=np.float64)
    if x.size == 0:
        raise ValueError("mean_interval of no values")
    mean = float(x.mean())
    if x.size < 2:
        return Interval(mean, math.nan, math.nan, 1, level)
    half = t_quantile((1 + level) / 2, x.size - 1) * float(x.std(ddof=1)) / math.sqrt(x.size)
    return Interval(mean, mean - half, mean + half, int(x.size), level)


def paired_difference(a: Mapping[int, float], b: Mapping[int, float],
                      level: float = 0.95) -> Interval:
    """``a - b`` seed by seed, over the seeds both have, as a :func:`mean_interval`."""
    seeds = sorted(set(a) & set(b))
    if not seeds:
        raise ValueError("paired_difference: no seed in common")
    return mean_interval([a[s] - b[s] for s in seeds], level)
