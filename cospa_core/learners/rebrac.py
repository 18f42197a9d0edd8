"""Offline ReBRAC (Tarasov et al. 2023, "Revisiting the Minimalist Approach to Offline RL").

TD3+BC penalises the actor for leaving the data's actions, yet its critic still bootstraps
from the target actor's action at s', wherever that lies: given a code of the drift, the
critic can extrapolate there, and the actor climbs the extrapolation (issue 27). ReBRAC
takes a BC penalty off the critic's target as well,

    y = r + gamma (min Q'(s', a') - critic_beta |a' - a'_data|^2),

a' the target actor's action (smoothed where policy_noise > 0) and a'_data the data's own
action at s', both in the normalised units [-1, 1] and summed over the action's dimensions, as
in CORL's implementation, whose actions are normalised: the ReBRAC paper's grid (0 to 0.5)
carries over. Where the data has no action at s' (an episode's last step) the target is
TD3+BC's. The rest is TD3+BC's (learners/td3bc.py: its actor loss, LayerNorm critic, state
and Buffer), so this is TD3+BC with ReBRAC's critic penalty: CORL's ReBRAC also has an actor
BC term of its own beta against min(Q1, Q2), target smoothing, 3 layers, batches of 1024 and
a learning rate of 1e-3, of which the last four are settings here (policy_noise, hidden,
batch_size, the learning rates).
"""
from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp

from cospa_core.config import ReBRACConfig
from cospa_core.learners import td3bc
from cospa_core.learners.td3bc import Buffer, TD3BCState, act, init, q_value

__all__ = ['Buffer', 'act', 'init', 'make_update', 'q_value']


def critic_penalty(config: ReBRACConfig) -> Callable[[jax.Array, Buffer], jax.Array]:
    """penalty(a', batch) -> [B]: critic_beta |a' - a'_data|^2 where a'_data is known."""

    def penalty(next_action: jax.Array, batch: Buffer) -> jax.Array:
        if batch.next_action is None or batch.next_action_known is None:
            raise ValueError('ReBRAC needs the data\'s next actions: build the buffer with '
                             'cospa_core.training.offline_rl.build_buffers')
        distance = ((next_action - batch.next_action) ** 2).sum(-1)
        return jnp.where(batch.next_action_known, config.critic_beta * distance, 0.0)

    return penalty


def make_update(config: ReBRACConfig) -> Callable[[TD3BCState, Buffer], tuple[TD3BCState, dict]]:
    """update(state, buffer) -> (state, metrics): TD3+BC's, the critic's target penalised."""
    return td3bc.make_update(config, critic_penalty(config))
