"""The drift monitor: is an episode's code like those the policy was trained on?

Training keeps a sample of the training codes and a threshold (`drift_reference`); the policy
node measures each episode's code against them (`nearest_distances`) and raises an alarm on
/diagnostics above the threshold.
"""
from __future__ import annotations

import numpy as np

DRIFT_PERCENTILE = 99.0  # the drift threshold: this percentile of held-out codes' distances...
DRIFT_MARGIN = 1.5       # ... to the training codes, times this margin
DRIFT_REFERENCE = 1024   # training codes kept in a checkpoint for the drift monitor


def nearest_distances(codes: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """Euclidean distance from each code [n, d] to its nearest reference code [r, d]."""
    codes, reference = np.atleast_2d(codes), np.atleast_2d(reference)
    return np.sqrt(((codes[:, None] - reference[None]) ** 2).sum(-1).min(1))


def drift_reference(train_codes: np.ndarray, held_codes: np.ndarray,
                    seed: int = 0) -> tuple[np.ndarray, float]:
    """(reference codes [r, d], alarm threshold) for one seed's drift monitor.

    The reference is a sample of the training codes; the threshold is DRIFT_MARGIN times the
    DRIFT_PERCENTILE-th percentile of the held-out codes' distances to it, so that an episode
    like those of the training distribution rarely raises the alarm.
    """
    rng = np.random.default_rng(seed)
    train = np.asarray(train_codes, np.float32).reshape(-1, np.shape(train_codes)[-1])
    if len(train) > DRIFT_REFERENCE:
        train = train[rng.choice(len(train), DRIFT_REFERENCE, replace=False)]
    held = np.asarray(held_codes, np.float32).reshape(-1, train.shape[-1])
    threshold = DRIFT_MARGIN * float(np.percentile(nearest_distances(held, train),
                                                   DRIFT_PERCENTILE))
    return train, threshold
