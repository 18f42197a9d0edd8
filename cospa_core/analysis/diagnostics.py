"""Training diagnostics that need no z: what a robot's archive can tell about a trained seed.

On a field archive no return can be measured, so a seed is judged by what training has: the
TD3+BC policy on the buffer's own states, the critic's values against the range the rewards
allow, and how separable the CPC codes are. `seed_health` flags a seed whose policy has
collapsed (the failure seen on 2D-Goal: a policy parked at a wall, far from every goal): one
that answers every state alike, or whose critic claims returns the rewards cannot give. How
often the actor sits at the action bound is reported beside them.
"""
from __future__ import annotations

import numpy as np

# A seed fails when either holds (each measured on the training buffer). Sitting at the action
# bound alone is no failure: a good point-mass policy drives at full speed towards its goal.
Q_RANGE_SLACK = 0.1      # its mean Q leaves [r_min, r_max] / (1 - gamma) by 10% of that width
COLLAPSE_RATIO = 0.05    # its actions vary across states by under 5% of the data's variance
SATURATED = 0.99         # |a| / max_action at or beyond this counts as the bound


def seed_health(policy_actions: np.ndarray, data_actions: np.ndarray, q: np.ndarray,
                reward_range: tuple[float, float], gamma: float) -> dict:
    """Health of one TD3+BC seed from its actions [T, A] and Q [T] on the buffer's states.

    Actions are in normalised units [-1, 1]. Returns the measured figures, the reasons a seed
    failed (empty when healthy) and `healthy`.
    """
    policy_actions, data_actions = np.asarray(policy_actions), np.asarray(data_actions)
    saturation = float(np.mean(np.abs(policy_actions).max(-1) >= SATURATED))
    data_saturation = float(np.mean(np.abs(data_actions).max(-1) >= SATURATED))
    q_low, q_high = (r / (1.0 - gamma) for r in reward_range)
    slack = Q_RANGE_SLACK * max(q_high - q_low, 1e-6)
    q_mean = float(np.mean(q))
    bc_error = float(np.mean(np.sum((policy_actions - data_actions) ** 2, -1)))
    data_variance = float(np.sum(np.var(data_actions, 0)))
    policy_variance = float(np.sum(np.var(policy_actions, 0)))
    reasons = []
    if not q_low - slack <= q_mean <= q_high + slack:
        reasons.append(f'mean Q {q_mean:.3g} outside the range the rewards allow '
                       f'[{q_low:.3g}, {q_high:.3g}]')
    if policy_variance < COLLAPSE_RATIO * data_variance:
        reasons.append(f'the same action in every state (variance {policy_variance:.3g}, '
                       f'data {data_variance:.3g})')
    return {'healthy': not reasons, 'reasons': reasons, 'actor_saturation': saturation,
            'data_saturation': data_saturation, 'q_mean': q_mean, 'q_range': [q_low, q_high],
            'bc_squared_error': bc_error, 'action_variance': policy_variance,
            'data_action_variance': data_variance}


def _kmeans(x: np.ndarray, k: int, rng: np.random.Generator, iterations: int = 50
            ) -> np.ndarray:
    """Cluster labels of rows x [n, d] by Lloyd's algorithm, k-means++ initialised."""
    centres = [x[rng.integers(len(x))]]
    for _ in range(1, k):
        d2 = np.min([((x - c) ** 2).sum(-1) for c in centres], 0)
        centres.append(x[rng.choice(len(x), p=d2 / d2.sum())] if d2.sum() > 0 else centres[0])
    centres = np.stack(centres)
    labels = np.zeros(len(x), int)
    for _ in range(iterations):
        labels = ((x[:, None] - centres[None]) ** 2).sum(-1).argmin(1)
        moved = np.stack([x[labels == j].mean(0) if np.any(labels == j) else centres[j]
                          for j in range(k)])
        if np.allclose(moved, centres):
            break
        centres = moved
    return labels


def silhouette(x: np.ndarray, labels: np.ndarray) -> float:
    """Mean silhouette coefficient of rows x [n, d] under `labels` (-1 worst, 1 best)."""
    distances = np.sqrt(((x[:, None] - x[None]) ** 2).sum(-1))
    clusters = np.unique(labels)
    if len(clusters) < 2:
        return 0.0
    mean_to = np.stack([distances[:, labels == c].mean(1) for c in clusters], 1)  # [n, K]
    own = clusters.searchsorted(labels)
    sizes = np.array([(labels == c).sum() for c in clusters])
    a = mean_to[np.arange(len(x)), own] * sizes[own] / np.maximum(sizes[own] - 1, 1)
    mean_to[np.arange(len(x)), own] = np.inf
    b = mean_to.min(1)
    score = np.where(sizes[own] > 1, (b - a) / np.maximum(np.maximum(a, b), 1e-12), 0.0)
    return float(score.mean())


def code_separation(codes: np.ndarray, max_clusters: int = 8, max_points: int = 1500,
                    seed: int = 0) -> dict:
    """How well the episode codes [..., d] fall into clusters: the best silhouette over k.

    A code that tracks a drift parameter with a few values clusters cleanly (near 1); one that
    collapsed to noise does not (near 0). k-means for k = 2 .. max_clusters.
    """
    rng = np.random.default_rng(seed)
    x = np.asarray(codes, np.float64).reshape(-1, np.shape(codes)[-1])
    if len(x) > max_points:
        x = x[rng.choice(len(x), max_points, replace=False)]
    best_k, best = 1, 0.0
    for k in range(2, min(max_clusters, len(x) - 1) + 1):
        score = silhouette(x, _kmeans(x, k, rng))
        if score > best:
            best_k, best = k, score
    return {'silhouette': best, 'clusters': best_k}
