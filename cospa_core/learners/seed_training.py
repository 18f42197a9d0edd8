"""Every seed of a learner in one program: its `make_update` vmapped over seeds, compiled once.

The one training loop of every learner that trains offline: CPC, the predictor, TD3+BC and the
baselines' VAEs and CPC belief. A test trains one seed through it, as production trains five.
"""
from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
from tqdm import tqdm


def train_seeds(make_update: Callable, state: Any, data: tuple, data_axes: tuple, n_calls: int,
                desc: str, progress: bool, after_call: Callable[[int, Any], None] | None = None
                ) -> tuple[Any, list[dict]]:
    """Call the vmapped update `n_calls` times; (final state, each call's metrics on the host).

    `state` has a leading seed axis; `data_axes` says per datum whether it is shared (None) or
    one per seed (0). `after_call(call, state)`, with call counted from 1, runs after each call
    (TD3+BC's learning curves).
    """
    update = jax.jit(jax.vmap(make_update, in_axes=(0, *data_axes)), donate_argnums=0)
    history = []
    for call in tqdm(range(1, n_calls + 1), desc=desc, disable=not progress):
        state, metrics = update(state, *data)
        history.append(metrics)
        if after_call is not None:
            after_call(call, state)
    return state, jax.device_get(history)
