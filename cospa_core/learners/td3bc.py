"""Offline TD3+BC (Fujimoto & Gu 2021) with a LayerNorm critic: COSPA's policy learner.

Pure functions over a NamedTuple state, so a caller can jax.vmap `init` and the update over
seeds (the buffer shared, in_axes None, or one per seed, in_axes 0). Batches are sampled on the
device. Each scan body is one td3_core iteration (policy_freq critic updates, then one actor
update and one Polyak target update, unrolled statically) with TD3+BC's actor loss,
-lambda Q(s, pi(s)) + (pi(s) - a)^2, lambda = alpha / mean |Q|, plus optionally (pre_tanh_l2) an
L2 penalty on the actor's output before its tanh.

The critic takes the action in the task's units, as the reference code's does: for a bound of
0.1 that enters its first layer 10x below the standardised state, a prior that Q varies
smoothly in a. With the action in [-1, 1] instead, the 1D-Goal Blind and Oracle both fell far
below the behaviour policy, maximising the critic's extrapolation (docs/results.md).

Target policy smoothing defaults to the original TD3+BC's 0.2 / 0.5; the per-task configs
(configs.py) use the reference code's 0 / 0, which measured better here. Unlike the reference
code, which moves its Polyak targets after every critic step and treats the time limit as
terminal, the targets move with the actor, every policy_freq critic steps, and bootstrapping
stops only where `terminal` is True, never at a time limit (docs/architecture.md, "Deviations
from the reference code").
"""
from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import optax

from cospa_core.config import TD3BCConfig
from cospa_core.learners import td3_core
from cospa_core.networks import Actor, DoubleCritic, actor_act_dim


class Buffer(NamedTuple):
    """Flat offline transitions; states already standardised, actions in [-1, 1]. The data's
    action at s' is what ReBRAC's critic penalty reads; None where no learner needs it."""

    obs: jax.Array       # float32 [T, obs_dim]
    action: jax.Array    # float32 [T, act_dim]
    reward: jax.Array    # float32 [T]
    next_obs: jax.Array  # float32 [T, obs_dim]
    terminal: jax.Array  # bool [T]: no bootstrap from next_obs
    next_action: jax.Array | None = None        # float32 [T, act_dim]: the data's a' at s'
    next_action_known: jax.Array | None = None  # bool [T]: False at an episode's last step


# td3_core.Learner's fields (networks, targets, Adam states), then the key: flat, so that
# callers read state.actor and state.critic.
TD3BCState = NamedTuple('TD3BCState', [*td3_core.Learner.__annotations__.items(),
                                       ('rng', jax.Array)])


def _networks(config: TD3BCConfig, act_dim: int) -> tuple[Actor, DoubleCritic]:
    scale = config.max_action if config.critic_action_scale is None else config.critic_action_scale
    return Actor(config.hidden, act_dim), DoubleCritic(config.hidden, config.layer_norm, scale)


def _optimizers(config: TD3BCConfig) -> tuple[optax.GradientTransformation, ...]:
    return optax.adam(config.actor_lr), optax.adam(config.critic_lr)


def init(config: TD3BCConfig, key: jax.Array, obs_dim: int, act_dim: int) -> TD3BCState:
    """Fresh networks, targets as copies, Adam states; vmappable over `key`."""
    actor_key, critic_key, rng = jax.random.split(key, 3)
    learner = td3_core.init_learner(*_networks(config, act_dim), *_optimizers(config), actor_key,
                                    critic_key, obs_dim, act_dim)
    return TD3BCState(*learner, rng)


def make_update(config: TD3BCConfig, target_penalty: td3_core.TargetPenalty | None = None
                ) -> Callable[[TD3BCState, Buffer], tuple[TD3BCState, dict]]:
    """update(state, buffer) -> (state, metrics): config.updates_per_call critic updates;
    `target_penalty` is taken off the critic's target (learners/rebrac.py)."""

    def body(state: TD3BCState, buffer: Buffer):
        actor, critic = _networks(config, buffer.action.shape[-1])

        def policy_loss(params: dict, critic_params: dict, batch: Buffer) -> jax.Array:
            pre_tanh = actor.apply(params, batch.obs, pre_tanh=True)
            pi = jnp.tanh(pre_tanh)
            q = critic.apply(critic_params, batch.obs, pi)[0]
            lmbda = config.alpha / jax.lax.stop_gradient(jnp.abs(q).mean())
            bc = config.max_action ** 2 * ((pi - batch.action) ** 2).mean()
            return -lmbda * q.mean() + bc + config.pre_tanh_l2 * (pre_tanh ** 2).mean()

        def sample(key: jax.Array) -> Buffer:
            index = jax.random.randint(key, (config.batch_size,), 0, buffer.reward.shape[0])
            return jax.tree.map(lambda x: x[index], buffer)

        iteration = td3_core.make_iteration(config, actor, critic, *_optimizers(config),
                                            policy_loss, target_penalty)
        rng, *keys = jax.random.split(state.rng, 2 * config.policy_freq + 2)
        learner, metrics = iteration(td3_core.Learner(*state[:-1]), sample, keys)
        return TD3BCState(*learner, rng), metrics

    def update(state: TD3BCState, buffer: Buffer) -> tuple[TD3BCState, dict]:
        n_bodies = config.updates_per_call // config.policy_freq
        state, (critic_loss, actor_loss, q) = jax.lax.scan(
            lambda s, _: body(s, buffer), state, length=n_bodies)
        return state, {'critic_loss': critic_loss.mean(), 'actor_loss': actor_loss.mean(),
                       'q': q.mean()}

    return update


def act(config: TD3BCConfig, actor_params: dict, obs: jax.Array) -> jax.Array:
    """Deterministic action in normalised units [-1, 1] for standardised `obs`."""
    return Actor(config.hidden, actor_act_dim(actor_params)).apply(actor_params, obs)


def q_value(config: TD3BCConfig, critic_params: dict, obs: jax.Array,
            action: jax.Array) -> jax.Array:
    """Q1(s, a) for standardised `obs` and an action in normalised units."""
    return _networks(config, action.shape[-1])[1].apply(critic_params, obs, action)[0]
