"""Offline IQL (Kostrikov et al. 2022) with a deterministic actor: the other policy learner.

TD3+BC's actor climbs the critic, so it asks Q about actions the data never took, and given a
code of the drift it may turn the critic's extrapolation into a worse policy (issue 27: the
Oracle below Blind on 2D-Wind and the legged robots). IQL never asks: V(s) is the expectile
of Q(s, a) over the data's actions, Q regresses on r + gamma V(s'), and the actor imitates
the data's actions weighted by exp(beta (Q(s, a) - V(s))), capped (advantage-weighted
regression). The actor is networks.Actor, deterministic, so that a checkpoint deploys as
TD3+BC's does; its weighted imitation is the mean squared error, the log-likelihood of a
Gaussian of fixed std.

The same interface as td3bc.py (init, make_update, act, q_value; Buffer; a state with
`actor` and `critic`), so offline_rl trains either, selected by PipelineConfig.policy_learner.
Each update is one value, one critic and one actor step on one batch, then a Polyak step of
the critic's target, as in the paper's code; bootstrapping stops only where `terminal` is True.
"""
from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import optax

from cospa_core.config import IQLConfig
from cospa_core.learners.td3bc import Buffer
from cospa_core.networks import Actor, DoubleCritic, StateValue, actor_act_dim


class IQLState(NamedTuple):
    actor: dict
    critic: dict
    critic_target: dict
    value: dict
    actor_opt: optax.OptState
    critic_opt: optax.OptState
    value_opt: optax.OptState
    rng: jax.Array


def _networks(config: IQLConfig, act_dim: int) -> tuple[Actor, DoubleCritic, StateValue]:
    scale = config.max_action if config.critic_action_scale is None else config.critic_action_scale
    return (Actor(config.hidden, act_dim), DoubleCritic(config.hidden, config.layer_norm, scale),
            StateValue(config.hidden, config.layer_norm))


def _optimizers(config: IQLConfig) -> tuple[optax.GradientTransformation, ...]:
    return optax.adam(config.actor_lr), optax.adam(config.critic_lr), optax.adam(config.value_lr)


def init(config: IQLConfig, key: jax.Array, obs_dim: int, act_dim: int) -> IQLState:
    """Fresh networks, the critic's target as a copy, Adam states; vmappable over `key`."""
    actor, critic, value = _networks(config, act_dim)
    actor_tx, critic_tx, value_tx = _optimizers(config)
    actor_key, critic_key, value_key, rng = jax.random.split(key, 4)
    obs, action = jnp.zeros((1, obs_dim)), jnp.zeros((1, act_dim))
    actor_params = actor.init(actor_key, obs)
    critic_params = critic.init(critic_key, obs, action)
    value_params = value.init(value_key, obs)
    return IQLState(actor_params, critic_params, jax.tree.map(jnp.copy, critic_params),
                    value_params, actor_tx.init(actor_params), critic_tx.init(critic_params),
                    value_tx.init(value_params), rng)


def expectile_loss(diff: jax.Array, expectile: float) -> jax.Array:
    """|expectile - 1(diff < 0)| diff^2: above 0.5, V(s) leans to the better actions of s."""
    return jnp.abs(expectile - (diff < 0).astype(diff.dtype)) * diff ** 2


def make_update(config: IQLConfig) -> Callable[[IQLState, Buffer], tuple[IQLState, dict]]:
    """update(state, buffer) -> (state, metrics): config.updates_per_call updates."""
    actor_tx, critic_tx, value_tx = _optimizers(config)

    def step(state: IQLState, buffer: Buffer) -> tuple[IQLState, tuple[jax.Array, ...]]:
        actor, critic, value = _networks(config, buffer.action.shape[-1])
        rng, key = jax.random.split(state.rng)
        index = jax.random.randint(key, (config.batch_size,), 0, buffer.reward.shape[0])
        batch = jax.tree.map(lambda x: x[index], buffer)
        target_q = jnp.minimum(*critic.apply(state.critic_target, batch.obs, batch.action))

        def value_loss(params: dict) -> jax.Array:
            return expectile_loss(target_q - value.apply(params, batch.obs),
                                  config.expectile).mean()

        v_loss, grads = jax.value_and_grad(value_loss)(state.value)
        updates, value_opt = value_tx.update(grads, state.value_opt)
        value_params = optax.apply_updates(state.value, updates)

        next_v = value.apply(value_params, batch.next_obs)
        target = batch.reward + config.gamma * jnp.where(batch.terminal, 0.0, next_v)

        def critic_loss(params: dict) -> tuple[jax.Array, jax.Array]:
            q1, q2 = critic.apply(params, batch.obs, batch.action)
            return ((q1 - target) ** 2).mean() + ((q2 - target) ** 2).mean(), q1.mean()

        (q_loss, q), grads = jax.value_and_grad(critic_loss, has_aux=True)(state.critic)
        updates, critic_opt = critic_tx.update(grads, state.critic_opt)
        critic_params = optax.apply_updates(state.critic, updates)

        advantage = target_q - value.apply(value_params, batch.obs)
        weight = jnp.minimum(jnp.exp(config.temperature * advantage), config.max_weight)

        def actor_loss(params: dict) -> jax.Array:
            error = ((actor.apply(params, batch.obs) - batch.action) ** 2).sum(-1)
            return (jax.lax.stop_gradient(weight) * error).mean()

        a_loss, grads = jax.value_and_grad(actor_loss)(state.actor)
        updates, actor_opt = actor_tx.update(grads, state.actor_opt)
        return IQLState(
            optax.apply_updates(state.actor, updates), critic_params,
            optax.incremental_update(critic_params, state.critic_target, config.tau),
            value_params, actor_opt, critic_opt, value_opt, rng,
        ), (q_loss, a_loss, v_loss, q)

    def update(state: IQLState, buffer: Buffer) -> tuple[IQLState, dict]:
        state, (critic_loss, actor_loss, value_loss, q) = jax.lax.scan(
            lambda s, _: step(s, buffer), state, length=config.updates_per_call)
        return state, {'critic_loss': critic_loss.mean(), 'actor_loss': actor_loss.mean(),
                       'value_loss': value_loss.mean(), 'q': q.mean()}

    return update


def act(config: IQLConfig, actor_params: dict, obs: jax.Array) -> jax.Array:
    """Deterministic action in normalised units [-1, 1] for standardised `obs`."""
    return Actor(config.hidden, actor_act_dim(actor_params)).apply(actor_params, obs)


def q_value(config: IQLConfig, critic_params: dict, obs: jax.Array,
            action: jax.Array) -> jax.Array:
    """Q1(s, a) for standardised `obs` and an action in normalised units."""
    return _networks(config, action.shape[-1])[1].apply(critic_params, obs, action)[0]
