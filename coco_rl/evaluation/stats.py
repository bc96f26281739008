"""Paired comparisons over seeds: the mean paired difference and its 95% t-interval.

A method and its control run with the same seed share data, initialisation and compute, so
the per-seed differences ``d_i = x_i - y_i`` are what vary; the interval is
``mean(d) ± t_{0.975, n-1} · sd(d) / sqrt(n)``. Where it holds 0 the difference is reported
as not significant.

Examples:
    >>> from coco_rl.evaluation.stats import paired_difference
    >>> r = paired_difference([0.9, 0.8, 0.95], [0.7, 0.75, 0.8])
    >>> round(r["mean"], 4), round(r["low"], 4), round(r["high"], 4), r["significant"]
    (0.1333, -0.0564, 0.3231, False)
"""

from __future__ import annotations

import math
from typing import Sequence

__all__ = ["t_quantile_975", "mean_interval", "paired_difference", "format_difference"]

# two-sided 95% quantiles t_{0.975, df} of Student's t, df = 1..30 (standard tables)
_T975 = (12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160, 2.145, 2.131,
         2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056, 2.052, 2.048, 2.045, 2.042)


def t_quantile_975(df: int) -> float:
    """``t_{0.975, df}``: the table for ``df <= 30``, beyond it the normal quantile with two
    Cornish-Fisher corrections (within 5e-4 of the exact quantile)."""
    if df < 1:
        raise ValueError(f"a t-interval needs at least 2 paired runs (df >= 1), got df={df}")
    if df <= len(_T975):
        return _T975[df - 1]
    z = 1.959964
    return z + (z**3 + z) / (4 * df) + (5 * z**5 + 16 * z**3 + 3 * z) / (96 * df**2)


def mean_interval(x: Sequence[float]) -> dict:
    """Mean of ``x`` with its 95% t-interval ``mean ± t_{0.975, n-1} · sd / sqrt(n)``:
    ``mean``, ``low``, ``high``, ``sd``, ``n`` (one value: the interval is ``None``).

    Examples:
        >>> r = mean_interval([0.5, 0.7, 0.6])
        >>> round(r["mean"], 4), round(r["low"], 4), round(r["high"], 4)
        (0.6, 0.3516, 0.8484)
        >>> mean_interval([0.5])["low"] is None
        True
    """
    n = len(x)
    if n < 1:
        raise ValueError("mean_interval needs at least one value")
    mean = sum(x) / n
    if n == 1:
        return {"mean": mean, "low": None, "high": None, "sd": None, "n": 1}
    sd = math.sqrt(sum((v - mean) ** 2 for v in x) / (n - 1))
    half = t_quantile_975(n - 1) * sd / math.sqrt(n)
    return {"mean": mean, "low": mean - half, "high": mean + half, "sd": sd, "n": n}


def paired_difference(x: Sequence[float], y: Sequence[float]) -> dict:
    """Mean of ``x_i - y_i`` with its 95% t-interval: ``mean``, ``low``, ``high``, ``sd``,
    ``n``, ``significant`` (the interval excludes 0)."""
    if len(x) != len(y):
        raise ValueError(f"paired samples need equal lengths, got {len(x)} and {len(y)}")
    d = [a - b for a, b in zip(x, y)]
    n = len(d)
    if n < 2:
        raise ValueError(f"a paired interval needs at least 2 seeds, got {n}")
    mean = sum(d) / n
    sd = math.sqrt(sum((v - mean) ** 2 for v in d) / (n - 1))
    half = t_quantile_975(n - 1) * sd / math.sqrt(n)
    low, high = mean - half, mean + half
    return {"mean": mean, "low": low, "high": high, "sd": sd, "n": n, "significant": low > 0 or high < 0}


def format_difference(r: dict, digits: int = 3) -> str:
    """``+0.133 [−0.010, +0.277] (not significant)``."""
    text = f"{r['mean']:+.{digits}f} [{r['low']:+.{digits}f}, {r['high']:+.{digits}f}]"
    return text if r["significant"] else text + " (not significant)"
