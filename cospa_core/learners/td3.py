"""The behaviour policy: TD3 (Fujimoto et al. 2018) trained online in the DP-MDP, blind to z.

n_envs point-mass environments run in lockstep, each through consecutive deployments of M
episodes of H steps, with z following the task's schedule from phase 0 in every deployment.
The policy never sees z, so it learns the best z-averaged behaviour (the paper's Blind level);
its noisy rollouts are the offline dataset.

A pure `init` / `make_update` pair, like td3bc.py and cpc.py, over a NamedTuple state that
holds the envs and a replay buffer preallocated for the whole run. `init` builds the networks
and envs and runs the warmup (a lax.scan of uniform random actions, no updates); each `update`
collects steps_per_iteration steps per env and runs the updates that keep the update-to-data
ratio at 1 / update_every. `train_behaviour` compiles `update` once and calls it in a Python
loop with a progress bar and its state donated, so the buffer is updated in place. (One
lax.scan over all iterations runs as fast but compiles more slowly and shows no progress.) The
behaviour policy is trained once per dataset, so nothing here is vmapped over seeds.

Fixes to the reference code (docs/architecture.md, "Deviations from the reference code"): the
rng is split every iteration, exploration noise is added once, warmup is counted in env
transitions like total_env_steps, and the time limit is a truncation (the target bootstraps
through it; point masses never terminate). Noise is in normalised action units [-1, 1]; the
task sees max_action times the actor's output.
"""
from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from tqdm import tqdm

from cospa_core.config import TD3Config
from cospa_core.learners import td3_core
from cospa_core.networks import Actor, DoubleCritic, actor_act_dim
from cospa_core.sim.point_mass import ActFn
from cospa_core.tasks.point_mass import PointMassTask
from cospa_core.tasks.schedules import sample_hidden_parameters


class Transition(NamedTuple):
    obs: jax.Array       # [..., obs_dim]
    action: jax.Array    # [..., act_dim], normalised
    reward: jax.Array    # [...]
    next_obs: jax.Array  # [..., obs_dim]: the true s', never an auto-reset observation
    terminal: jax.Array  # [...] bool; False at time limits


class EnvState(NamedTuple):
    """n_envs environments in lockstep: one episode step and episode index for all."""

    obs: jax.Array             # [n_envs, obs_dim]
    hidden: jax.Array          # [n_envs, M]: z of each episode of the current deployment
    step: jax.Array            # int, step within the episode
    episode: jax.Array         # int, episode within the deployment
    episode_return: jax.Array  # [n_envs], running
    last_return: jax.Array     # [n_envs, M]: latest return at each deployment step (NaN: none)


class TrainState(NamedTuple):
    learner: td3_core.Learner
    env: EnvState
    buffer: Transition  # preallocated, [capacity, ...]
    size: jax.Array     # transitions stored so far
    rng: jax.Array


def _env_reset(task: PointMassTask, n_envs: int, key: jax.Array) -> EnvState:
    hidden_key, reset_key = jax.random.split(key)
    hidden = sample_hidden_parameters(hidden_key, task.schedule, n_envs,
                                      task.episodes_per_deployment)
    obs = jax.vmap(task.reset)(jax.random.split(reset_key, n_envs), hidden[:, 0])
    zero = jnp.zeros((), jnp.int32)
    return EnvState(obs, hidden, zero, zero, jnp.zeros(n_envs), jnp.full(hidden.shape, jnp.nan))


def _env_step(task: PointMassTask, env: EnvState, action: jax.Array,
              key: jax.Array) -> tuple[EnvState, Transition]:
    """Step every env with normalised `action`; reset at episode ends, redraw z per deployment."""
    n_envs = env.obs.shape[0]
    next_obs, reward = jax.vmap(task.step)(env.obs, task.max_action * action,
                                           env.hidden[:, env.episode])
    transition = Transition(env.obs, action, reward, next_obs, jnp.zeros(n_envs, bool))
    episode_return = env.episode_return + reward
    episode_done = env.step + 1 == task.horizon
    deployment_done = episode_done & (env.episode + 1 == task.episodes_per_deployment)
    hidden_key, reset_key = jax.random.split(key)
    hidden = jnp.where(deployment_done,
                       sample_hidden_parameters(hidden_key, task.schedule, n_envs,
                                                task.episodes_per_deployment),
                       env.hidden)
    episode = jnp.where(episode_done, (env.episode + 1) % task.episodes_per_deployment,
                        env.episode)
    reset_obs = jax.vmap(task.reset)(jax.random.split(reset_key, n_envs), hidden[:, episode])
    env = EnvState(obs=jnp.where(episode_done, reset_obs, next_obs),
                   hidden=hidden,
                   step=jnp.where(episode_done, 0, env.step + 1),
                   episode=episode,
                   episode_return=jnp.where(episode_done, 0.0, episode_return),
                   last_return=env.last_return.at[:, env.episode].set(
                       jnp.where(episode_done, episode_return, env.last_return[:, env.episode])))
    return env, transition


def _networks(task: PointMassTask, config: TD3Config) -> tuple[Actor, DoubleCritic]:
    return Actor(config.hidden, task.act_dim), DoubleCritic(config.hidden)


def _optimizers(config: TD3Config) -> tuple[optax.GradientTransformation, ...]:
    return optax.adam(config.lr), optax.adam(config.lr)


def _collect(task: PointMassTask, config: TD3Config, state: TrainState,
             random_actions: bool) -> TrainState:
    """steps_per_iteration steps of every env, written into the buffer after what it holds."""
    actor, _ = _networks(task, config)

    def step(env: EnvState, key: jax.Array) -> tuple[EnvState, Transition]:
        act_key, step_key = jax.random.split(key)
        if random_actions:
            action = jax.random.uniform(act_key, (config.n_envs, task.act_dim),
                                        minval=-1.0, maxval=1.0)
        else:
            action = td3_core.perturb(act_key, actor.apply(state.learner.actor, env.obs),
                                      config.expl_noise, config.expl_noise_clip)
        return _env_step(task, env, action, step_key)

    rng, key = jax.random.split(state.rng)
    env, batch = jax.lax.scan(step, state.env, jax.random.split(key, config.steps_per_iteration))
    batch = jax.tree.map(lambda x: x.reshape(-1, *x.shape[2:]), batch)
    buffer = jax.tree.map(
        lambda buf, x: jax.lax.dynamic_update_slice_in_dim(buf, x, state.size, 0),
        state.buffer, batch)
    return state._replace(env=env, buffer=buffer,
                          size=state.size + config.transitions_per_iteration, rng=rng)


def init(task: PointMassTask, config: TD3Config, key: jax.Array) -> TrainState:
    """Fresh networks and envs, a buffer sized for the whole run, then the warmup's
    uniform random transitions (a lax.scan, no updates)."""
    actor_key, critic_key, env_key, rng = jax.random.split(key, 4)
    learner = td3_core.init_learner(*_networks(task, config), *_optimizers(config), actor_key,
                                    critic_key, task.obs_dim, task.act_dim)
    capacity = config.total_iterations * config.transitions_per_iteration  # never overwritten
    buffer = Transition(jnp.zeros((capacity, task.obs_dim)), jnp.zeros((capacity, task.act_dim)),
                        jnp.zeros(capacity), jnp.zeros((capacity, task.obs_dim)),
                        jnp.zeros(capacity, bool))
    state = TrainState(learner, _env_reset(task, config.n_envs, env_key), buffer,
                       jnp.zeros((), jnp.int32), rng)
    state, _ = jax.lax.scan(lambda s, _: (_collect(task, config, s, random_actions=True), None),
                            state, length=config.warmup_iterations)
    return state


def make_update(task: PointMassTask,
                config: TD3Config) -> Callable[[TrainState], tuple[TrainState, dict]]:
    """update(state) -> (state, metrics): one iteration, i.e. steps_per_iteration noisy steps
    of every env, then updates_per_iteration critic updates (a lax.scan; policy_freq critic
    steps per actor step), batches sampled on the device."""
    actor, critic = _networks(task, config)

    def policy_loss(params: dict, critic_params: dict, batch: Transition) -> jax.Array:
        q1, _ = critic.apply(critic_params, batch.obs, actor.apply(params, batch.obs))
        return -q1.mean()

    iteration = td3_core.make_iteration(config, actor, critic, *_optimizers(config), policy_loss)

    def train_networks(state: TrainState) -> tuple[TrainState, dict]:
        def sample(key: jax.Array) -> Transition:
            index = jax.random.randint(key, (config.batch_size,), 0, state.size)
            return jax.tree.map(lambda x: x[index], state.buffer)

        def body(learner: td3_core.Learner, key: jax.Array):
            return iteration(learner, sample, jax.random.split(key, 2 * config.policy_freq + 1))

        rng, key = jax.random.split(state.rng)
        n_bodies = config.updates_per_iteration // config.policy_freq
        learner, (critic_loss, actor_loss, q) = jax.lax.scan(
            body, state.learner, jax.random.split(key, n_bodies))
        metrics = {'critic_loss': critic_loss.mean(), 'actor_loss': actor_loss.mean(),
                   'q': q.mean()}
        return state._replace(learner=learner, rng=rng), metrics

    def update(state: TrainState) -> tuple[TrainState, dict]:
        state = _collect(task, config, state, random_actions=False)
        state, metrics = train_networks(state)
        metrics['episode_return'] = jnp.nanmean(state.env.last_return)
        metrics['env_steps'] = state.size
        return state, metrics

    return update


def train_behaviour(task: PointMassTask, config: TD3Config, key: jax.Array,
                    progress: bool = True) -> tuple[dict, dict[str, np.ndarray]]:
    """Train the blind behaviour policy; (actor params, per-iteration metrics).

    metrics: env_steps (transitions so far), episode_return (mean over envs and deployment
    steps of the latest finished episode's return at that step, with exploration noise: a
    moving window of one deployment, as z depends on the step), critic_loss, actor_loss, q.
    """
    update = jax.jit(make_update(task, config), donate_argnums=0)
    state = jax.jit(init, static_argnums=(0, 1))(task, config, key)
    history = []
    for _ in tqdm(range(config.train_iterations), desc=f'TD3 {task.name}',
                  disable=not progress):
        state, metrics = update(state)
        history.append(metrics)
    history = jax.device_get(history)
    metrics = {name: np.array([m[name] for m in history]) for name in history[0]}
    return state.learner.actor, metrics


def behaviour_act_fn(config: TD3Config, params: dict, max_action: float,
                     noise_std: float | None) -> ActFn:
    """act_fn(obs, episode_input, key) -> action in task units, for deployments.rollout.

    The policy is blind to z. With noise_std > 0, Gaussian noise of that std (normalised
    units, unclipped) is added before clipping to the action box; with None, each episode's
    std is its episode_input[0] (several noise levels in one archive).
    """
    actor = Actor(config.hidden, actor_act_dim(params))

    def act_fn(obs: jax.Array, episode_input: jax.Array, key: jax.Array) -> jax.Array:
        action = actor.apply(params, obs)
        std = episode_input[0] if noise_std is None else noise_std
        if noise_std is None or noise_std > 0:
            action = jnp.clip(action + std * jax.random.normal(key, action.shape), -1, 1)
        return max_action * action

    return act_fn
