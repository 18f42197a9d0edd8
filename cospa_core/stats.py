"""Statistics across seeds: mean with a 95% confidence interval, and the interquartile mean."""
from __future__ import annotations

import math

import numpy as np

# Two-sided 97.5% quantiles of Student's t for 1..30 degrees of freedom.
_T975 = (12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179,
         2.160, 2.145, 2.131, 2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064,
         2.060, 2.056, 2.052, 2.048, 2.045, 2.042)


def ci95(values: np.ndarray) -> float:
    """Half-width of the t-based 95% CI of the mean (0 for a single value)."""
    values = np.asarray(values, np.float64)
    n = values.size
    if n < 2:
        return 0.0
    t = _T975[n - 2] if n - 1 <= len(_T975) else 1.96
    return float(t * values.std(ddof=1) / math.sqrt(n))


def iqm(values: np.ndarray) -> float:
    """Interquartile mean (mean of the middle 50%), as in rliable."""
    values = np.sort(np.asarray(values, np.float64).ravel())
    n = values.size
    lo, hi = int(math.floor(0.25 * n)), int(math.ceil(0.75 * n))
    return float(values[lo:hi].mean()) if hi > lo else float(values.mean())


def summarize(per_seed: np.ndarray) -> dict[str, float]:
    """{mean, ci95, iqm, seeds} of per-seed scores."""
    per_seed = np.asarray(per_seed, np.float64)
    return {'mean': float(per_seed.mean()), 'ci95': ci95(per_seed), 'iqm': iqm(per_seed),
            'seeds': int(per_seed.size)}
