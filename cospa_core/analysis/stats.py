"""Statistics across seeds: mean with a 95% confidence interval, the interquartile mean, and
rliable's aggregates across tasks (Agarwal et al. 2021): the IQM of normalised scores with a
stratified bootstrap CI, and performance profiles."""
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


def blind_oracle_scores(runs: dict[str, dict[str, list[float]]]
                        ) -> tuple[dict[str, dict[str, np.ndarray]], list[str]]:
    """Each run's per-seed returns {run: {method: per_seed}} normalised by that run's Blind
    (0) and Oracle (1) means, as {method: {run: scores}}; and the runs left out, named: those
    without both, or where the Oracle is not above Blind (knowing z bought nothing there, so
    the scale is undefined)."""
    scores: dict[str, dict[str, np.ndarray]] = {}
    left_out = []
    for run, methods in runs.items():
        if not {'blind', 'oracle'} <= set(methods):
            left_out.append(run)
            continue
        low, high = float(np.mean(methods['blind'])), float(np.mean(methods['oracle']))
        if high <= low:
            left_out.append(run)
            continue
        for method, per_seed in methods.items():
            scores.setdefault(method, {})[run] = (np.asarray(per_seed, np.float64) - low) / (
                high - low)
    return scores, left_out


def bootstrap_iqm(scores: dict[str, np.ndarray], reps: int = 2000,
                  seed: int = 0) -> dict[str, float]:
    """The IQM of every (task, seed) score with a 95% stratified bootstrap CI: seeds are
    resampled with replacement within each task, as rliable does."""
    rng = np.random.default_rng(seed)
    runs = [np.asarray(x, np.float64).ravel() for x in scores.values()]
    draws = [iqm(np.concatenate([x[rng.integers(0, len(x), len(x))] for x in runs]))
             for _ in range(reps)]
    low, high = np.percentile(draws, [2.5, 97.5])
    return {'iqm': iqm(np.concatenate(runs)), 'ci_low': float(low), 'ci_high': float(high),
            'runs': int(sum(len(x) for x in runs))}


def performance_profile(scores: dict[str, np.ndarray], thresholds: np.ndarray) -> np.ndarray:
    """The fraction of (task, seed) runs whose score exceeds each threshold tau."""
    runs = np.concatenate([np.asarray(x, np.float64).ravel() for x in scores.values()])
    return (runs[None] > np.asarray(thresholds, np.float64)[:, None]).mean(1)
