"""The legged robots' behaviour policy, learned online with MuJoCo in the loop.

MuJoCo steps on the host in native code (cospa_core.sim.batch.BatchedEnv: n_envs
simulations, each on the model of its episode's z), so unlike td3.py the environments cannot
sit inside the compiled program. The Python loop steps every env with the jitted, exploring
actor for steps_per_iteration control steps, then one jitted `update` writes those transitions
into a ring buffer preallocated on the device and runs the gradient updates due (one per
`update_every` transitions). The learner is the config's algorithm: TD3 (td3_mujoco.py) or
SAC (sac.py), each one file with the same four functions.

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
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from types import ModuleType
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from cospa_core.learners import sac, td3_mujoco
from cospa_core.learners.td3 import Transition
from cospa_core.policy.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from cospa_core.policy.codes import hidden_feature
from cospa_core.sim.batch import BatchedEnv
from cospa_core.tasks.legged import MujocoTask
from cospa_core.tasks.schedules import sample_hidden_parameters

BehaviourConfig = td3_mujoco.MujocoTD3Config | sac.MujocoSACConfig
# The learners by name (configs' `algorithm`), and by their config's type.
CONFIGS: dict[str, type] = {'td3': td3_mujoco.MujocoTD3Config,
                            'sac': sac.MujocoSACConfig}
LEARNERS: dict[type, ModuleType] = {CONFIGS['td3']: td3_mujoco, CONFIGS['sac']: sac}


class TrainState(NamedTuple):
    learner: Any        # the algorithm's networks and optimiser states
    buffer: Transition  # [capacity, ...], a ring
    count: jax.Array    # transitions stored so far (the ring holds the last `capacity`)
    rng: jax.Array


def algorithm(config: BehaviourConfig) -> ModuleType:
    """The module that implements the config's learner: td3_mujoco or sac."""
    try:
        return LEARNERS[type(config)]
    except KeyError:
        raise TypeError(f'{type(config).__name__} is not a behaviour learner\'s config; '
                        f'use one of {", ".join(c.__name__ for c in LEARNERS)}') from None


@dataclass(frozen=True)
class ZObservedTask(MujocoTask):
    """The task as a learner given z sees it: each observation ends with z standardised over
    the schedule's support, the Oracle's input (policy.codes.hidden_feature)."""

    @property
    def obs_dim(self) -> int:
        return super().obs_dim + 1


def z_observed(task: MujocoTask) -> ZObservedTask:
    return ZObservedTask(**{f.name: getattr(task, f.name) for f in fields(task)})


def learner_metadata(config: BehaviourConfig) -> dict:
    """What a behaviour checkpoint trained by this learner records of it."""
    return {'algorithm': algorithm(config).NAME.lower(), 'config': asdict(config)}


def _capacity(config: BehaviourConfig) -> int:
    return min(config.buffer_size, config.total_env_steps)


def init(task: MujocoTask, config: BehaviourConfig, key: jax.Array) -> TrainState:
    """Fresh networks and an empty buffer that holds the whole run."""
    learner_key, rng = jax.random.split(key)
    n = _capacity(config)
    buffer = Transition(jnp.zeros((n, task.obs_dim)), jnp.zeros((n, task.act_dim)),
                        jnp.zeros(n), jnp.zeros((n, task.obs_dim)), jnp.zeros(n, bool))
    return TrainState(algorithm(config).init_learner(task, config, learner_key), buffer,
                      jnp.zeros((), jnp.int32), rng)


def make_update(task: MujocoTask, config: BehaviourConfig
                ) -> Callable[[TrainState, Transition, bool], tuple[TrainState, dict]]:
    """update(state, steps, train) -> (state, metrics): store an iteration's transitions
    (`steps`, [transitions_per_iteration]) in the ring, then, if `train` (static), run
    updates_per_iteration updates on batches sampled from it."""
    learn = algorithm(config).make_learn(task, config)
    capacity = _capacity(config)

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

            learner, metrics = learn(learner, sample, key)
        return TrainState(learner, buffer, count, rng), metrics

    return update


def make_explore(task: MujocoTask, config: BehaviourConfig
                 ) -> Callable[[dict, jax.Array, jax.Array, bool], jax.Array]:
    """explore(actor params, obs [n, obs_dim], key, random) -> actions in [-1, 1]: the
    learner's exploring actions, or uniform random ones (`random`, static: the warmup)."""
    act = algorithm(config).make_act(task, config)

    def explore(params: dict, obs: jax.Array, key: jax.Array, random: bool) -> jax.Array:
        if random:
            return jax.random.uniform(key, (obs.shape[0], task.act_dim), minval=-1.0,
                                      maxval=1.0)
        return act(params, obs, key)

    return explore


def policy_act_fn(task: MujocoTask, config: BehaviourConfig
                  ) -> Callable[[dict, np.ndarray], jax.Array]:
    """act(actor params, observations [n, obs_dim]) -> the deterministic actions in [-1, 1]
    (the actor params as train_behaviour returns them: networks.Actor's)."""
    from cospa_core.networks import Actor
    return jax.jit(Actor(config.hidden, task.act_dim).apply)


class _Deployments:
    """Each env's place in its deployment: z per episode from the schedule, from phase 0."""

    def __init__(self, task: MujocoTask, n_envs: int, key: jax.Array) -> None:
        self.task, self.key = task, key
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


def train_behaviour(task: MujocoTask, config: BehaviourConfig, seed: int = 0,
                    state_dir: Path | None = None, save_every: int = 50_000,
                    progress: bool = True, log: Callable[[dict], object] | None = None,
                    max_wall_s: float | None = None, observe_z: bool = False
                    ) -> tuple[dict, dict[str, np.ndarray]]:
    """Train the blind behaviour policy; (actor params, metrics per finished episode).

    The actor params are networks.Actor's (SAC's: its mean's), as the policy node's behaviour
    mode loads them. metrics: env_steps and wall_s at each finished episode, its return (with
    exploration), its steps and z. With `state_dir`, the run resumes from the state saved
    there (same task and config) and saves to it every `save_every` env steps and at the end.
    `log` receives a summary dict every 10 iterations. With `max_wall_s`, this call stops
    after that many seconds (saving its state, to resume with another call). With
    `observe_z`, the learner is not blind: it sees z_observed(task)'s observations, what
    knowing z is worth to it (benchmarks/value_of_z.py).
    """
    learner_module = algorithm(config)
    learner_task = z_observed(task) if observe_z else task
    update = jax.jit(make_update(learner_task, config), static_argnums=2, donate_argnums=0)
    act = jax.jit(make_explore(learner_task, config), static_argnums=3)
    state, history, wall_offset = _resume(learner_task, config, seed, state_dir)
    _, act_root, schedule_root = _streams(seed)
    env = BatchedEnv(task, config.n_envs, seed=seed + int(state.count))
    deployments = _Deployments(task, config.n_envs,
                               jax.random.fold_in(schedule_root, int(state.count)))

    def observed(obs: np.ndarray) -> np.ndarray:
        return np.concatenate([obs, hidden_feature(task, env.z)], 1) if observe_z else obs
    obs = observed(env.reset(deployments.z()))
    act_key = jax.random.fold_in(act_root, int(state.count))
    steps, returns = np.zeros(config.n_envs, int), np.zeros(config.n_envs)
    count, start = int(state.count), time.perf_counter() - wall_offset
    stop = None if max_wall_s is None else time.perf_counter() + max_wall_s
    next_save, next_log = count + save_every, count + 10 * config.transitions_per_iteration
    bar = tqdm(total=config.total_env_steps, initial=count,
               desc=f'{learner_module.NAME} {task.name}', unit='step', disable=not progress,
               smoothing=0.05)
    metrics = {}
    while count < config.total_env_steps:
        random = count < config.warmup_env_steps
        collected = []
        for _ in range(config.steps_per_iteration):
            act_key, key = jax.random.split(act_key)
            action = np.asarray(act(state.learner.actor, obs, key, random))
            next_obs, reward, fell = env.step(action)
            next_obs = observed(next_obs)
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
                obs = observed(env.reset(deployments.z(ended), ended))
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
            _save(state_dir, learner_task, config, seed, state, history,
                  time.perf_counter() - start)
        if out_of_time:
            break
    bar.close()
    metrics = {name: np.array([h[name] for h in history]) for name in
               ('env_steps', 'wall_s', 'return', 'steps', 'z')}
    return jax.device_get(learner_module.actor_params(state.learner)), metrics


def _streams(seed: int) -> tuple[jax.Array, jax.Array, jax.Array]:
    """A run's independent keys: the networks' init (and the update's rng), the actions'
    and the schedule's; the last two fold in the step count, so a resumed run draws anew."""
    return tuple(jax.random.split(jax.random.key(seed), 3))


def _kind(task: MujocoTask, config: BehaviourConfig) -> str:
    aware = '-z-observed' if isinstance(task, ZObservedTask) else ''
    return f'cospa-{algorithm(config).NAME.lower()}-mujoco{aware}-state'


def _save(path: Path, task: MujocoTask, config: BehaviourConfig, seed: int, state: TrainState,
          history: list[dict], wall_s: float) -> None:
    leaves = jax.tree.leaves(state.learner)  # networks and optimiser states, in tree order
    trees = {'learner': {str(i): leaf for i, leaf in enumerate(leaves)},
             'buffer': state.buffer._asdict(), 'count': state.count,
             'rng': jax.random.key_data(state.rng)}
    tmp = path.with_name(path.name + '.tmp')
    save_checkpoint(tmp, jax.device_get(trees), {
        'kind': _kind(task, config), 'task': task.name, 'config': asdict(config), 'seed': seed,
        'history': history, 'wall_s': wall_s})
    if path.exists():
        shutil.rmtree(path)
    tmp.rename(path)


def _resume(task: MujocoTask, config: BehaviourConfig, seed: int,
            path: Path | None) -> tuple[TrainState, list[dict], float]:
    """The saved state at `path` if it is this run's, else a fresh one; (state, history,
    wall seconds so far)."""
    fresh = init(task, config, _streams(seed)[0])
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
    this_run = (_kind(task, config), task.name, config_dict, seed)
    if ((meta.get('kind'), meta.get('task'), saved, meta.get('seed')) != this_run
            or saved_total > config.total_env_steps):
        raise CheckpointError(f'{path}: the saved training state is of another run '
                              f'({meta.get("kind")}, {meta.get("task")}, seed '
                              f'{meta.get("seed")}); remove it or pass another directory')
    leaves = [jnp.asarray(trees['learner'][str(i)]) for i in range(len(trees['learner']))]
    learner = jax.tree.unflatten(jax.tree.structure(fresh.learner), leaves)
    # A longer run than the saved one (more total_env_steps) continues into a larger buffer.
    buffer = jax.tree.map(lambda new, old: new.at[:len(old)].set(old), fresh.buffer, Transition(
        **{k: jnp.asarray(trees['buffer'][k]) for k in Transition._fields}))
    state = TrainState(learner, buffer, jnp.asarray(trees['count'], jnp.int32),
                       jax.random.wrap_key_data(jnp.asarray(trees['rng'])))
    return state, list(meta['history']), float(meta['wall_s'])
