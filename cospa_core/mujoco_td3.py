"""The legged robots' behaviour policy: TD3 (Fujimoto et al. 2018) with MuJoCo in the loop.

MuJoCo steps on the host in native code (cospa_core.mujoco_batch.BatchedEnv: n_envs
simulations, each on the model of its episode's z), so unlike td3.py the environments cannot
sit inside the compiled program. The Python loop steps every env with the jitted, noisy actor
(`make_act`) for steps_per_iteration control steps, then one jitted `update` writes those
transitions into a ring buffer preallocated on the device and runs the gradient updates due
(one per `update_every` transitions). The defaults are the COSPA reference's for the Ants:
many envs and few updates (96 envs, 16 steps each, then 8 updates: about 0.005 updates per
env step, 10M steps). With 8 envs and an update every 2 transitions, the Ant stood still for
the whole hour (results/sim.json, docs/results.md). The learner is td3_core's, shared with
td3.py and td3bc.py.

Blind to z, as the paper's behaviour policies: each env plays deployments of M episodes whose
z follows the task's schedule from phase 0. An episode ends at the horizon (a truncation,
bootstrapped through) or at a fall (`terminated`: no bootstrap). `train_behaviour` saves its
state (learner, buffer, counters) every `save_every` env steps to a directory and resumes from
there, also into a longer run (a larger total_env_steps); the simulations restart at a fresh
episode on resume.
"""
from __future__ import annotations

import shutil
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from tqdm import tqdm

from cospa_core import td3_core
from cospa_core.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from cospa_core.mujoco_batch import BatchedEnv
from cospa_core.mujoco_tasks import MujocoTask
from cospa_core.networks import Actor, DoubleCritic
from cospa_core.schedules import sample_hidden_parameters
from cospa_core.td3 import Transition

RESUME_KIND = 'cospa-td3-mujoco-state'


@dataclass(frozen=True)
class MujocoTD3Config(td3_core.OnlineCadence):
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
    expl_noise: float = 0.1            # normalised action units
    expl_noise_clip: float = 0.1
    policy_noise: float = 0.1          # target smoothing
    noise_clip: float = 0.1


class TrainState(NamedTuple):
    learner: td3_core.Learner
    buffer: Transition  # [capacity, ...], a ring
    count: jax.Array    # transitions stored so far (the ring holds the last `capacity`)
    rng: jax.Array


def _networks(task: MujocoTask, config: MujocoTD3Config) -> tuple[Actor, DoubleCritic]:
    return Actor(config.hidden, task.act_dim), DoubleCritic(config.hidden)


def _optimizers(config: MujocoTD3Config) -> tuple[optax.GradientTransformation, ...]:
    return optax.adam(config.lr), optax.adam(config.lr)


def init(task: MujocoTask, config: MujocoTD3Config, key: jax.Array) -> TrainState:
    """Fresh networks and an empty buffer that holds the whole run."""
    actor_key, critic_key, rng = jax.random.split(key, 3)
    learner = td3_core.init_learner(*_networks(task, config), *_optimizers(config), actor_key,
                                    critic_key, task.obs_dim, task.act_dim)
    capacity = min(config.buffer_size, config.total_env_steps)
    buffer = Transition(jnp.zeros((capacity, task.obs_dim)), jnp.zeros((capacity, task.act_dim)),
                        jnp.zeros(capacity), jnp.zeros((capacity, task.obs_dim)),
                        jnp.zeros(capacity, bool))
    return TrainState(learner, buffer, jnp.zeros((), jnp.int32), rng)


def make_act(task: MujocoTask, config: MujocoTD3Config
             ) -> Callable[[dict, jax.Array, jax.Array, bool], jax.Array]:
    """act(actor params, obs [n, obs_dim], key, random) -> actions in [-1, 1]: the actor's with
    exploration noise, or uniform random (`random`, static: the warmup)."""
    actor, _ = _networks(task, config)

    def act(params: dict, obs: jax.Array, key: jax.Array, random: bool) -> jax.Array:
        if random:
            return jax.random.uniform(key, (obs.shape[0], task.act_dim), minval=-1.0,
                                      maxval=1.0)
        return td3_core.perturb(key, actor.apply(params, obs), config.expl_noise,
                                config.expl_noise_clip)

    return act


def make_update(task: MujocoTask, config: MujocoTD3Config
                ) -> Callable[[TrainState, Transition, bool], tuple[TrainState, dict]]:
    """update(state, steps, train) -> (state, metrics): store an iteration's transitions
    (`steps`, [transitions_per_iteration]) in the ring, then, if `train` (static), run
    updates_per_iteration updates on batches sampled from it."""
    actor, critic = _networks(task, config)

    def policy_loss(params: dict, critic_params: dict, batch: Transition) -> jax.Array:
        q1, _ = critic.apply(critic_params, batch.obs, actor.apply(params, batch.obs))
        return -q1.mean()

    iteration = td3_core.make_iteration(config, actor, critic, *_optimizers(config), policy_loss)
    capacity = min(config.buffer_size, config.total_env_steps)

    def update(state: TrainState, steps: Transition,
               train: bool) -> tuple[TrainState, dict]:
        index = (state.count + jnp.arange(config.transitions_per_iteration)) % capacity
        buffer = jax.tree.map(lambda buf, x: buf.at[index].set(x), state.buffer, steps)
        count = state.count + config.transitions_per_iteration
        size = jnp.minimum(count, capacity)
        rng, key = jax.random.split(state.rng)
        learner, metrics = state.learner, {}
        if train:
            def sample(key: jax.Array) -> Transition:
                rows = jax.random.randint(key, (config.batch_size,), 0, size)
                return jax.tree.map(lambda x: x[rows], buffer)

            def body(learner: td3_core.Learner, key: jax.Array):
                return iteration(learner, sample,
                                 jax.random.split(key, 2 * config.policy_freq + 1))

            learner, (critic_loss, actor_loss, q) = jax.lax.scan(
                body, learner, jax.random.split(key, config.updates_per_iteration
                                                // config.policy_freq))
            metrics = {'critic_loss': critic_loss.mean(), 'actor_loss': actor_loss.mean(),
                       'q': q.mean()}
        return TrainState(learner, buffer, count, rng), metrics

    return update


class _Deployments:
    """Each env's place in its deployment: z per episode from the schedule, from phase 0."""

    def __init__(self, task: MujocoTask, n_envs: int, seed: int) -> None:
        self.task, self.key = task, jax.random.key(seed)
        self.hidden = self._draw(n_envs)
        self.episode = np.zeros(n_envs, int)

    def _draw(self, n: int) -> np.ndarray:
        self.key, key = jax.random.split(self.key)
        return np.array(sample_hidden_parameters(key, self.task.schedule, n,
                                                 self.task.episodes_per_deployment))

    def z(self, ids: np.ndarray | None = None) -> np.ndarray:
        ids = np.arange(len(self.episode)) if ids is None else ids
        return self.hidden[ids, self.episode[ids]]

    def next_episode(self, ids: np.ndarray) -> None:
        self.episode[ids] += 1
        over = ids[self.episode[ids] == self.task.episodes_per_deployment]
        if len(over):
            self.hidden[over], self.episode[over] = self._draw(len(over)), 0


def train_behaviour(task: MujocoTask, config: MujocoTD3Config, seed: int = 0,
                    state_dir: Path | None = None, save_every: int = 50_000,
                    progress: bool = True, log: Callable[[dict], object] | None = None,
                    max_wall_s: float | None = None) -> tuple[dict, dict[str, np.ndarray]]:
    """Train the blind behaviour policy; (actor params, metrics per finished episode).

    metrics: env_steps and wall_s at each finished episode, its return (with exploration
    noise), its steps and z. With `state_dir`, the run resumes from the state saved there
    (same task and config) and saves to it every `save_every` env steps and at the end.
    `log` receives a summary dict every 10 iterations. With `max_wall_s`, this call
    stops after that many seconds (saving its state, to resume with another call).
    """
    update = jax.jit(make_update(task, config), static_argnums=2, donate_argnums=0)
    act = jax.jit(make_act(task, config), static_argnums=3)
    state, history, wall_offset = _resume(task, config, seed, state_dir)
    env = BatchedEnv(task, config.n_envs, seed=seed + int(state.count))
    deployments = _Deployments(task, config.n_envs, seed + int(state.count))
    obs = env.reset(deployments.z())
    act_key = jax.random.fold_in(jax.random.key(seed), int(state.count))
    steps, returns = np.zeros(config.n_envs, int), np.zeros(config.n_envs)
    count, start = int(state.count), time.perf_counter() - wall_offset
    stop = None if max_wall_s is None else time.perf_counter() + max_wall_s
    next_save, next_log = count + save_every, count + 10 * config.transitions_per_iteration
    bar = tqdm(total=config.total_env_steps, initial=count, desc=f'TD3 {task.name}',
               unit='step', disable=not progress, smoothing=0.05)
    metrics = {}
    while count < config.total_env_steps:
        random = count < config.warmup_env_steps
        collected = []
        for _ in range(config.steps_per_iteration):
            act_key, key = jax.random.split(act_key)
            action = np.asarray(act(state.learner.actor, obs, key, random))
            next_obs, reward, fell = env.step(action)
            steps += 1
            returns += reward
            collected.append(Transition(obs, action, reward, next_obs, fell))
            obs = next_obs
            ended = np.flatnonzero(fell | (steps == task.horizon))
            if len(ended):  # the transitions keep the true s'; the policy acts on the new s_0
                for i in ended:
                    history.append({'env_steps': count, 'wall_s': time.perf_counter() - start,
                                    'return': float(returns[i]), 'steps': int(steps[i]),
                                    'z': float(env.z[i])})
                deployments.next_episode(ended)
                obs = env.reset(deployments.z(ended), ended)
                steps[ended], returns[ended] = 0, 0.0
        count += config.transitions_per_iteration
        batch = Transition(*(np.concatenate(x).astype(np.float32 if x[0].dtype != bool
                                                     else bool)
                             for x in zip(*collected, strict=True)))
        state, metrics = update(state, batch, count >= config.warmup_env_steps)
        bar.update(config.transitions_per_iteration)
        if history:
            bar.set_postfix(ret=f'{np.mean([h["return"] for h in history[-20:]]):.0f}')
        if log is not None and count >= next_log:
            next_log += 10 * config.transitions_per_iteration
            log({'env_steps': count, 'wall_s': time.perf_counter() - start,
                 'return_last_20': float(np.mean([h['return'] for h in history[-20:]]))
                 if history else None, **{k: float(v) for k, v in metrics.items()}})
        out_of_time = stop is not None and time.perf_counter() > stop
        if state_dir is not None and (count >= next_save or count >= config.total_env_steps
                                      or out_of_time):
            next_save += save_every
            _save(state_dir, task, config, seed, state, history, time.perf_counter() - start)
        if out_of_time:
            break
    bar.close()
    metrics = {name: np.array([h[name] for h in history]) for name in
               ('env_steps', 'wall_s', 'return', 'steps', 'z')}
    return jax.device_get(state.learner.actor), metrics


def policy_act_fn(task: MujocoTask, config: MujocoTD3Config
                  ) -> Callable[[dict, np.ndarray], jax.Array]:
    """act(actor params, observations [n, obs_dim]) -> the deterministic actions in [-1, 1]."""
    return jax.jit(Actor(config.hidden, task.act_dim).apply)


def _save(path: Path, task: MujocoTask, config: MujocoTD3Config, seed: int, state: TrainState,
          history: list[dict], wall_s: float) -> None:
    leaves = jax.tree.leaves(state.learner)  # networks and Adam states, in tree order
    trees = {'learner': {str(i): leaf for i, leaf in enumerate(leaves)},
             'buffer': state.buffer._asdict(), 'count': state.count,
             'rng': jax.random.key_data(state.rng)}
    tmp = path.with_name(path.name + '.tmp')
    save_checkpoint(tmp, jax.device_get(trees), {
        'kind': RESUME_KIND, 'task': task.name, 'config': asdict(config), 'seed': seed,
        'history': history, 'wall_s': wall_s})
    if path.exists():
        shutil.rmtree(path)
    tmp.rename(path)


def _resume(task: MujocoTask, config: MujocoTD3Config, seed: int,
            path: Path | None) -> tuple[TrainState, list[dict], float]:
    """The saved state at `path` if it is this run's, else a fresh one; (state, history,
    wall seconds so far)."""
    fresh = init(task, config, jax.random.key(seed))
    if path is None or not path.exists():
        return fresh, [], 0.0
    try:
        trees, meta = load_checkpoint(path)
    except CheckpointError:
        return fresh, [], 0.0
    config_dict = {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(config).items()}
    saved = dict(meta.get('config') or {})
    saved_total = saved.pop('total_env_steps', None)
    config_dict.pop('total_env_steps')
    if (meta.get('kind'), meta.get('task'), saved, meta.get('seed')) != (
            RESUME_KIND, task.name, config_dict, seed) or saved_total > config.total_env_steps:
        raise CheckpointError(f'{path}: the saved training state is of another run '
                              f'({meta.get("task")}, seed {meta.get("seed")}); remove it or '
                              'pass another directory')
    leaves = [jnp.asarray(trees['learner'][str(i)]) for i in range(len(trees['learner']))]
    learner = jax.tree.unflatten(jax.tree.structure(fresh.learner), leaves)
    # A longer run than the saved one (more total_env_steps) continues into a larger buffer.
    buffer = jax.tree.map(lambda new, old: new.at[:len(old)].set(old), fresh.buffer, Transition(
        **{k: jnp.asarray(trees['buffer'][k]) for k in Transition._fields}))
    state = TrainState(learner, buffer, jnp.asarray(trees['count'], jnp.int32),
                       jax.random.wrap_key_data(jnp.asarray(trees['rng'])))
    return state, list(meta['history']), float(meta['wall_s'])
