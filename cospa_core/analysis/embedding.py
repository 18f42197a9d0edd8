"""Two-dimensional views of the methods' latents: PCA, and exact t-SNE (van der Maaten 2008).

The paper shows t-SNE of 300 episodes; exact t-SNE on a few hundred points takes a second in
NumPy, where a library would add scikit-learn and SciPy to the install for one plot.
"""
from __future__ import annotations

import numpy as np

TSNE_POINTS = 300   # episodes embedded, as in the paper


def pca_2d(x: np.ndarray) -> np.ndarray:
    """Rows x [n, d] projected on their first two principal axes (a zero second axis if d=1)."""
    centred = np.asarray(x, np.float64) - np.mean(x, 0)
    _, _, vt = np.linalg.svd(centred, full_matrices=False)
    xy = centred @ vt[:2].T
    return xy if xy.shape[1] == 2 else np.c_[xy, np.zeros(len(xy))]


def _affinities(x: np.ndarray, perplexity: float, tolerance: float = 1e-5) -> np.ndarray:
    """Symmetric input affinities P [n, n]: per row, a Gaussian whose entropy is log(perplexity)
    (a bisection on its precision)."""
    d2 = np.square(x[:, None] - x[None]).sum(-1)
    n, target = len(x), np.log(perplexity)
    p = np.zeros((n, n))
    for i in range(n):
        row = np.delete(d2[i], i)
        row = row - row.min()
        beta, low, high = 1.0, 0.0, np.inf
        for _ in range(64):
            w = np.exp(-row * beta)
            total = w.sum()
            entropy = np.log(total) + beta * (row * w).sum() / total
            if abs(entropy - target) < tolerance:
                break
            if entropy > target:
                low, beta = beta, beta * 2 if high == np.inf else (beta + high) / 2
            else:
                high, beta = beta, (beta + low) / 2
        p[i, np.arange(n) != i] = w / total
    p = (p + p.T) / (2 * n)
    return np.maximum(p, 1e-12)


def tsne_2d(x: np.ndarray, perplexity: float = 30.0, steps: int = 750,
            seed: int = 0) -> np.ndarray:
    """Rows x [n, d] embedded in two dimensions by exact t-SNE: early exaggeration for the
    first 250 steps, momentum 0.5 then 0.8, and per-coordinate gains, as the original."""
    x = np.asarray(x, np.float64)
    x = (x - x.mean(0)) / (x.std(0) + 1e-12)
    n = len(x)
    p = _affinities(x, min(perplexity, (n - 1) / 3))
    rng = np.random.default_rng(seed)
    y = 1e-4 * rng.standard_normal((n, 2))
    velocity, gains = np.zeros_like(y), np.ones_like(y)
    rate = max(n / 12.0, 50.0)
    for step in range(steps):
        exaggeration, momentum = (12.0, 0.5) if step < 250 else (1.0, 0.8)
        diff = y[:, None] - y[None]
        kernel = 1.0 / (1.0 + np.square(diff).sum(-1))
        np.fill_diagonal(kernel, 0.0)
        q = np.maximum(kernel / kernel.sum(), 1e-12)
        grad = 4.0 * (((exaggeration * p - q) * kernel)[..., None] * diff).sum(1)
        gains = np.where(np.sign(grad) != np.sign(velocity), gains + 0.2, gains * 0.8)
        gains = np.maximum(gains, 0.01)
        velocity = momentum * velocity - rate * gains * grad
        y = y + velocity
        y = y - y.mean(0)
    return y
