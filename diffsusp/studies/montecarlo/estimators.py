"""Estimators of a Monte-Carlo study, independent of what is simulated: the Wilson score interval of an
exceedance probability, the normal interval of a mean, and the number of samples each needs for a wanted
precision (95 % confidence)."""

from __future__ import annotations

import math
import statistics as _stats
from typing import Optional

import numpy as np

CONFIDENCE = 0.95
Z95 = _stats.NormalDist().inv_cdf(0.5 + CONFIDENCE / 2)  # 1.959963984540054
PERCENTILES = (5, 50, 95, 99)


def wilson_interval(k, n, z: float = Z95):
    """Wilson score interval (lo, hi) of a binomial proportion k / n at the normal quantile z (arrays ok)."""
    k, n = np.asarray(k, dtype=float), np.asarray(n, dtype=float)
    p = k / n
    centre = (k + z * z / 2) / (n + z * z)
    half = z * np.sqrt(n) / (n + z * z) * np.sqrt(p * (1 - p) + z * z / (4 * n))
    return np.clip(centre - half, 0.0, 1.0), np.clip(centre + half, 0.0, 1.0)


def wilson_halfwidth(p, n, z: float = Z95):
    """Half-width of the Wilson interval at observed proportion p with n trials."""
    p, n = float(p), np.asarray(n, dtype=float)
    return z * np.sqrt(n) / (n + z * z) * np.sqrt(p * (1 - p) + z * z / (4 * n))


def roads_for_probability(p: float, halfwidth: float, z: float = Z95) -> int:
    """Smallest n whose Wilson half-width at proportion p is <= halfwidth (it decreases with n)."""
    if wilson_halfwidth(p, 1, z) <= halfwidth:
        return 1
    lo, hi = 1, 2
    while wilson_halfwidth(p, hi, z) > halfwidth:
        lo, hi = hi, hi * 2
    while hi - lo > 1:
        mid = (lo + hi) // 2
        lo, hi = (mid, hi) if wilson_halfwidth(p, mid, z) > halfwidth else (lo, mid)
    return hi


def roads_for_mean(mean: float, std: float, rel: float, z: float = Z95) -> Optional[int]:
    """Roads for the 95% interval of the mean to be within +/- rel |mean|: ceil((z s / (rel |mean|))^2)."""
    if not (math.isfinite(mean) and math.isfinite(std)) or mean == 0:
        return None
    return max(int(math.ceil((z * std / (rel * abs(mean))) ** 2)), 2)


def describe(x, rel: float) -> dict:
    """mean, std, 95% interval of the mean, percentiles, min, max, roads needed for the mean's precision."""
    x = np.asarray(x, dtype=float)
    n = x.size
    if n == 0:
        return {"n": 0}
    mean = float(np.mean(x))
    std = float(np.std(x, ddof=1)) if n > 1 else float("nan")
    half = Z95 * std / math.sqrt(n) if n > 1 else float("nan")
    out = {"n": n, "mean": mean, "std": std, "mean_ci95": [mean - half, mean + half]}
    for q, v in zip(PERCENTILES, np.percentile(x, PERCENTILES)):
        out[f"p{q}"] = float(v)
    out.update(min=float(np.min(x)), max=float(np.max(x)), roads_for_mean_precision=roads_for_mean(mean, std, rel))
    return out
