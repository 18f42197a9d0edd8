"""What every task says about its robot: the one interface of the point-mass and MuJoCo tasks.

The pipeline, the bag format, the checkpoints and the nodes see a task only through `Task`, so
one code path serves a point mass, an Ant, a quadruped and a real robot's archive. A task turns
what the robot publishes (`RobotState`, plus the commands it was sent) into observations and,
where the messages determine it, rewards: one conversion for bags and live nodes alike.
"""
from __future__ import annotations

from typing import NamedTuple, Protocol

import numpy as np

from cospa_core.tasks.schedules import Schedule

ODOMETRY_DIM = 13  # nav_msgs/Odometry: position xyz, orientation xyzw, twist (linear, angular)


class RobotState(NamedTuple):
    """What a robot publishes per control step, [..., n] each; the measurement after a step.

    `velocity` is [..., 0] for a task that does not use it, and `odometry` [..., 0] for a
    fixed-base task (no /odom).
    """

    position: np.ndarray  # JointState.position [..., J], in the task's joint order
    velocity: np.ndarray  # JointState.velocity [..., J] or [..., 0]
    odometry: np.ndarray  # Odometry [..., 13]: pose (xyz, quaternion xyzw), twist in the base frame


class RobotEpisodes(NamedTuple):
    """K episodes as the robot published them, H steps each (a fallen robot lies still)."""

    states: RobotState    # s_0..s_H: position, velocity [K, H+1, J], odometry [K, H+1, 13]
    commands: np.ndarray  # float64 [K, H, J]: /commands, c_t sent with s_t
    rewards: np.ndarray   # float32 [K, H]: r_t, published with s_{t+1}
    hidden: np.ndarray    # float32 [K]: the z each episode ran under

    def select(self, index: np.ndarray | slice) -> RobotEpisodes:
        return RobotEpisodes(RobotState(*(x[index] for x in self.states)),
                             self.commands[index], self.rewards[index], self.hidden[index])


class Task(Protocol):
    """One DP-MDP as the rest of the project sees it."""

    name: str
    horizon: int                  # H: steps per episode
    episodes_per_deployment: int  # M
    schedule: Schedule            # of z, from episode to episode; a robot of one's own may
                                  # declare none (reading it then raises, saying what needs it)
    max_action: float             # policy actions lie in [-max_action, max_action]

    @property
    def dynamics(self) -> str:
        """The built-in task whose dynamics (and default hyperparameters) this task has; for
        a robot of one's own (tasks/robot.py), the one whose training defaults it takes."""

    @property
    def joint_names(self) -> tuple[str, ...]:
        """The order of JointState arrays and of commands."""

    @property
    def needs_odometry(self) -> bool:
        """A floating base: /odom (nav_msgs/Odometry) beside /joint_states."""

    @property
    def needs_velocity(self) -> bool:
        """Observations use JointState.velocity, so every state must carry it."""

    @property
    def history(self) -> int:
        """How many of the latest states (and commands between them) one observation needs."""

    @property
    def obs_dim(self) -> int: ...

    @property
    def act_dim(self) -> int: ...

    @property
    def safe_command(self) -> np.ndarray:
        """The documented command that holds the robot still (the watchdog sends it)."""

    @property
    def reward_observable(self) -> bool:
        """The reward is a function of the recorded states and commands, so an archive may
        omit /reward; False where it needs z (the point-mass goals)."""

    def observation(self, states: RobotState, commands: np.ndarray) -> np.ndarray:
        """Observations [..., T, obs_dim] of states [..., T, .] and commands [..., >= T-1, J]."""

    def reward(self, states: RobotState, commands: np.ndarray) -> np.ndarray:
        """r_t [..., T] of states s_0..s_T [..., T+1, .] and commands [..., T, J]."""

    def terminated(self, states: RobotState) -> np.ndarray:
        """bool [..., T]: the state ends the episode (a fall), not a time limit."""

    def command(self, action: np.ndarray) -> np.ndarray:
        """The /commands values (float64, joint order) of policy actions."""

    def action(self, command: np.ndarray) -> np.ndarray:
        """The policy action that a recorded command carried out (the inverse of `command`)."""
