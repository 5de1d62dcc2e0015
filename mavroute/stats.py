"""Paired comparisons over seeds: the mean difference and its Student-t interval.

Every mode of an experiment runs on the same seeds, so two modes are compared seed by seed: the
differences ``a_k - b_k`` remove what the seed decides (the swarm, the flows, the arrivals) and
leave what the modes do. :func:`paired_difference` gives their mean and the two-sided Student-t
interval of that mean; :func:`verdict` says "no difference" whenever the interval covers 0.

The t interval assumes the mean difference is close to normal. With n >= 20 seeds this holds
for differences of moderate skew (central limit); :func:`coverage` measures how often the
interval covers the true mean on synthetic data, so the claim can be tested rather than trusted.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from scipy import stats as _scipy_stats

CONFIDENCE = 0.95
MIN_SEEDS = 20
"""Seeds a claim needs before the docs may say one mode is better than another."""


@dataclass(frozen=True, slots=True)
class Interval:
    """A mean and its two-sided confidence interval."""

    mean: float
    lo: float
    hi: float
    n: int

    @property
    def excludes_zero(self) -> bool:
        return self.n >= 2 and (self.lo > 0 or self.hi < 0)

    def format(self, digits: int = 3, scale: float = 1.0) -> str:
        """``mean [lo, hi]`` (``n/a`` without a finite mean)."""
        if not math.isfinite(self.mean):
            return "n/a"
        return (f"{self.mean * scale:+.{digits}f} [{self.lo * scale:+.{digits}f}, "
                f"{self.hi * scale:+.{digits}f}]")


def t_interval(values: Sequence[float], confidence: float = CONFIDENCE) -> Interval:
    """The mean of ``values`` (NaNs left out) with its Student-t interval.

    One value gives an interval of (-inf, inf); none gives NaN throughout.

    >>> iv = t_interval([1.0, 2.0, 3.0])
    >>> iv.mean, round(iv.lo, 3), round(iv.hi, 3)
    (2.0, -0.484, 4.484)
    """
    if not 0 < confidence < 1:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")
    x = np.asarray(values, dtype=float)
    x = x[np.isfinite(x)]
    n = len(x)
    if n == 0:
        return Interval(math.nan, math.nan, math.nan, 0)
    mean = float(x.mean())
    if n == 1:
        return Interval(mean, -math.inf, math.inf, 1)
    half = _t_quantile(confidence, n - 1) * float(x.std(ddof=1)) / math.sqrt(n)
    return Interval(mean, mean - half, mean + half, n)


@functools.lru_cache(maxsize=256)
def _t_quantile(confidence: float, dof: int) -> float:
    return float(_scipy_stats.t.ppf(0.5 + confidence / 2, dof))


def paired_difference(a: Sequence[float], b: Sequence[float],
                      confidence: float = CONFIDENCE) -> Interval:
    """Mean of ``a[k] - b[k]`` over the pairs where both are finite, with its t interval.

    ``a`` and ``b`` are one value per seed, in the same seed order.

    >>> iv = paired_difference([1.0, 2.0, 3.0, 4.0], [0.9, 1.8, 3.1, 3.7])
    >>> round(iv.mean, 3), iv.n, iv.excludes_zero
    (0.125, 4, False)
    """
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    if a.shape != b.shape:
        raise ValueError(f"paired values need the same length, got {a.shape} and {b.shape}")
    return t_interval(a - b, confidence)


def verdict(iv: Interval, lower_is_better: bool = True) -> str:
    """"no difference" when ``iv`` (of a - b) covers 0, else which side is better.

    >>> verdict(Interval(-0.2, -0.3, -0.1, 20))
    'a better'
    >>> verdict(Interval(0.1, -0.1, 0.3, 20))
    'no difference'
    """
    if not iv.excludes_zero:
        return "no difference"
    a_lower = iv.hi < 0
    return "a better" if a_lower == lower_is_better else "b better"


def coverage(draw: Callable[[np.random.Generator, int], np.ndarray], true_mean: float,
             n: int = MIN_SEEDS, trials: int = 2000, confidence: float = CONFIDENCE,
             seed: int = 0) -> float:
    """Share of ``trials`` samples of size ``n`` whose :func:`t_interval` covers ``true_mean``.

    ``draw(rng, n)`` returns one sample of ``n`` values.
    """
    rng = np.random.default_rng(seed)
    hits = 0
    for _ in range(trials):
        iv = t_interval(draw(rng, n), confidence)
        hits += iv.lo <= true_mean <= iv.hi
    return hits / trials
