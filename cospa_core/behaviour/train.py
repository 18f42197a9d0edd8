"""Which learner trains a task's behaviour policy, the blind policy that records its archives.

One choice for `cospa behaviour` and the benchmarks: the point masses train TD3
(cospa_core/learners/td3.py); the Ants train SAC or TD3 with MuJoCo in the loop
(behaviour/legged.py, resumable from `state_dir`); Barkour's trotting gait is distilled into
the network (behaviour/gait.py), as no learner here reaches a walk on this CPU.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import jax
import numpy as np

from cospa_core.policy.deployed import save_behaviour_checkpoint
from cospa_core.tasks.interface import Task
from cospa_core.tasks.legged import MujocoTask
from cospa_core.training.configs import (
    DEFAULT_BEHAVIOUR_ALGORITHM,
    PipelineConfig,
    mujoco_behaviour_config,
)

GAIT_SIZES = {'tiny': {'rounds': 1, 'episodes': 5, 'steps': 200}}  # else distill's defaults


@dataclass(frozen=True)
class TrainedBehaviour:
    actor: dict[str, Any]  # networks.Actor's params, as the policy node loads them
    expl_noise: float  # the noise it records with
    learner: dict[str, Any] | None  # what the checkpoint records of its learner (None: the
    # point-mass TD3 of the checkpoint's config, save_behaviour_checkpoint's default)
    summary: str  # one line on how training ended


def learner_of(task: Task) -> str:
    """'gait' (Barkour), 'mujoco' (the Ants: SAC or TD3) or 'td3' (the point masses)."""
    if isinstance(task, MujocoTask):
        return 'gait' if task.robot == 'barkour' else 'mujoco'
    return 'td3'


def check_behaviour_learner(task: Task, algorithm: str | None) -> None:
    """ValueError, before any training, where the task has no learner here or `algorithm`
    (td3 or sac, an Ant's learner) does not apply to it."""
    learner = learner_of(task)
    if algorithm is not None and learner != 'mujoco':
        own = 'the gait of cospa_core/behaviour/gait.py' if learner == 'gait' else 'TD3'
        raise ValueError(f"--algorithm chooses an Ant's learner; {task.name} trains with {own}: "
                         'drop --algorithm')
    if learner == 'td3':
        from cospa_core.training.generate import require_jax_dynamics
        require_jax_dynamics(task, '`cospa behaviour`')


def train_task_behaviour(task: Task, config: PipelineConfig, budget: str = 'fast',
                         algorithm: str | None = None, seed: int = 0,
                         state_dir: Path | None = None, save_every: int = 50_000,
                         progress: bool = True) -> TrainedBehaviour:
    """Train the task's behaviour policy (`check_behaviour_learner` first). `state_dir` keeps
    an Ant's training state every `save_every` env steps, to resume."""
    check_behaviour_learner(task, algorithm)
    learner = learner_of(task)
    if learner == 'gait':
        from cospa_core.behaviour.gait import (
            EXPLORATION_NOISE,
            GaitParameters,
            distill,
            gait_metadata,
        )
        actor, losses = distill(task, GaitParameters(), seed=seed, progress=progress,
                                **GAIT_SIZES.get(budget, {}))
        return TrainedBehaviour(actor, EXPLORATION_NOISE, gait_metadata(GaitParameters()),
                                'the trotting gait of cospa_core/behaviour/gait.py as a network, '
                                f'imitation error {losses[-1]:.2g}')
    if learner == 'mujoco':
        from cospa_core.behaviour.legged import learner_metadata, train_behaviour
        behaviour = mujoco_behaviour_config(budget, algorithm or DEFAULT_BEHAVIOUR_ALGORITHM)
        actor, metrics = train_behaviour(task, behaviour, seed, state_dir, save_every,
                                         progress=progress)
        final = float(np.mean(metrics['return'][-20:]))
        return TrainedBehaviour(actor, behaviour.expl_noise, learner_metadata(behaviour),
                                f'final training return {final:.1f} with noise')
    from cospa_core.learners import td3
    actor, metrics = td3.train_behaviour(task, config.behaviour, jax.random.key(seed),
                                         progress=progress)
    return TrainedBehaviour(actor, config.behaviour.expl_noise, None,
                            f'final training return {float(metrics["episode_return"][-1]):.1f} '
                            'with noise')


def save_trained_behaviour(path: Path, task: Task, config: PipelineConfig,
                           trained: TrainedBehaviour) -> Path:
    """The checkpoint the policy node's behaviour mode and `--behaviour` load."""
    return save_behaviour_checkpoint(path, task, config, trained.actor, trained.expl_noise,
                                     learner=trained.learner)
