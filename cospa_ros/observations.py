"""Messages <-> observation and action vectors: the one conversion for bags and live nodes.

The bag reader and the policy node both call these functions, so training and deployment can
never disagree on what a state is. For the point-mass tasks the observation is the position of
the task's joints, in `task.joint_names` order; velocity is not part of the state.
"""
from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from cospa_core.tasks import PointMassTask


def check_joint_names(names: Sequence[str], task: PointMassTask) -> None:
    """Raise ValueError unless `names` are exactly the task's joints, in the task's order."""
    got, expected = list(names), list(task.joint_names)
    if got == expected:
        return
    if sorted(got) == sorted(expected):
        reason = 'the right joints in the wrong order'
    else:
        reason = 'different joints'
    raise ValueError(f'joint names {got} are {reason} for task {task.name!r}: '
                     f'expected {expected}, in this order')


def observation_from_joint_states(names: Sequence[str], position: np.ndarray,
                                  velocity: np.ndarray | None,
                                  task: PointMassTask) -> np.ndarray:
    """The observation float32 [..., obs_dim] of JointState arrays position [..., J].

    `velocity` [..., J] (or None, or empty) is accepted for every task and unused by the
    point-mass tasks, whose state is the position alone.
    """
    del velocity  # the point-mass state is its position
    check_joint_names(names, task)
    position = np.asarray(position)
    if position.shape[-1] != task.obs_dim:
        raise ValueError(f'JointState has {position.shape[-1]} positions for '
                         f'{len(task.joint_names)} names; the arrays must have equal length')
    return position.astype(np.float32)


def joint_state_arrays(obs: np.ndarray,
                       task: PointMassTask) -> tuple[tuple[str, ...], np.ndarray, np.ndarray]:
    """(names, position float64 [..., J], velocity float64 [..., 0]) of observations."""
    obs = np.asarray(obs)
    if obs.shape[-1] != task.obs_dim:
        raise ValueError(f'observation has {obs.shape[-1]} values; task {task.name!r} has '
                         f'obs_dim {task.obs_dim}')
    return task.joint_names, obs.astype(np.float64), np.zeros((*obs.shape[:-1], 0))


def action_from_command(data: np.ndarray | Sequence[float], task: PointMassTask) -> np.ndarray:
    """The action float32 [..., act_dim] of Float64MultiArray data [..., J]."""
    data = np.asarray(data)
    if data.shape[-1] != task.act_dim:
        raise ValueError(f'command has {data.shape[-1]} values; task {task.name!r} expects '
                         f'{task.act_dim}, one per joint in the order {list(task.joint_names)}')
    return data.astype(np.float32)


def command_from_action(action: np.ndarray, task: PointMassTask) -> np.ndarray:
    """Float64MultiArray data float64 [..., J] of an action [..., act_dim], joint order."""
    action = np.asarray(action)
    if action.shape[-1] != task.act_dim:
        raise ValueError(f'action has {action.shape[-1]} values; task {task.name!r} has '
                         f'act_dim {task.act_dim}')
    return action.astype(np.float64)
