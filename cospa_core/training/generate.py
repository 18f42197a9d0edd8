"""Deployments generated in process: what a task can simulate, and datasets recorded in JAX.

The fast path of benchmarks and tests: the point masses' behaviour policy plays whole archives
in one jitted program (the legged robots record through cospa_core.sim.rollout). The trainer
reads bags only; `cospa bags generate` writes these same arrays as bags.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from cospa_core.config import PipelineConfig
from cospa_core.deployments import (
    Deployments,
)
from cospa_core.learners import td3
from cospa_core.sim.point_mass import ActFn, rollout
from cospa_core.tasks.interface import Task
from cospa_core.tasks.legged import MujocoTask
from cospa_core.tasks.point_mass import PointMassTask
from cospa_core.tasks.robot import RobotTask
from cospa_core.tasks.schedules import sample_hidden_parameters


def has_jax_dynamics(task: Task) -> bool:
    """True when the pipeline can train a behaviour policy and record deployments of the task
    inside one JAX program (the point masses); a legged robot's archive is recorded first."""
    return isinstance(task, PointMassTask)


def require_jax_dynamics(task: Task, what: str) -> None:
    """Raise ValueError, saying what to do instead, unless the task `has_jax_dynamics`."""
    if isinstance(task, RobotTask):
        raise ValueError(f'{what} plays the task in simulation, and {task.name!r} is a robot '
                         'of your own, simulated nowhere here: record its deployments on the '
                         'robot (its own controller driving it, the logger node recording; '
                         'docs/bag-format.md), then `cospa train --bags DIR`')
    if not has_jax_dynamics(task):
        raise ValueError(f'{what} plays the task in JAX, as the point-mass tasks are; '
                         f'{task.name!r} is not: record its deployments with '
                         '`cospa bags generate --task TASK --out DIR` (or over ROS, with the '
                         'simulator node and the logger), then `cospa train --bags DIR`')


def can_evaluate(task: Task) -> bool:
    """True when trained policies can be scored on the task in process: the point masses in
    JAX, the legged robots in MuJoCo (cospa_core.training.evaluate_legged)."""
    return has_jax_dynamics(task) or isinstance(task, MujocoTask)


def require_evaluator(task: Task, what: str) -> None:
    """Raise ValueError, saying what to do instead, unless the task `can_evaluate`."""
    if not can_evaluate(task):
        raise ValueError(f'{what} replays held-out deployments in simulation, which task '
                         f'{task.name!r} has none of: deploy the policy with the policy node '
                         'and record its deployments with the logger')


def generate_deployments(task: PointMassTask, config: PipelineConfig, key: jax.Array,
                         progress: bool = True) -> tuple[Deployments, dict, dict]:
    """Train the behaviour policy (blind to z) and record `config.n_deployments` with noise."""
    require_jax_dynamics(task, 'generating deployments')
    train_key, z_key, record_key = jax.random.split(key, 3)
    params, metrics = td3.train_behaviour(task, config.behaviour, train_key, progress=progress)
    deployments = record_deployments(task, config, params, z_key, record_key)
    return deployments, params, metrics


def record_deployments(task: PointMassTask, config: PipelineConfig, behaviour: dict,
                       z_key: jax.Array, record_key: jax.Array) -> Deployments:
    """`config.n_deployments` played by the behaviour policy with its exploration noise."""
    act_fn = td3.behaviour_act_fn(config.behaviour, behaviour, task.max_action, None)
    return play_with_noise_levels(task, config, act_fn, z_key, record_key)


def play_with_noise_levels(task: PointMassTask, config: PipelineConfig, act_fn: ActFn,
                           z_key: jax.Array, record_key: jax.Array) -> Deployments:
    """`config.n_deployments` on the task's schedule played by act_fn, each episode at an
    exploration noise std (its episode_input[0]) drawn from `config.behaviour_noise_levels`;
    with none, every episode at `behaviour.expl_noise`."""
    hidden = sample_hidden_parameters(z_key, task.schedule, config.n_deployments,
                                      task.episodes_per_deployment, config.random_phase)
    levels = jnp.asarray(config.behaviour_noise_levels or (config.behaviour.expl_noise,),
                         jnp.float32)
    level = jax.random.randint(jax.random.fold_in(z_key, 1), hidden.shape, 0, len(levels))
    return jax.jit(lambda k, z, std: rollout(task, act_fn, k, z, std))(
        record_key, hidden, levels[level][..., None]).to_numpy()
