"""SAC (Haarnoja et al. 2018), with a learned temperature, as a legged robot's behaviour learner.

One of the two learners of behaviour.legged's loop (the other is td3_mujoco.py). TD3's Ant
learns to stand and stays there once its exploration noise no longer moves it off that
optimum (docs/results.md); SAC's entropy term, held at a target of -act_dim nats by the learned
temperature alpha, keeps it exploring. As in SAC's paper, an update per transition (there from
one env; here 8 envs take 4 steps each, then 32 updates), after 10k random steps; Adam at 3e-4
for the actor and 1e-3 for the critics and the temperature, as CleanRL's.

The actor is a tanh-squashed Gaussian. Its mean is a networks.Actor (the same Dense layers,
the head named `out`), so the deterministic policy the loop returns, tanh(mean), is what the
policy node's behaviour mode loads; the log-std head is dropped there.
"""
from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax

from cospa_core.config import OnlineCadence
from cospa_core.learners.td3 import Transition
from cospa_core.networks import HEAD_INIT, HIDDEN_INIT, DoubleCritic
from cospa_core.tasks.legged import MujocoTask

NAME = 'SAC'
LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0


@dataclass(frozen=True)
class MujocoSACConfig(OnlineCadence):
    """Hyperparameters: an update per transition, from 8 envs x 4 steps at a time."""

    n_envs: int = 8
    total_env_steps: int = 750_000     # transitions, summed over envs: an hour on 2 cores (2489)
    warmup_env_steps: int = 10_000     # uniform random actions, no updates
    steps_per_iteration: int = 4       # control steps of every env between update phases
    update_every: int = 1              # transitions per gradient update
    buffer_size: int = 1_000_000       # the ring keeps the latest transitions
    hidden: tuple[int, ...] = (256, 256)
    actor_lr: float = 3e-4
    critic_lr: float = 1e-3
    alpha_lr: float = 1e-3
    gamma: float = 0.99
    tau: float = 0.005
    batch_size: int = 256
    policy_freq: int = 1               # an actor and temperature step per critic step
    expl_noise: float = 0.1            # the recording noise, added to tanh(mean) as for TD3

    def __post_init__(self) -> None:
        if self.policy_freq != 1:
            raise ValueError(f'policy_freq {self.policy_freq}: SAC here steps its actor and '
                             'temperature with every critic step (policy_freq 1)')
        super().__post_init__()


class GaussianActor(nn.Module):
    """s -> (mean, log_std) of the Gaussian before the tanh; log_std in [-5, 2]."""

    hidden: tuple[int, ...]
    act_dim: int

    @nn.compact
    def __call__(self, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
        x = obs
        for width in self.hidden:
            x = nn.relu(nn.Dense(width, kernel_init=HIDDEN_INIT)(x))
        mean = nn.Dense(self.act_dim, kernel_init=HEAD_INIT, name='out')(x)
        raw = nn.Dense(self.act_dim, kernel_init=HEAD_INIT, name='log_std')(x)
        return mean, LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN) * (jnp.tanh(raw) + 1.0)


class Learner(NamedTuple):
    """The actor, the twin critic and its Polyak target, log alpha, and their Adam states."""

    actor: dict
    critic: dict
    critic_target: dict
    log_alpha: jax.Array
    actor_opt: optax.OptState
    critic_opt: optax.OptState
    alpha_opt: optax.OptState


def _networks(task: MujocoTask, config: MujocoSACConfig) -> tuple[GaussianActor, DoubleCritic]:
    return GaussianActor(config.hidden, task.act_dim), DoubleCritic(config.hidden)


def _optimizers(config: MujocoSACConfig) -> tuple[optax.GradientTransformation, ...]:
    return optax.adam(config.actor_lr), optax.adam(config.critic_lr), optax.adam(config.alpha_lr)


def sample_action(actor: GaussianActor, params: dict, obs: jax.Array,
                  key: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(a, log pi(a|s)): a = tanh(u), u ~ N(mean, std^2), with the tanh's change of volume."""
    mean, log_std = actor.apply(params, obs)
    noise = jax.random.normal(key, mean.shape)
    u = mean + jnp.exp(log_std) * noise
    gaussian = -0.5 * noise ** 2 - log_std - 0.5 * math.log(2 * math.pi)
    # log(1 - tanh(u)^2), written so that it stays finite for large |u|
    squash = 2.0 * (math.log(2.0) - u - jax.nn.softplus(-2.0 * u))
    return jnp.tanh(u), jnp.sum(gaussian - squash, -1)


def init_learner(task: MujocoTask, config: MujocoSACConfig, key: jax.Array) -> Learner:
    """Fresh networks, the critic's target as a copy, alpha = 1, Adam states."""
    actor, critic = _networks(task, config)
    actor_tx, critic_tx, alpha_tx = _optimizers(config)
    actor_key, critic_key = jax.random.split(key)
    obs, action = jnp.zeros((1, task.obs_dim)), jnp.zeros((1, task.act_dim))
    actor_params = actor.init(actor_key, obs)
    critic_params = critic.init(critic_key, obs, action)
    log_alpha = jnp.zeros(())
    return Learner(actor_params, critic_params, jax.tree.map(jnp.copy, critic_params),
                   log_alpha, actor_tx.init(actor_params), critic_tx.init(critic_params),
                   alpha_tx.init(log_alpha))


def make_act(task: MujocoTask, config: MujocoSACConfig
             ) -> Callable[[dict, jax.Array, jax.Array], jax.Array]:
    """act(actor params, obs [n, obs_dim], key) -> a sample of the policy, in [-1, 1]."""
    actor, _ = _networks(task, config)

    def act(params: dict, obs: jax.Array, key: jax.Array) -> jax.Array:
        return sample_action(actor, params, obs, key)[0]

    return act


def make_learn(task: MujocoTask, config: MujocoSACConfig) -> Callable[
        [Learner, Callable[[jax.Array], Transition], jax.Array], tuple[Learner, dict]]:
    """learn(learner, sample, key) -> (learner, metrics): updates_per_iteration updates, each
    a critic, an actor and a temperature step on a batch that `sample(key)` draws."""
    actor, critic = _networks(task, config)
    actor_tx, critic_tx, alpha_tx = _optimizers(config)
    target_entropy = -float(task.act_dim)

    def update(learner: Learner, batch: Transition,
               key: jax.Array) -> tuple[Learner, dict[str, jax.Array]]:
        next_key, actor_key = jax.random.split(key)
        alpha = jnp.exp(learner.log_alpha)
        next_action, next_log_pi = sample_action(actor, learner.actor, batch.next_obs, next_key)
        next_q = jnp.minimum(*critic.apply(learner.critic_target, batch.next_obs, next_action))
        target = batch.reward + config.gamma * jnp.where(batch.terminal, 0.0,
                                                         next_q - alpha * next_log_pi)

        def critic_loss_fn(params: dict) -> tuple[jax.Array, jax.Array]:
            q1, q2 = critic.apply(params, batch.obs, batch.action)
            return ((q1 - target) ** 2).mean() + ((q2 - target) ** 2).mean(), q1.mean()

        (critic_loss, q), grads = jax.value_and_grad(critic_loss_fn, has_aux=True)(
            learner.critic)
        updates, critic_opt = critic_tx.update(grads, learner.critic_opt)
        critic_params = optax.apply_updates(learner.critic, updates)

        def actor_loss_fn(params: dict) -> tuple[jax.Array, jax.Array]:
            action, log_pi = sample_action(actor, params, batch.obs, actor_key)
            q_new = jnp.minimum(*critic.apply(critic_params, batch.obs, action))
            return (alpha * log_pi - q_new).mean(), log_pi

        (actor_loss, log_pi), grads = jax.value_and_grad(actor_loss_fn, has_aux=True)(
            learner.actor)
        updates, actor_opt = actor_tx.update(grads, learner.actor_opt)
        actor_params = optax.apply_updates(learner.actor, updates)

        entropy = -jax.lax.stop_gradient(log_pi).mean()
        alpha_grad = jax.grad(lambda log_alpha: jnp.exp(log_alpha)
                              * (entropy - target_entropy))(learner.log_alpha)
        updates, alpha_opt = alpha_tx.update(alpha_grad, learner.alpha_opt)
        learner = Learner(actor_params, critic_params,
                          optax.incremental_update(critic_params, learner.critic_target,
                                                   config.tau),
                          optax.apply_updates(learner.log_alpha, updates),
                          actor_opt, critic_opt, alpha_opt)
        return learner, {'critic_loss': critic_loss, 'actor_loss': actor_loss, 'q': q,
                         'alpha': alpha, 'entropy': entropy}

    def learn(learner: Learner, sample: Callable[[jax.Array], Transition],
              key: jax.Array) -> tuple[Learner, dict]:
        def step(learner: Learner, key: jax.Array):
            batch_key, update_key = jax.random.split(key)
            return update(learner, sample(batch_key), update_key)

        learner, metrics = jax.lax.scan(step, learner,
                                        jax.random.split(key, config.updates_per_iteration))
        return learner, jax.tree.map(jnp.mean, metrics)

    return learn


def actor_params(learner: Learner) -> dict:
    """The deterministic policy tanh(mean) as networks.Actor's parameters, for checkpoints."""
    return {'params': {k: v for k, v in learner.actor['params'].items() if k != 'log_std'}}
