"""Point-mass episodes played in JAX: every episode of every deployment at once.

vmap over deployments and episodes, scan over the H steps; the whole rollout is one jitted
program. A policy whose input depends on earlier episodes (the closed loop) is played one
deployment step at a time by its caller.
"""
from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp

from cospa_core.deployments import Deployments
from cospa_core.tasks.point_mass import PointMassTask

# act_fn(obs [obs_dim], episode_input [k], key) -> action [act_dim]
ActFn = Callable[[jax.Array, jax.Array, jax.Array], jax.Array]


def rollout(task: PointMassTask, act_fn: ActFn, key: jax.Array, hidden: jax.Array,
            episode_inputs: jax.Array | None = None) -> Deployments:
    """Play every episode of `hidden` [N, M] once; episode (n, m) sees episode_inputs[n, m].

    All N*M episodes run at once: vmap over deployments and episodes, scan over the H steps.
    Episodes are independent resets, so a policy whose input depends on earlier episodes
    (closed loop) is rolled out one deployment step at a time by the caller.
    """
    n, m = hidden.shape
    if episode_inputs is None:
        episode_inputs = jnp.zeros((n, m, 0), jnp.float32)

    def episode(key: jax.Array, z: jax.Array, episode_input: jax.Array):
        reset_key, act_key = jax.random.split(key)

        def step(obs, step_key):
            action = act_fn(obs, episode_input, step_key)
            next_obs, reward = task.step(obs, action, z)
            return next_obs, (obs, action, reward, next_obs)

        _, (obs, action, reward, next_obs) = jax.lax.scan(
            step, task.reset(reset_key, z), jax.random.split(act_key, task.horizon))
        return obs, action, reward, next_obs

    keys = jax.random.split(key, (n, m))
    obs, action, reward, next_obs = jax.vmap(jax.vmap(episode))(keys, hidden, episode_inputs)
    valid = jnp.ones((n, m, task.horizon), bool)
    return Deployments(obs, jnp.clip(action, -task.max_action, task.max_action), reward, next_obs,
                       valid, jnp.zeros_like(valid), hidden.astype(jnp.float32))


# belief_fn(the episode's first transitions [T, F] as transition_features, valid [T]) -> [k]
BeliefFn = Callable[[jax.Array, jax.Array], jax.Array]


def belief_rollout(task: PointMassTask, act_fn: ActFn, belief_fn: BeliefFn, key: jax.Array,
                   hidden: jax.Array, inference_steps: int) -> Deployments:
    """`rollout` for a policy whose input is a belief over the episode it is playing.

    Step t's input is belief_fn of the episode's first min(t, T) transitions, T =
    `inference_steps`, so the belief is frozen after T steps (BOReL--, ContraBAR--). The
    transitions are recorded as `transition_features` makes them, the action clipped to the
    bound, so that the belief sees what it was trained on.
    """
    n, m = hidden.shape
    feature_dim = 2 * task.obs_dim + task.act_dim + 1
    slots = jnp.arange(inference_steps)

    def episode(key: jax.Array, z: jax.Array):
        reset_key, act_key = jax.random.split(key)

        def step(carry, step_key):
            obs, prefix, t = carry
            action = act_fn(obs, belief_fn(prefix, slots < t), step_key)
            action = jnp.clip(action, -task.max_action, task.max_action)
            next_obs, reward = task.step(obs, action, z)
            row = jnp.concatenate([obs, action, reward[None], next_obs])
            prefix = jnp.where((slots == t)[:, None], row[None], prefix)
            return (next_obs, prefix, t + 1), (obs, action, reward, next_obs)

        start = (task.reset(reset_key, z), jnp.zeros((inference_steps, feature_dim)), 0)
        _, played = jax.lax.scan(step, start, jax.random.split(act_key, task.horizon))
        return played

    keys = jax.random.split(key, (n, m))
    obs, action, reward, next_obs = jax.vmap(jax.vmap(episode))(keys, hidden)
    valid = jnp.ones((n, m, task.horizon), bool)
    return Deployments(obs, action, reward, next_obs, valid, jnp.zeros_like(valid),
                       hidden.astype(jnp.float32))
