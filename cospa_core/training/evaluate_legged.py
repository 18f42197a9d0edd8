"""Trained policies scored on a legged task in MuJoCo: held-out deployments, open and closed loop.

The protocol is the point masses' (cospa_core.training.evaluate): each held-out deployment is
replayed under its recorded z from episode N_c on. Open loop, each episode's input comes from the
behaviour policy's recorded episodes before it (COSPA's predicted code, the Oracle's z); closed
loop, COSPA's code is predicted from the policy's own episodes, encoded as they end.
The episodes play in native MuJoCo through cospa_core.sim.rollout, the one rollout of the
legged tasks, all held-out deployments side by side.
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from cospa_core.baselines import fitting as baselines
from cospa_core.config import PipelineConfig
from cospa_core.deployments import Deployments, Normalizer, episode_returns
from cospa_core.policy.actor import actor_command, actor_layers
from cospa_core.policy.codes import episode_codes, padded_window, predict
from cospa_core.sim.rollout import BatchPolicy, play_episodes, to_deployments
from cospa_core.tasks.legged import MujocoTask

N_ENVS = 64  # simulations stepped together


# The networks are arguments, not constants of a closure: every seed runs one compiled program.

@functools.partial(jax.jit, static_argnames='max_action')
def _act(max_action: float, actor: dict, norm: Normalizer, obs: jax.Array,
         inputs: jax.Array) -> jax.Array:
    return actor_command(actor_layers(actor), norm.mean, norm.std,
                         jnp.concatenate([obs, inputs], -1), max_action, jnp)


@functools.partial(jax.jit, static_argnames=('method', 'config'))
def _beliefs(method: str, config: PipelineConfig, arrays: dict, prefix: jax.Array,
             valid: jax.Array) -> jax.Array:
    return jax.vmap(baselines.belief_function(method, config, arrays))(prefix, valid)


@functools.partial(jax.jit, static_argnames='config')
def _episode_codes(config: PipelineConfig, arrays: dict, episodes: Deployments) -> jax.Array:
    return episode_codes(config, arrays, episodes)[:, 0]


def seed_policy(task: MujocoTask, actor: dict, norm: Normalizer) -> BatchPolicy:
    """One seed's TD3+BC actor on (observation, episode input), in the task's units."""
    return lambda obs, inputs: np.asarray(_act(task.max_action, actor, norm,
                                               jnp.asarray(obs, jnp.float32),
                                               jnp.asarray(inputs, jnp.float32)))


def _seed(tree: dict, s: int) -> dict:
    return jax.tree.map(lambda x: jnp.asarray(x[s]), tree)


def open_loop_returns(task: MujocoTask, config: PipelineConfig, policy: dict,
                      held: Deployments, inputs: np.ndarray, seed: int = 0) -> np.ndarray:
    """Mean return per seed over held-out episodes N_c.. with `inputs` [S, N, M - N_c, k]."""
    n_context = config.predictor.context
    hidden = np.asarray(held.hidden)[:, n_context:].ravel()
    returns = []
    for s in range(inputs.shape[0]):
        act = seed_policy(task, _seed(policy['actor'], s),
                          Normalizer(**_seed(policy['state_norm'], s)))
        played = play_episodes(task, act, hidden, inputs[s].reshape(len(hidden), -1),
                               n_envs=N_ENVS, seed=seed)
        returns.append(_mean_return(to_deployments(played, task, episodes_per_deployment=1)))
    return np.array(returns)


def belief_open_loop_returns(task: MujocoTask, config: PipelineConfig, method: str,
                             policy: dict, held: Deployments, seed: int = 0) -> np.ndarray:
    """Mean return per seed over held-out episodes N_c.. of BOReL-- or ContraBAR--, each step's
    input the belief over the episode being played (cospa_core.baselines.fitting)."""
    hidden = np.asarray(held.hidden)[:, config.predictor.context:].ravel()
    steps = baselines.learner_config(config, method).inference_steps
    returns = []
    for s in range(policy['state_norm']['mean'].shape[0]):
        arrays = _seed(policy, s)
        act = seed_policy(task, arrays['actor'], Normalizer(**arrays['state_norm']))
        played = play_episodes(
            task, act, hidden, n_envs=N_ENVS, seed=seed, inference_steps=steps,
            belief=lambda p, v, a=arrays: np.asarray(_beliefs(method, config, a, p, v)))
        returns.append(_mean_return(to_deployments(played, task, episodes_per_deployment=1)))
    return np.array(returns)


def closed_loop_returns(task: MujocoTask, config: PipelineConfig, policy: dict,
                        held: Deployments, seed: int = 0) -> np.ndarray:
    """COSPA per seed on its own episodes: episode i's code is predicted from the policy's
    episodes before it (the behaviour's first N_c episodes start each deployment)."""
    n_context = config.predictor.context
    hidden = np.asarray(held.hidden)
    context = Deployments(*(np.asarray(x)[:, :n_context] for x in held))
    returns = []
    for s in range(policy['state_norm']['mean'].shape[0]):
        arrays = _seed(policy, s)
        act = seed_policy(task, arrays['actor'], Normalizer(**arrays['state_norm']))
        codes = np.asarray(episode_codes(config, arrays, context))
        total = []
        for i in range(n_context, hidden.shape[1]):
            window = jnp.asarray(padded_window(codes, n_context))
            code = np.asarray(predict(config.predictor, arrays['predictor'], window))
            played = play_episodes(task, act, hidden[:, i], code, n_envs=N_ENVS,
                                   seed=seed + i)
            episodes = to_deployments(played, task, episodes_per_deployment=1)
            total.append(_mean_return(episodes))
            codes = np.concatenate(
                [codes, np.asarray(_episode_codes(config, arrays, episodes))[:, None]], 1)
        returns.append(float(np.mean(total)))
    return np.array(returns)


def _mean_return(d: Deployments) -> float:
    return float(np.mean(episode_returns(d)))
