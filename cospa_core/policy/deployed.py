"""Trained policies as checkpoints, and one seed of one loaded for deployment; ROS-free.

A policy checkpoint (`cospa_core.policy.checkpoint`) holds one method's healthy seeds, stacked along
the first axis of every array, and in its JSON the task, the joint names, the sizes and the
pipeline configuration. `load_policy` checks all of it and returns a `DeployedPolicy`: one
seed, with the jitted, pre-compiled calls a controller needs (act every step; encode an
episode and predict the next code once per episode). The policy node is thin glue over it.

The per-step forward pass is a backend's (`BACKENDS`, the policy node's `backend`): 'jax', the
checkpoint's arrays in NumPy (`forward`), or 'onnx', ONNX Runtime on the graph `cospa export`
writes (cospa_core.policy.onnx_backend sets `DeployedPolicy.actor`). Either way `act` adds the
exploration noise and the units, and the encoder and predictor stay JAX.
"""
from __future__ import annotations

import dataclasses
import functools
import typing
from pathlib import Path
from typing import Any, Protocol

import jax
import jax.numpy as jnp
import numpy as np

from cospa_core.config import PipelineConfig, with_task_action_units
from cospa_core.deployments import Deployments
from cospa_core.policy.actor import actor_forward, actor_layers
from cospa_core.policy.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from cospa_core.policy.codes import episode_codes, hidden_feature, padded_window, predict
from cospa_core.policy.drift import nearest_distances
from cospa_core.tasks.interface import Task
from cospa_core.tasks.registry import task_from_dict, task_to_dict

POLICY_KIND = 'cospa_policy'
BEHAVIOUR_KIND = 'behaviour_policy'
MODES = ('cospa', 'blind', 'oracle', 'noisy_oracle', 'behaviour')
BACKENDS = ('jax', 'onnx')   # what computes the per-step forward pass (the module docstring)


# What a checkpoint written before a setting existed trained with, where that is not today's
# default: a predictor before `full_windows_only` trained on full windows only.
OLDER_DEFAULTS = {'predictor': {'full_windows_only': True}}


def config_from_dict(spec: dict[str, Any]) -> PipelineConfig:
    """The PipelineConfig whose `to_dict()` is `spec` (as stored in a checkpoint); ValueError
    naming the part that is not a mapping."""
    def build(cls: type, name: str, values: Any) -> Any:
        if not isinstance(values, dict):
            raise ValueError(f'its config.{name} is {values!r}, not a mapping')
        fields = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: tuple(v) if isinstance(v, list) else v
                      for k, v in {**OLDER_DEFAULTS.get(name, {}), **values}.items()
                      if k in fields})
    if not isinstance(spec, dict):
        raise ValueError(f'its config is {spec!r}, not a mapping')
    nested = {name: cls for name, cls in typing.get_type_hints(PipelineConfig).items()
              if dataclasses.is_dataclass(cls)}
    # A setting this version no longer has is dropped, here and in the sections, and a
    # checkpoint written before the baselines existed has no section for them: defaults.
    fields = {f.name for f in dataclasses.fields(PipelineConfig)}
    top = {k: tuple(v) if isinstance(v, list) else v
           for k, v in spec.items() if k not in nested and k in fields}
    return PipelineConfig(**{name: build(cls, name, spec.get(name, {}))
                             for name, cls in nested.items()}, **top)


class Actor(Protocol):
    """A backend's per-step forward pass: the actor's tanh output in [-1, 1] (NaN where the
    pass gives NaN) for one observation and episode input, the state normaliser applied."""

    def __call__(self, obs: np.ndarray, episode_input: np.ndarray) -> np.ndarray: ...


class TrainedMethod(Protocol):
    """What a policy checkpoint is written from: a method's name and its seeds' arrays
    (cospa_core.training.offline_rl.MethodResult)."""

    method: str
    policy: dict[str, Any]


def save_policy_checkpoint(path: Path, task: Task, config: PipelineConfig,
                           result: TrainedMethod, seeds: list[int],
                           archives: list[str] | None = None) -> Path:
    """One method's `seeds` (indices into the result's seed axis) as a checkpoint, naming the
    archives it trained on (`cospa evaluate` holds out the same deployments)."""
    index = np.asarray(seeds)
    arrays = jax.tree.map(lambda x: np.asarray(x)[index], result.policy)
    input_dim = result.policy['actor']['params']['Dense_0']['kernel'].shape[-2] - task.obs_dim
    return save_checkpoint(path, arrays, {
        'kind': POLICY_KIND, 'method': result.method, 'task': task.name,
        'task_spec': task_to_dict(task), 'joint_names': list(task.joint_names),
        'obs_dim': task.obs_dim, 'act_dim': task.act_dim, 'input_dim': int(input_dim),
        'seeds': [int(s) for s in seeds], 'config': config.to_dict(),
        'archives': list(archives or [])})


def save_behaviour_checkpoint(path: Path, task: Task, config: PipelineConfig,
                              actor: dict, expl_noise: float | None = None,
                              learner: dict[str, Any] | None = None) -> Path:
    """The behaviour policy (blind to z) that records datasets, with its noise (`expl_noise`,
    default the point-mass TD3's). `learner` says what trained it (its algorithm and settings,
    and its `task` where that is not `task`); default: the point-mass TD3 of `config`."""
    learner = learner or {'algorithm': 'td3', 'config': dataclasses.asdict(config.behaviour)}
    # One seed, stacked like a policy checkpoint's seeds (DeployedPolicy takes arrays[seed]).
    return save_checkpoint(path, {'actor': jax.tree.map(lambda x: np.asarray(x)[None], actor)}, {
        'kind': BEHAVIOUR_KIND, 'method': 'behaviour', 'task': task.name,
        'task_spec': task_to_dict(task), 'joint_names': list(task.joint_names),
        'obs_dim': task.obs_dim, 'act_dim': task.act_dim, 'input_dim': 0, 'seeds': [0],
        'config': config.to_dict(), 'learner': {'task': task.name, **learner},
        'expl_noise': config.behaviour.expl_noise if expl_noise is None else expl_noise})


def retarget_behaviour_checkpoint(source: Path | str, task: Task, path: Path,
                                  config: PipelineConfig) -> Path:
    """The behaviour policy at `source`, trained on another drift of the same robot, saved for
    `task`, its `learner` kept (which names the task it trained on). Blind to z, it records
    any drift of its robot without retraining; only the robot (joints, observation, command
    range) must match."""
    trees, meta = load_checkpoint(source)
    if meta.get('kind') != BEHAVIOUR_KIND:
        raise CheckpointError(f'{source}: a {meta.get("kind")!r} checkpoint, not a behaviour '
                              'policy (`cospa behaviour` writes those)')
    try:
        stored = task_from_dict(meta['task_spec'], source=str(source))
        noise = float(meta['expl_noise'])
        actor = jax.tree.map(lambda x: np.asarray(x)[0], trees['actor'])
    except (KeyError, TypeError, ValueError, IndexError) as error:
        raise CheckpointError(f'{source}: incomplete behaviour checkpoint ({error})') from None
    robot = (list(stored.joint_names), stored.obs_dim, stored.act_dim, stored.max_action)
    if robot != (list(task.joint_names), task.obs_dim, task.act_dim, task.max_action):
        raise CheckpointError(
            f'{source}: a behaviour policy of {stored.name} (joints {robot[0]}, observations of '
            f'{robot[1]}, commands of {robot[2]} up to {robot[3]:g}), another robot than '
            f'{task.name}\'s (joints {list(task.joint_names)}, {task.obs_dim}, {task.act_dim} up '
            f'to {task.max_action:g})')
    return save_behaviour_checkpoint(path, task, config, actor, noise,
                                     learner=meta.get('learner', {'task': stored.name}))


_batch_forward = jax.jit(functools.partial(actor_forward, xp=jnp))


class DeployedPolicy:
    """One seed of a trained policy, ready to drive: `act` per step, `encode`/`predict` per
    episode. Every call is jitted and compiled by `warm_up`, before the first state."""

    def __init__(self, meta: dict[str, Any], arrays: dict[str, Any], seed: int,
                 noise_seed: int | None = None) -> None:
        self.meta = meta
        self.method: str = meta['method']
        self.task = task_from_dict(meta['task_spec'], source='checkpoint')
        self.config = with_task_action_units(self.task, config_from_dict(meta['config']))
        self.arrays = jax.tree.map(lambda x: jnp.asarray(x[seed]), arrays)
        self.input_dim: int = meta['input_dim']
        self.noise_std = float(meta.get('expl_noise', 0.0))
        # A behaviour policy plays each episode at one of these stds, as its archives were
        # recorded (`training.generate`); none: every episode at `noise_std`.
        self.noise_levels = self.config.behaviour_noise_levels if self.method == 'behaviour' else ()
        self._rng = np.random.default_rng(seed if noise_seed is None else noise_seed)
        # The per-step forward pass runs in NumPy: for these small MLPs it takes tens of
        # microseconds, where a jitted call's dispatch and return cost half a millisecond.
        self._layers = [(np.asarray(k, np.float64), np.asarray(b, np.float64))
                        for k, b in actor_layers(self.arrays['actor'])]
        self._jax_layers = [(jnp.asarray(k, jnp.float32), jnp.asarray(b, jnp.float32))
                            for k, b in self._layers]
        norm = self.arrays.get('state_norm')
        self._state_mean = None if norm is None else np.asarray(norm['mean'], np.float64)
        self._state_std = None if norm is None else np.asarray(norm['std'], np.float64)
        self.actor: Actor = self.forward   # the 'jax' backend; onnx_backend.use_onnx swaps it
        if self.method == 'cospa':
            self._encode = jax.jit(lambda d: episode_codes(self.config, self.arrays,
                                                                    d)[0, 0])
            self._predict = jax.jit(lambda window: predict(
                self.config.predictor, self.arrays['predictor'], window))
            self.drift_codes = np.asarray(self.arrays['drift']['codes'])
            self.drift_threshold = float(self.arrays['drift']['threshold'])

    @property
    def uses_context(self) -> bool:
        return self.method == 'cospa'

    @property
    def n_context(self) -> int:
        return self.config.predictor.context

    @property
    def latent_dim(self) -> int:
        return self.config.cpc.latent_dim

    def warm_up(self) -> None:
        """Compile every call now, so the first state is answered at full speed."""
        obs = np.zeros(self.task.obs_dim, np.float32)
        self.act(obs, self.fallback_input())
        if self.uses_context:
            self.predict(np.zeros((0, self.latent_dim), np.float32))
            h = self.task.horizon
            self.encode(np.zeros((h, self.task.obs_dim)), np.zeros((h, self.task.act_dim)),
                        np.zeros(h), np.zeros((h, self.task.obs_dim)))

    def start_episode(self) -> None:
        """A new episode: a behaviour policy with noise levels draws its std for it."""
        if self.noise_levels:
            self.noise_std = float(self._rng.choice(self.noise_levels))

    def fallback_input(self) -> np.ndarray:
        """The episode input of a mode that does not forecast one: before the first z, the
        middle of the schedule for the Oracle (zero: z is standardised); nothing for Blind.
        COSPA's input before any code is `predict` of no codes."""
        return np.zeros(self.input_dim, np.float32)

    def forward(self, obs: np.ndarray, episode_input: np.ndarray) -> np.ndarray:
        """The 'jax' backend's `Actor`: the forward pass in NumPy, in float64."""
        state = np.concatenate([np.asarray(obs, np.float64).ravel(),
                                np.asarray(episode_input, np.float64).ravel()])
        if self._state_mean is not None:
            state = (state - self._state_mean) / self._state_std
        return actor_forward(self._layers, state)

    def act(self, obs: np.ndarray, episode_input: np.ndarray) -> np.ndarray:
        """The action for `obs` in the task's units, never NaN, from the backend's forward
        pass (`actor`). With exploration noise (the behaviour mode) it may lie beyond the
        action bounds: not clipped here, for its command (`Task.command`) clips it, the one
        clip on the policy node's way out."""
        action = self.actor(obs, episode_input)
        if self.noise_std > 0:
            action = action + self.noise_std * self._rng.standard_normal(action.shape)
        return np.nan_to_num(self.task.max_action * action, nan=0.0)

    def act_batch(self, obs: np.ndarray, episode_inputs: np.ndarray) -> np.ndarray:
        """`act` for many robots at once, [n, obs_dim] and [n, input_dim]: one jitted forward
        pass (simulations stepped together; cospa_core.sim.rollout), clipped to the bounds."""
        state = np.concatenate([np.asarray(obs, np.float32),
                                np.asarray(episode_inputs, np.float32)], -1)
        if self._state_mean is not None:
            state = (state - self._state_mean) / self._state_std
        action = np.asarray(_batch_forward(self._jax_layers, jnp.asarray(state, jnp.float32)))
        if self.noise_std > 0:
            action = action + self.noise_std * self._rng.standard_normal(action.shape)
        action = np.clip(np.nan_to_num(action, nan=0.0), -1.0, 1.0)
        return self.task.max_action * action

    def oracle_input(self, z: float) -> np.ndarray:
        """The Oracle's episode input: z standardised over the schedule's support."""
        return hidden_feature(self.task, np.float32(z))

    def encode(self, obs: np.ndarray, action: np.ndarray, reward: np.ndarray,
               next_obs: np.ndarray) -> np.ndarray:
        """The standardised code [d] of one episode's transitions (any length)."""
        n = len(reward)
        length = max(self.task.horizon, 1 << max(n - 1, 0).bit_length())  # few compiles

        def pad(x: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
            out = np.zeros((length, *shape), np.float32)
            out[:n] = np.asarray(x, np.float32).reshape(n, *shape)
            return out[None, None]

        o, a = self.task.obs_dim, self.task.act_dim
        mask = np.zeros((1, 1, length), bool)
        mask[..., :n] = True
        episode = Deployments(pad(obs, (o,)), pad(action, (a,)), pad(reward, ()),
                              pad(next_obs, (o,)), mask, np.zeros_like(mask),
                              np.full((1, 1), np.nan, np.float32))
        return np.asarray(self._encode(episode))

    def predict(self, codes: np.ndarray) -> np.ndarray:
        """The next episode's code from the latest codes [k, d], k >= 0 (for k < N_c the
        window is `padded_window`'s)."""
        window = padded_window(np.reshape(codes, (-1, self.latent_dim)),
                                        self.n_context)
        return np.asarray(self._predict(window[None]))[0]

    def drift_distance(self, code: np.ndarray) -> float:
        """Distance of an episode's code to the nearest training code (drift above threshold)."""
        return float(nearest_distances(np.asarray(code)[None], self.drift_codes)[0])


def load_policy(path: Path | str, task: Task | None = None, seed: int = 0,
                noise_seed: int | None = None) -> DeployedPolicy:
    """Load and check a policy checkpoint; refuse one for another task or robot.

    `noise_seed` seeds a behaviour policy's exploration noise (default: `seed`); recording
    sessions that should not replay the same noise each take their own."""
    trees, meta = load_checkpoint(path)
    if meta.get('kind') not in (POLICY_KIND, BEHAVIOUR_KIND):
        raise CheckpointError(f'{path}: a {meta.get("kind")!r} checkpoint, not a policy; pass '
                              'a directory under <run>/checkpoints/ or a behaviour policy')
    if meta.get('method') not in MODES:
        raise CheckpointError(f'{path}: a {meta.get("method")!r} policy, a baseline for '
                              f'comparison in simulation (cospa evaluate); a robot is driven '
                              f'by one of {", ".join(MODES)}')
    try:
        stored = task_from_dict(meta['task_spec'], source=str(path))
        if meta['obs_dim'] != stored.obs_dim or meta['joint_names'] != list(stored.joint_names):
            raise CheckpointError(f'{path}: its joint names and sizes contradict its task')
        seeds = len(meta['seeds'])
        config_from_dict(meta['config'])
    except (KeyError, TypeError, ValueError) as error:
        raise CheckpointError(f'{path}: incomplete policy metadata ({error})') from None
    if task is not None:
        if list(task.joint_names) != meta['joint_names']:
            raise CheckpointError(f'{path}: trained for joints {meta["joint_names"]}, this robot '
                                  f'has {list(task.joint_names)}')
        if task.obs_dim != stored.obs_dim or task.act_dim != stored.act_dim:
            raise CheckpointError(f'{path}: trained for observations of {stored.obs_dim} and '
                                  f'commands of {stored.act_dim}, the task {task.name!r} has '
                                  f'{task.obs_dim} and {task.act_dim}')
        if task_to_dict(task) != meta['task_spec']:
            raise CheckpointError(f'{path}: trained for task {meta["task_spec"]}, not '
                                  f'{task_to_dict(task)}')
    if not 0 <= seed < seeds:
        raise CheckpointError(f'{path}: holds {seeds} seed(s), there is no seed index {seed}')
    try:
        return DeployedPolicy(meta, trees, seed, noise_seed)
    except (KeyError, TypeError, ValueError) as error:
        raise CheckpointError(f'{path}: arrays do not fit a {meta["method"]} policy '
                              f'({error!r})') from None
