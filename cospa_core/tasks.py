"""The paper's point-mass tasks (appendix A.1), as pure JAX functions vmappable over episodes.

State = observation = position. z never appears in the observation. Reward is computed on the
pre-step state, as in the paper: r_t = R(s_t, a_t, z). Actions are clipped to the action box.
The only episode end is the time limit H, which is a truncation, not a terminal state.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path

import jax
import jax.numpy as jnp
import yaml

from cospa_core.schedules import Schedule

DYNAMICS = ('goal1d', 'goal2d', 'wind2d')
POSITION_BOUND = 2.0
WIND_STRENGTH = 0.09
WIND_GOAL_RADIUS = 0.2


@dataclass(frozen=True)
class PointMassTask:
    """One DP-MDP: dynamics, horizon H, episodes per deployment M and the schedule of z."""

    name: str
    dynamics: str
    horizon: int
    episodes_per_deployment: int
    schedule: Schedule
    max_action: float = 0.1

    def __post_init__(self) -> None:
        if self.dynamics not in DYNAMICS:
            raise ValueError(f'unknown dynamics {self.dynamics!r}; choose one of {DYNAMICS}')

    @property
    def obs_dim(self) -> int:
        return 1 if self.dynamics == 'goal1d' else 2

    @property
    def act_dim(self) -> int:
        return self.obs_dim

    @property
    def joint_names(self) -> tuple[str, ...]:
        """The point mass as prismatic joints, in the fixed order of observations and commands."""
        return ('x',) if self.obs_dim == 1 else ('x', 'y')

    def reset(self, key: jax.Array, z: jax.Array) -> jax.Array:
        """Initial state s_0 (independent of z)."""
        del z
        if self.dynamics == 'wind2d':
            return jnp.zeros(2, jnp.float32)
        return jax.random.uniform(key, (self.obs_dim,), jnp.float32, -POSITION_BOUND,
                                  POSITION_BOUND)

    def step(self, obs: jax.Array, action: jax.Array, z: jax.Array) -> tuple[jax.Array, jax.Array]:
        """(s_{t+1}, r_t) for one step under hidden parameter z."""
        action = jnp.clip(action, -self.max_action, self.max_action)
        if self.dynamics == 'goal1d':
            reward = -jnp.abs(obs[0] - z)
            drift = jnp.zeros_like(obs)
        elif self.dynamics == 'goal2d':
            goal = jnp.stack([jnp.sin(z), jnp.cos(z)])
            reward = -jnp.linalg.norm(obs - goal)
            drift = jnp.zeros_like(obs)
        else:
            goal = jnp.array([1.0, 0.0], jnp.float32)
            reward = (jnp.linalg.norm(obs - goal) < WIND_GOAL_RADIUS).astype(jnp.float32)
            drift = WIND_STRENGTH * jnp.stack([jnp.sin(z), jnp.cos(z)])
        next_obs = jnp.clip(obs + action + drift, -POSITION_BOUND, POSITION_BOUND)
        return next_obs.astype(jnp.float32), reward.astype(jnp.float32)


TASKS: dict[str, PointMassTask] = {
    'goal1d': PointMassTask(
        'goal1d', 'goal1d', horizon=50, episodes_per_deployment=10,
        schedule=Schedule('flipflop', low=-1.0, high=1.0, sigma=0.0)),
    'goal2d': PointMassTask(
        'goal2d', 'goal2d', horizon=50, episodes_per_deployment=20,
        schedule=Schedule('triangle', low=0.0, high=1.5 * math.pi, period=8)),
    'wind2d': PointMassTask(
        'wind2d', 'wind2d', horizon=50, episodes_per_deployment=20,
        schedule=Schedule('sawtooth', low=0.0, high=2 * math.pi, period=5)),
}


def get_task(name_or_path: str) -> PointMassTask:
    """A built-in task by name, or a task defined in a YAML file (see config/custom_task.yaml)."""
    if name_or_path in TASKS:
        return TASKS[name_or_path]
    path = Path(name_or_path)
    if not path.is_file():
        raise ValueError(f'unknown task {name_or_path!r}: use one of {sorted(TASKS)} '
                         'or the path of a task YAML file')
    return task_from_dict(yaml.safe_load(path.read_text()), source=str(path))


def task_from_dict(spec: dict, source: str = '<dict>') -> PointMassTask:
    """Build a task from a mapping: optional `base` task, overrides, and a `schedule` mapping."""
    spec = dict(spec)
    base = TASKS.get(spec.pop('base', None) or spec.get('dynamics', ''), None)
    schedule_spec = spec.pop('schedule', None)
    try:
        schedule = (Schedule(**{**schedule_spec, 'values': tuple(schedule_spec.get('values', ()))})
                    if schedule_spec else base.schedule)
        fields = dataclasses.asdict(base) if base else {}
        fields.pop('schedule', None)
        fields.update(spec)
        return PointMassTask(schedule=schedule, **fields)
    except (TypeError, ValueError, AttributeError) as error:
        raise ValueError(f'{source}: invalid task definition: {error}') from None


def task_to_dict(task: PointMassTask) -> dict:
    """The JSON/YAML form of a task, stored in checkpoints and bag metadata."""
    fields = dataclasses.asdict(task)
    fields['schedule']['values'] = list(fields['schedule']['values'])
    return fields
