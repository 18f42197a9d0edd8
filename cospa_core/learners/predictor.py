"""The latent predictor f_pred (paper section 3): the next episode's code from the last N_c codes.

Each of the N_c previous (standardised) episode codes goes through the same MLP (two ReLU hidden
layers, as the paper says; the reference code has one), a GRU runs over them and a linear layer
reads the next code off its final carry. Loss: MSE against the code of episode i.

Episode i's window is `padded_window` of the codes before it, for every i: before N_c codes
exist it is left-padded with the oldest one, and before any it is the zero code. The paper and
the reference code train on full windows only (episodes N_c..), and a policy that has just
started, on a robot or in the closed loop, then forecasts its first episodes from windows the
predictor never saw (docs/results.md measures the cost); `full_windows_only` keeps theirs.
"""
from __future__ import annotations

import functools
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import optax

from cospa_core.config import PredictorConfig
from cospa_core.networks import Predictor
from cospa_core.policy.codes import deployment_windows


class PredictorState(NamedTuple):
    params: dict
    opt_state: optax.OptState
    key: jax.Array


def _network(config: PredictorConfig, latent_dim: int) -> Predictor:
    return Predictor(latent_dim, config.hidden, config.gru_size)


@functools.partial(jax.jit, static_argnames=('config', 'latent_dim'))
def init(config: PredictorConfig, key: jax.Array, latent_dim: int) -> PredictorState:
    """Fresh parameters and optimiser state; vmap over keys for several seeds."""
    key, init_key = jax.random.split(key)
    window = jnp.zeros((1, config.context, latent_dim))
    params = _network(config, latent_dim).init(init_key, window)['params']
    return PredictorState(params, optax.adam(config.lr).init(params), key)


def sample_windows(config: PredictorConfig, key: jax.Array, windows: jax.Array,
                   latents: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(window [B, N_c, d], latent i [B, d]) at a random deployment and episode i, from
    `deployment_windows(latents)` [N, M, N_c, d]."""
    n, m, _ = latents.shape
    first = config.context if config.full_windows_only else 0
    if m <= first:
        raise ValueError(f'{m} episodes per deployment leave no target after {first}')
    k_dep, k_ep = jax.random.split(key)
    deployment = jax.random.randint(k_dep, (config.batch,), 0, n)
    i = jax.random.randint(k_ep, (config.batch,), first, m)
    return windows[deployment, i], latents[deployment, i]


def make_update(config: PredictorConfig) -> Callable[[PredictorState, jax.Array],
                                                     tuple[PredictorState, dict]]:
    """update(state, latents [N, M, d]): updates_per_call Adam steps (lax.scan) on MSE."""
    optimizer = optax.adam(config.lr)

    def one_update(state: PredictorState, windows: jax.Array, latents: jax.Array):
        key, batch_key = jax.random.split(state.key)
        window, target = sample_windows(config, batch_key, windows, latents)
        network = _network(config, latents.shape[-1])

        def loss_fn(params: dict) -> jax.Array:
            return jnp.mean((network.apply({'params': params}, window) - target) ** 2)

        loss, grads = jax.value_and_grad(loss_fn)(state.params)
        updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
        return (PredictorState(optax.apply_updates(state.params, updates), opt_state, key),
                {'loss': loss})

    def update(state: PredictorState, latents: jax.Array):
        windows = deployment_windows(latents, config.context)
        return jax.lax.scan(lambda s, _: one_update(s, windows, latents), state,
                            length=config.updates_per_call)

    return update
