"""A robot of your own, declared in YAML (config/quadruped.yaml): a `Task` with no Python.

The task says what the robot publishes and how it is commanded: its joints (order, command
limits, safe command), whether its base floats (/odom), which measurements the observation
takes, and a reward either recorded on /reward or computed from the states by named terms.
Everything is a NumPy function of the recorded messages, as the built-in robots' are
(cospa_core.tasks.legged), so a robot's archive trains and its policy deploys through the same
code. The policy acts in [-1, 1] per joint; `command` maps that onto each joint's
[lower, upper] and `action` maps a recorded command back. The YAML form, and its checks, is
cospa_core/tasks/robot_spec.py.

z is unknown on a robot, so the schedule of z is optional: without one, `schedule` raises an
error saying what needed it (the Oracle, a probe of recorded z, simulation) and how to give it.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from cospa_core.tasks.interface import RobotState
from cospa_core.tasks.legged import quat_conjugate, quat_rotate
from cospa_core.tasks.schedules import Schedule

COMMAND_MODES = ('position', 'velocity', 'effort')  # what /commands means to the driver
JOINT_FIELDS = ('position', 'velocity')             # the JointState arrays RobotState carries
UNSUPPORTED_JOINT_FIELDS = ('effort',)              # recognised, refused: not in RobotState yet
UP = np.array([0.0, 0.0, 1.0])


def base_height(odometry: np.ndarray) -> np.ndarray:
    """The base's z in the odom frame [..., 1]."""
    return odometry[..., 2:3]


def projected_gravity(odometry: np.ndarray) -> np.ndarray:
    """The unit gravity vector in the base frame [..., 3]: (0, 0, -1) when level."""
    return quat_rotate(quat_conjugate(odometry[..., 3:7]), -UP)


def up_z(odometry: np.ndarray) -> np.ndarray:
    """The world z of the base's up axis [...]: 1 upright, cos(tilt) in general."""
    return quat_rotate(odometry[..., 3:7], UP)[..., 2]


# Each odometry field of the observation: its size and its function of Odometry [..., 13].
ODOMETRY_FIELDS = {
    'base_height': (1, base_height),
    'projected_gravity': (3, projected_gravity),
    'orientation_quaternion': (4, lambda odom: odom[..., 3:7]),    # x, y, z, w (odom frame)
    'base_linear_velocity': (3, lambda odom: odom[..., 7:10]),     # base frame (REP 105)
    'base_angular_velocity': (3, lambda odom: odom[..., 10:13]),   # base frame
}


@dataclass(frozen=True)
class Joint:
    """One joint: its JointState name, its command range and safe command, what is observed."""

    name: str
    lower: float
    upper: float
    safe: float                 # the command that holds the robot still (the watchdog's)
    observe: tuple[str, ...]    # which of JOINT_FIELDS the observation takes of this joint


@dataclass(frozen=True)
class ObservationSpec:
    """What the observation takes beside the joints, and how many frames it stacks."""

    odometry: tuple[str, ...] = ()   # ODOMETRY_FIELDS, in this order
    previous_command: bool = False   # the action of the command before the state
    stacked_frames: int = 1          # the latest frames, oldest first (Barkour stacks 3)


# The reward terms: each a function of the odometry after the step, the action of the step
# and the action before it (the safe command's before the episode's first).

@dataclass(frozen=True)
class ForwardVelocity:
    """weight * exp(-|v_xy - (target, 0)|^2 / sigma), v in the base frame after the step."""

    weight: float
    target: float   # m/s, forward (the base's x)
    sigma: float    # m^2/s^2
    needs_odometry: ClassVar[bool] = True

    def __call__(self, odometry: np.ndarray, action: np.ndarray,
                 previous: np.ndarray) -> np.ndarray:
        error = np.sum((odometry[..., 7:9] - [self.target, 0.0]) ** 2, -1)
        return self.weight * np.exp(-error / self.sigma)


@dataclass(frozen=True)
class Upright:
    """weight * the world z of the base's up axis after the step (1 level, 0 on its side)."""

    weight: float
    needs_odometry: ClassVar[bool] = True

    def __call__(self, odometry: np.ndarray, action: np.ndarray,
                 previous: np.ndarray) -> np.ndarray:
        return self.weight * up_z(odometry)


@dataclass(frozen=True)
class Alive:
    """weight per step: a bonus for staying up, where falls end the episode."""

    weight: float
    needs_odometry: ClassVar[bool] = False

    def __call__(self, odometry: np.ndarray, action: np.ndarray,
                 previous: np.ndarray) -> np.ndarray:
        return np.full(action.shape[:-1], self.weight)


@dataclass(frozen=True)
class ActionRate:
    """- weight * |a_t - a_{t-1}|^2: a penalty on jerky commands."""

    weight: float
    needs_odometry: ClassVar[bool] = False

    def __call__(self, odometry: np.ndarray, action: np.ndarray,
                 previous: np.ndarray) -> np.ndarray:
        return -self.weight * np.sum((action - previous) ** 2, -1)


RewardTerm = ForwardVelocity | Upright | Alive | ActionRate
REWARD_TERMS: dict[str, type[RewardTerm]] = {
    'forward_velocity': ForwardVelocity, 'upright': Upright, 'alive': Alive,
    'action_rate': ActionRate}


@dataclass(frozen=True)
class Termination:
    """The falls that end an episode (None: no such bound); non-finite states always do."""

    max_tilt: float | None = None     # rad between the base's up axis and the world's
    min_height: float | None = None   # m, the base's z in the odom frame


@dataclass(frozen=True)
class RobotTask:
    """A robot declared in YAML; implements cospa_core.tasks.interface.Task."""

    name: str
    joints: tuple[Joint, ...]
    floating_base: bool               # /odom beside /joint_states
    command_mode: str                 # COMMAND_MODES: metadata for the driver, not learning
    horizon: int
    episodes_per_deployment: int
    control_dt: float                 # s per control step
    observation_spec: ObservationSpec
    reward_terms: tuple[RewardTerm, ...]   # none: the reward is recorded on /reward
    termination: Termination
    defaults: str                     # the built-in task whose training settings it takes
    declared_schedule: Schedule | None = None

    max_action: ClassVar[float] = 1.0

    @property
    def schedule(self) -> Schedule:
        """The schedule of z, where the YAML declares one (a robot's z is unknown)."""
        if self.declared_schedule is None:
            raise ValueError(
                f'task {self.name!r} declares no schedule of z, which the Oracle (z '
                'standardised over its values), a probe of recorded z and simulation need: '
                'add `schedule:` to its YAML (shape and values, as cospa_core/tasks/'
                'schedules.py), or train cospa,blind on an archive without z')
        return self.declared_schedule

    @property
    def dynamics(self) -> str:
        """The built-in task whose training defaults this robot takes (`defaults:`); its own
        dynamics are the robot's, simulated nowhere here."""
        return self.defaults

    @property
    def joint_names(self) -> tuple[str, ...]:
        return tuple(joint.name for joint in self.joints)

    @property
    def needs_odometry(self) -> bool:
        return self.floating_base

    @property
    def needs_velocity(self) -> bool:
        return any('velocity' in joint.observe for joint in self.joints)

    @property
    def history(self) -> int:
        """The stacked frames, and one state more for the command before the oldest frame."""
        return self.observation_spec.stacked_frames + self.observation_spec.previous_command

    @property
    def act_dim(self) -> int:
        return len(self.joints)

    @property
    def frame_dim(self) -> int:
        """The size of one frame: joint fields, odometry fields, the previous command."""
        return (sum(len(joint.observe) for joint in self.joints)
                + sum(ODOMETRY_FIELDS[name][0] for name in self.observation_spec.odometry)
                + self.act_dim * self.observation_spec.previous_command)

    @property
    def obs_dim(self) -> int:
        return self.observation_spec.stacked_frames * self.frame_dim

    @property
    def reward_observable(self) -> bool:
        """Named terms compute the reward from the states; without them /reward holds it."""
        return bool(self.reward_terms)

    @property
    def lower(self) -> np.ndarray:
        return np.array([joint.lower for joint in self.joints])

    @property
    def upper(self) -> np.ndarray:
        return np.array([joint.upper for joint in self.joints])

    @property
    def safe_command(self) -> np.ndarray:
        """The YAML's safe command per joint (default: mid-range for position control, zero
        velocity or effort otherwise), inside the limits."""
        return np.array([joint.safe for joint in self.joints])

    def command(self, action: np.ndarray) -> np.ndarray:
        """The /commands values of actions in [-1, 1]: lower + (a + 1) / 2 (upper - lower)
        per joint, the action clipped first."""
        action = np.clip(np.asarray(action, np.float64), -self.max_action, self.max_action)
        return self.lower + (action + 1.0) / 2.0 * (self.upper - self.lower)

    def action(self, command: np.ndarray) -> np.ndarray:
        """The action in [-1, 1] of a recorded command (one beyond the limits: the bound's)."""
        scaled = 2.0 * (np.asarray(command, np.float64) - self.lower) / (self.upper - self.lower)
        return np.clip(scaled - 1.0, -self.max_action, self.max_action)

    def _actions_before(self, actions: np.ndarray, steps: int) -> np.ndarray:
        """The action before each of `steps` steps: the safe command's, then actions[:-1]."""
        safe = np.broadcast_to(self.action(self.safe_command),
                               (*actions.shape[:-2], 1, self.act_dim))
        return np.concatenate([safe, actions[..., :steps - 1, :]], -2)

    def observation(self, states: RobotState, commands: np.ndarray) -> np.ndarray:
        """Observations [..., T, obs_dim] of states [..., T, .] and commands [..., >= T-1, J].

        A frame is the observed joint positions, then velocities (joint order), the odometry
        fields in the YAML's order, and the action of the command before the state (the safe
        command's at the episode's start). Frames before the first repeat it: the robot stood
        still at its first measurement.
        """
        steps = states.position.shape[-2]
        positions = [i for i, joint in enumerate(self.joints) if 'position' in joint.observe]
        velocities = [i for i, joint in enumerate(self.joints) if 'velocity' in joint.observe]
        parts = [states.position[..., positions], states.velocity[..., velocities]]
        parts += [ODOMETRY_FIELDS[name][1](states.odometry)
                  for name in self.observation_spec.odometry]
        if self.observation_spec.previous_command:
            parts.append(self._actions_before(self.action(commands), steps))
        frames = np.concatenate(parts, -1)
        return stack_frames(frames, self.observation_spec.stacked_frames).astype(np.float32)

    def reward(self, states: RobotState, commands: np.ndarray) -> np.ndarray:
        """r_t [..., T] of states s_0..s_T [..., T+1, .] and commands [..., T, J]: the sum of
        the YAML's terms, of the odometry of s_{t+1} and the actions a_t, a_{t-1}."""
        if not self.reward_terms:
            raise ValueError(f'task {self.name!r} takes its reward from /reward (`reward: '
                             'topic`): record /reward, or name reward terms in its YAML')
        action = self.action(commands)
        previous = self._actions_before(action, action.shape[-2])
        after = states.odometry[..., 1:, :]
        total = sum(term(after, action, previous) for term in self.reward_terms)
        return np.asarray(total, np.float32)

    def terminated(self, states: RobotState) -> np.ndarray:
        """bool [..., T]: tilted beyond max_tilt, the base below min_height, or a non-finite
        state."""
        ended = ~(np.isfinite(states.position).all(-1) & np.isfinite(states.velocity).all(-1)
                  & np.isfinite(states.odometry).all(-1))
        odometry, bounds = states.odometry, self.termination
        if bounds.max_tilt is not None:
            ended |= up_z(odometry) < math.cos(bounds.max_tilt)
        if bounds.min_height is not None:
            ended |= odometry[..., 2] < bounds.min_height
        return ended


def stack_frames(frames: np.ndarray, count: int) -> np.ndarray:
    """(f_{t-count+1}, ..., f_t) per step of frames [..., T, F], the first frame repeated
    before the start."""
    steps = frames.shape[-2]
    padded = np.concatenate([np.repeat(frames[..., :1, :], count - 1, -2), frames], -2)
    return np.concatenate([padded[..., i:i + steps, :] for i in range(count)], -1)
