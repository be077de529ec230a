"""Statistics across seeds: a mean with its 95% interval, and a paired comparison.

Used by the sweep figures (a measure's mean over the members that differ only by
seed) and by ``cortexwarp reproduce --seeds`` (each hypothesis judged by pairing
the runs of one seed).
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["BOOTSTRAP_RESAMPLES", "mean_interval", "paired"]

BOOTSTRAP_RESAMPLES = 10_000
"""Resamples of the paired bootstrap."""


def mean_interval(values, level: float = 0.95) -> tuple[float, float, float]:
    """The mean of the finite ``values`` and its Student-t interval: (mean, low, high).

    With fewer than two finite values the interval is (NaN, NaN); with none, all three are NaN.
    """
    x = np.asarray(values, dtype=np.float64)
    x = x[np.isfinite(x)]
    if x.size == 0:
        return math.nan, math.nan, math.nan
    mean = float(x.mean())
    if x.size < 2:
        return mean, math.nan, math.nan
    from scipy import stats

    half = float(stats.t.ppf(0.5 + level / 2, x.size - 1) * x.std(ddof=1) / math.sqrt(x.size))
    return mean, mean - half, mean + half


def paired(a, b, *, resamples: int = BOOTSTRAP_RESAMPLES, seed: int = 0) -> dict:
    """A paired comparison of ``a`` against ``b`` (one pair per seed): the difference a - b.

    Returns a dict of plain numbers: ``n`` (pairs with both values finite),
    ``mean_difference``, ``ci95`` (the percentile bootstrap 95% interval of the mean
    difference: [low, high], ``resamples`` draws of the pairs with replacement, generator
    seeded with ``seed``) and ``p_value`` (two-sided paired t-test; None with fewer than two
    pairs; where every difference is the same, 0 if it is not zero, else 1).
    """
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    keep = np.isfinite(a) & np.isfinite(b)
    d = a[keep] - b[keep]
    n = int(d.size)
    out = {"n": n, "mean_difference": float(d.mean()) if n else None, "ci95": [None, None], "p_value": None,
           "test": "paired t-test, two-sided; percentile bootstrap interval"}
    if n == 0:
        return out
    rng = np.random.default_rng(seed)
    means = d[rng.integers(0, n, size=(resamples, n))].mean(axis=1)
    out["ci95"] = [float(np.percentile(means, 2.5)), float(np.percentile(means, 97.5))]
    if n >= 2:
        spread = float(d.std(ddof=1))
        if spread == 0.0:
            out["p_value"] = 0.0 if d[0] != 0.0 else 1.0
        else:
            from scipy import stats

            t = float(d.mean()) / (spread / math.sqrt(n))
            out["p_value"] = float(2.0 * stats.t.sf(abs(t), n - 1))
    return out
