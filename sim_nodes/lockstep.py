"""The simulator node's core: deployments of episodes of steps, one command at a time.

ROS-free (it imports no rclpy): sim_nodes.sim_node publishes what it returns, and a plain unit
test plays it. The stepping is the task's simulator (sim_nodes.simulators): the point masses'
jitted JAX dynamics, or MuJoCo for the legged robots.
"""
from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import jax
import numpy as np

from cospa_core.tasks.interface import RobotState, Task
from cospa_core.tasks.registry import task_to_dict
from cospa_core.tasks.schedules import sample_hidden_parameters
from cospa_ros.contract import (
    DEPLOYMENT_END,
    DEPLOYMENT_START,
    EPISODE_END,
    EPISODE_START,
    POINT_MASS_STEP_NS,
    EpisodeEvent,
)
from sim_nodes.simulators import simulator_for


@dataclass(frozen=True)
class SimTime:
    """Sim time has advanced to `stamp_ns` (/clock); it comes first in each step."""

    stamp_ns: int


@dataclass(frozen=True)
class Reward:
    """The reward r_t of the step just taken (/reward)."""

    value: float


@dataclass(frozen=True, eq=False)
class State:
    """The state s_t (/joint_states, and /odom for a floating base) at sim time `stamp_ns`."""

    state: RobotState
    stamp_ns: int


# What a run returns, in publication order: an EpisodeEvent goes to the episode topic.
Output = EpisodeEvent | SimTime | Reward | State


def command_problem(task: Task, command: np.ndarray) -> str | None:
    """Why `command` cannot drive the task's robot, or None. The values need not lie in the
    action bounds: the simulator clips them, as a robot's drivers do."""
    joints = task.joint_names
    if command.shape != (len(joints),):
        return f'command of length {command.size}; expected {len(joints)} ({", ".join(joints)})'
    if not np.isfinite(command).all():
        return f'command {command.tolist()} holds NaN or infinite values'
    return None


class LockstepRun:
    """Deployments of episodes of steps, one command at a time.

    `begin()` and `command(action)` return the outputs to publish, in order. A step returns
    SimTime, Reward r_t, State s_{t+1}, so that a node on sim time receives r_t and s_{t+1} at
    the time of s_{t+1}; the first state of an episode comes as SimTime, State. Sim time advances
    by `step_ns` with each state. An episode always has H steps, so a commander can count them:
    a robot that falls stays as it fell until the episode's end (the state repeats, the reward
    is 0), and the task's `terminated` finds the fall in the recorded states. With
    `hidden_in_events` false, the events do not reveal z (`hidden` stays the schedule's truth,
    for tests). A deployment's z and initial states depend on the seed and its id alone, so a
    run continued at `first_deployment` draws new ones, not the first run's again.
    """

    def __init__(self, task: Task, deployments: int, first_deployment: int = 0,
                 seed: int = 0, random_phase: bool = False, step_ns: int = POINT_MASS_STEP_NS,
                 hidden_in_events: bool = True) -> None:
        self.task = task
        self.first_deployment = first_deployment
        self.step_ns = step_ns
        self.hidden_in_events = hidden_in_events
        hidden_key, _ = jax.random.split(jax.random.PRNGKey(seed))  # the second: the simulator
        # Row k is deployment k's whatever the count drawn (JAX's counter-based draws).
        self.hidden = np.asarray(sample_hidden_parameters(
            hidden_key, task.schedule, first_deployment + deployments,
            task.episodes_per_deployment, random_phase))[first_deployment:]
        self.simulator = simulator_for(task, seed)
        self.deployment = self.episode = self.t = 0
        self.time_ns = 0
        self.waiting = False  # a state is out and its command is awaited
        self.fallen = False   # the robot fell in this episode
        self.state: RobotState | None = None
        self.done = False

    def warm_up(self) -> None:
        """Compile the simulator now, not on the first command."""
        self.simulator.warm_up()

    def begin(self) -> list[Output]:
        """Start the first deployment."""
        return list(self._start_deployment())

    def command(self, action: np.ndarray) -> list[Output]:
        """Step with the awaited command; then the next state, episode or deployment.
        RuntimeError when no state awaits one: the outputs would break the contract."""
        if not self.waiting:
            raise RuntimeError(f'no state awaits a command at sim time {self.where()}')
        return list(self._command(action))

    def where(self) -> str:
        """The run's place, for messages: sim time, deployment id, episode and step."""
        return (f'{self.time_ns / 1e9:.3f} s (deployment '
                f'{self.first_deployment + self.deployment}, episode {self.episode}, '
                f'step {self.t})')

    def _command(self, action: np.ndarray) -> Iterator[Output]:
        if not self.fallen:
            self.state, reward, self.fallen = self.simulator.step(np.asarray(action, np.float64))
        else:
            reward = 0.0
        state = self.state
        self.t, self.waiting = self.t + 1, False
        self.time_ns += self.step_ns
        yield SimTime(self.time_ns)
        yield Reward(reward)
        yield State(state, self.time_ns)
        if self.t < self.task.horizon:
            self.waiting = True
            return
        yield self._event(EPISODE_END, self.episode, steps=self.t)
        if self.episode + 1 < self.task.episodes_per_deployment:
            yield from self._start_episode(self.episode + 1)
            return
        yield self._event(DEPLOYMENT_END, episodes=self.episode + 1)
        if self.deployment + 1 < len(self.hidden):
            self.deployment += 1
            yield from self._start_deployment()
        else:
            self.done = True

    def _start_deployment(self) -> Iterator[Output]:
        yield self._event(DEPLOYMENT_START, task=task_to_dict(self.task),
                          joint_names=list(self.task.joint_names),
                          hidden_recorded=self.hidden_in_events)
        yield from self._start_episode(0)

    def _start_episode(self, episode: int) -> Iterator[Output]:
        self.episode, self.t = episode, 0
        z = self.hidden[self.deployment, episode]
        self.state = state = self.simulator.reset(float(z), self.first_deployment +
                                                  self.deployment, episode)
        self.fallen = False
        fields = {'hidden': float(z)} if self.hidden_in_events else {}
        yield self._event(EPISODE_START, episode, **fields)
        self.time_ns += self.step_ns
        yield SimTime(self.time_ns)
        yield State(state, self.time_ns)
        self.waiting = True

    def _event(self, name: str, episode: int = -1, **fields: object) -> EpisodeEvent:
        return EpisodeEvent(name, self.first_deployment + self.deployment, episode,
                            tuple(sorted(fields.items())))
