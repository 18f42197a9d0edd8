"""Messages <-> observation and action vectors: the one conversion for bags and live nodes.

The bag reader and the policy node both call these functions, so training and deployment can
never disagree on what a state is. A state is the task's JointState arrays, picked by name in
`task.joint_names` order, plus Odometry for a floating base (`robot_state`); the task's own
`observation` turns states into the policy's input (the point masses: the position alone).
"""
from __future__ import annotations

import functools
from collections.abc import Sequence

import numpy as np

from cospa_core.tasks.interface import ODOMETRY_DIM, RobotState, Task


def check_joint_names(names: Sequence[str], task: Task) -> None:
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


def task_joint_indices(names: Sequence[str], task: Task) -> np.ndarray:
    """Where each of the task's joints is in a JointState's `names`: a robot's driver (as
    ros2_control's joint_state_broadcaster) publishes all its joints, in an order of its own.
    Raises ValueError when a task joint is missing or a name repeats."""
    return _joint_indices(tuple(names), tuple(task.joint_names), task.name)


@functools.lru_cache(maxsize=64)
def _joint_indices(got: tuple[str, ...], needed: tuple[str, ...], task: str) -> np.ndarray:
    """Cached: a driver sends the same names with every state, at up to kilohertz rates."""
    repeated = sorted({n for n in got if got.count(n) > 1})
    missing = [n for n in needed if n not in got]
    if repeated or missing:
        what = f'repeat {repeated}' if repeated else f'lack the task\'s joints {missing}'
        raise ValueError(f'joint names {list(got)} {what}: task {task!r} needs each of '
                         f'{list(needed)} once')
    index = np.array([got.index(n) for n in needed], int)
    index.flags.writeable = False   # shared by every caller of the cache
    return index


def robot_state(names: Sequence[str], position: np.ndarray, velocity: np.ndarray | None,
                odometry: np.ndarray | None, task: Task) -> RobotState:
    """The checked float64 arrays [..., n] of JointState (and Odometry) messages, the task's
    joints picked by name, in the task's order (other joints are left out).

    `velocity` may be None or empty unless the task uses it; `odometry` [..., 13] (pose, then
    twist, as cospa_core.tasks.legged.odometry_of lays it out) is required for a floating base
    and ignored otherwise. Raises ValueError naming what is wrong.
    """
    index = task_joint_indices(names, task)
    position = np.asarray(position, np.float64)
    named, batch = len(names), position.shape[:-1]
    if position.shape[-1] != named:
        raise ValueError(f'JointState has {position.shape[-1]} positions for {named} names; '
                         'the arrays must have equal length')
    velocity = (np.zeros((*batch, 0)) if velocity is None else np.asarray(velocity, np.float64))
    allowed = (named,) if task.needs_velocity else (0, named)
    if velocity.shape[-1] not in allowed:
        need = 'needs one per joint' if task.needs_velocity else 'takes none or one per joint'
        raise ValueError(f'JointState has {velocity.shape[-1]} velocities for {named} names; '
                         f'task {task.name!r} {need}')
    position = position[..., index]
    velocity = velocity[..., index] if task.needs_velocity else np.zeros((*batch, 0))
    if not task.needs_odometry:
        return RobotState(position, velocity, np.zeros((*batch, 0)))
    if odometry is None or np.shape(odometry)[-1] != ODOMETRY_DIM:
        raise ValueError(f'task {task.name!r} has a floating base: every state needs its '
                         'nav_msgs/Odometry (/odom) beside the JointState')
    return RobotState(position, velocity, np.asarray(odometry, np.float64))


def odometry_values(msg: object) -> np.ndarray:
    """The 13 values [x y z, qx qy qz qw, vx vy vz, wx wy wz] of a nav_msgs/Odometry (an rclpy
    or a rosbags message alike); the twist is in the base frame (child_frame_id), as REP 105."""
    pose, twist = msg.pose.pose, msg.twist.twist
    p, q, v, w = pose.position, pose.orientation, twist.linear, twist.angular
    return np.array([p.x, p.y, p.z, q.x, q.y, q.z, q.w, v.x, v.y, v.z, w.x, w.y, w.z])


def fill_odometry(msg: object, values: np.ndarray) -> object:
    """Set a nav_msgs/Odometry's pose and twist from 13 values (`odometry_values`' order)."""
    pose, twist = msg.pose.pose, msg.twist.twist
    x = [float(v) for v in values]
    pose.position.x, pose.position.y, pose.position.z = x[0:3]
    pose.orientation.x, pose.orientation.y, pose.orientation.z, pose.orientation.w = x[3:7]
    twist.linear.x, twist.linear.y, twist.linear.z = x[7:10]
    twist.angular.x, twist.angular.y, twist.angular.z = x[10:13]
    msg.header.frame_id, msg.child_frame_id = 'odom', 'base_link'
    return msg


def joint_state_arrays(obs: np.ndarray,
                       task: Task) -> tuple[tuple[str, ...], np.ndarray, np.ndarray]:
    """(names, position float64 [..., J], velocity float64 [..., 0]) of observations, for a
    task whose observation is its joint positions (the point masses)."""
    if task.needs_odometry or task.needs_velocity or task.history > 1:
        raise ValueError(f'the observations of task {task.name!r} are not its joint positions, '
                         'so they do not determine the messages: record the robot\'s own '
                         'states (the simulator node and the logger)')
    obs = np.asarray(obs)
    if obs.shape[-1] != task.obs_dim:
        raise ValueError(f'observation has {obs.shape[-1]} values; task {task.name!r} has '
                         f'obs_dim {task.obs_dim}')
    return task.joint_names, obs.astype(np.float64), np.zeros((*obs.shape[:-1], 0))


def action_from_command(data: np.ndarray | Sequence[float], task: Task) -> np.ndarray:
    """The action float32 [..., act_dim] that Float64MultiArray data [..., J] carried out."""
    data = np.asarray(data)
    if data.shape[-1] != task.act_dim:
        raise ValueError(f'command has {data.shape[-1]} values; task {task.name!r} expects '
                         f'{task.act_dim}, one per joint in the order {list(task.joint_names)}')
    return np.asarray(task.action(data), np.float32)


def command_from_action(action: np.ndarray, task: Task) -> np.ndarray:
    """Float64MultiArray data float64 [..., J] of an action [..., act_dim], in joint order and
    inside the task's bounds."""
    action = np.asarray(action)
    if action.shape[-1] != task.act_dim:
        raise ValueError(f'action has {action.shape[-1]} values; task {task.name!r} has '
                         f'act_dim {task.act_dim}')
    return np.asarray(task.command(action), np.float64)


def latest_observation(task: Task, states: Sequence[RobotState],
                       commands: Sequence[np.ndarray]) -> np.ndarray:
    """task.observation of the latest states and the commands between them (the latest
    `task.history` of them), the same function the bag reader applies to whole episodes (the
    episode's start pads alike): the policy node's observation of now."""
    states = list(states)[-task.history:]
    n = len(states)
    commands = list(commands)[-(n - 1):] if n > 1 else []
    commands = [task.safe_command] * (n - 1 - len(commands)) + commands
    stacked = RobotState(*(np.stack(x) for x in zip(*states, strict=True)))
    commands = np.stack(commands) if commands else np.zeros((0, task.act_dim))
    return task.observation(stacked, commands)[-1]
