"""TD3 (Fujimoto et al. 2018), the legged robots' behaviour learner in behaviour.legged's loop.

The defaults are the COSPA reference's behaviour TD3 for the Ants: many envs and few updates
(96 envs, 16 steps each, then 8 updates: about 0.005 updates per env step, 10M steps). With 8
envs and an update every 2 transitions, the Ant stood still for the whole hour
(results/sim.json, docs/results.md). The update is td3_core's, shared with td3.py and
td3bc.py; this file gives the loop its four functions: init_learner, make_act, make_learn and
actor_params.
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import jax
import optax

from cospa_core.config import OnlineCadence
from cospa_core.learners import td3_core
from cospa_core.learners.td3 import Transition
from cospa_core.networks import Actor, DoubleCritic
from cospa_core.tasks.legged import MujocoTask

NAME = 'TD3'


@dataclass(frozen=True)
class MujocoTD3Config(OnlineCadence):
    """Hyperparameters; the defaults are the COSPA reference's behaviour TD3 for the Ants."""

    n_envs: int = 96
    total_env_steps: int = 10_000_000  # transitions, summed over envs
    warmup_env_steps: int = 25 * 96    # uniform random actions, no updates
    steps_per_iteration: int = 16      # control steps of every env between update phases
    update_every: int = 192            # transitions per gradient update
    buffer_size: int = 2_000_000       # the ring keeps the latest transitions
    hidden: tuple[int, ...] = (256, 256)
    lr: float = 1e-3
    gamma: float = 0.99
    tau: float = 0.005
    batch_size: int = 256
    policy_freq: int = 2
    expl_noise: float = 0.1            # normalised action units; also the recording noise
    expl_noise_clip: float = 0.1
    policy_noise: float = 0.1          # target smoothing
    noise_clip: float = 0.1


def _networks(task: MujocoTask, config: MujocoTD3Config) -> tuple[Actor, DoubleCritic]:
    return Actor(config.hidden, task.act_dim), DoubleCritic(config.hidden)


def _optimizers(config: MujocoTD3Config) -> tuple[optax.GradientTransformation, ...]:
    return optax.adam(config.lr), optax.adam(config.lr)


def init_learner(task: MujocoTask, config: MujocoTD3Config, key: jax.Array) -> td3_core.Learner:
    """Fresh networks, their targets and Adam states."""
    actor_key, critic_key = jax.random.split(key)
    return td3_core.init_learner(*_networks(task, config), *_optimizers(config), actor_key,
                                 critic_key, task.obs_dim, task.act_dim)


def make_act(task: MujocoTask, config: MujocoTD3Config
             ) -> Callable[[dict, jax.Array, jax.Array], jax.Array]:
    """act(actor params, obs [n, obs_dim], key) -> the actor's actions in [-1, 1] with
    exploration noise."""
    actor, _ = _networks(task, config)

    def act(params: dict, obs: jax.Array, key: jax.Array) -> jax.Array:
        return td3_core.perturb(key, actor.apply(params, obs), config.expl_noise,
                                config.expl_noise_clip)

    return act


def make_learn(task: MujocoTask, config: MujocoTD3Config) -> Callable[
        [td3_core.Learner, Callable[[jax.Array], Transition], jax.Array],
        tuple[td3_core.Learner, dict]]:
    """learn(learner, sample, key) -> (learner, metrics): updates_per_iteration updates, each
    on a batch that `sample(key)` draws from the replay buffer."""
    actor, critic = _networks(task, config)

    def policy_loss(params: dict, critic_params: dict, batch: Transition) -> jax.Array:
        q1, _ = critic.apply(critic_params, batch.obs, actor.apply(params, batch.obs))
        return -q1.mean()

    iteration = td3_core.make_iteration(config, actor, critic, *_optimizers(config), policy_loss)

    def learn(learner: td3_core.Learner, sample: Callable[[jax.Array], Transition],
              key: jax.Array) -> tuple[td3_core.Learner, dict]:
        def body(learner: td3_core.Learner, key: jax.Array):
            return iteration(learner, sample, jax.random.split(key, 2 * config.policy_freq + 1))

        learner, (critic_loss, actor_loss, q) = jax.lax.scan(
            body, learner, jax.random.split(key, config.updates_per_iteration
                                            // config.policy_freq))
        return learner, {'critic_loss': critic_loss.mean(), 'actor_loss': actor_loss.mean(),
                         'q': q.mean()}

    return learn


def actor_params(learner: td3_core.Learner) -> dict:
    """The deterministic actor's parameters (networks.Actor), for checkpoints."""
    return learner.actor
