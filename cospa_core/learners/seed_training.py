"""Every seed of a learner in one program: its `make_update` vmapped over seeds, compiled once.

The representation learners (CPC, the predictor, the baselines' VAEs and CPC belief) share
this loop; TD3+BC has its own, which also evaluates learning curves.
"""
from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
from tqdm import tqdm


def train_seeds(make_update: Callable, state: Any, data: tuple, data_axes: tuple, n_calls: int,
                desc: str, progress: bool) -> tuple[Any, list[dict]]:
    """Call the vmapped update `n_calls` times; (final state, each call's metrics on the host).

    `state` has a leading seed axis; `data_axes` says per datum whether it is shared (None) or
    one per seed (0).
    """
    update = jax.jit(jax.vmap(make_update, in_axes=(0, *data_axes)), donate_argnums=0)
    history = []
    for _ in tqdm(range(n_calls), desc=desc, disable=not progress):
        state, metrics = update(state, *data)
        history.append(metrics)
    return state, jax.device_get(history)
