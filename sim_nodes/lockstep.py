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
    TIMING_LOCKSTEP,
    TIMING_REALTIME,
    TIMINGS,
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
    by `step_ns` with each step. An episode always has H steps, so a commander can count them:
    a robot that falls stays as it fell until the episode's end (the state repeats, the reward
    is 0), and the task's `terminated` finds the fall in the recorded states. With
    `hidden_in_events` false, the events do not reveal z (`hidden` stays the schedule's truth,
    for tests). A deployment's z and initial states depend on the seed and its id alone, so a
    run continued at `first_deployment` draws new ones, not the first run's again.

    `timing` is the deployment's (cospa_ros.contract): a realtime run's deployment_start says
    `timing: realtime`, a lockstep run's says nothing (lockstep is the contract's default), as
    before timings existed. With `state_rate` k > 1 (realtime only: in lockstep a state is a
    request for a command) a step is k ticks, `tick(command)`, under the command of its first
    tick (`command(action)` takes all k): each of the first k - 1 returns SimTime, State at
    j/k of the step, stamped start + j * step_ns // k (MuJoCo's sub-step, a point mass's
    latest state again); the k-th returns what a step at k = 1 does, the same state bit for
    bit, and r_t.
    """

    def __init__(self, task: Task, deployments: int, first_deployment: int = 0,
                 seed: int = 0, random_phase: bool = False, step_ns: int = POINT_MASS_STEP_NS,
                 hidden_in_events: bool = True, timing: str = TIMING_LOCKSTEP,
                 state_rate: int = 1) -> None:
        """ValueError, saying why, for a timing or state_rate the run cannot keep."""
        if timing not in TIMINGS:
            raise ValueError(f'timing {timing!r} is not one of {TIMINGS}')
        if timing == TIMING_LOCKSTEP and state_rate != 1:
            raise ValueError(f'state_rate {state_rate}: a lockstep run publishes one state per '
                             'command (the H + 1 states of an episode that a lockstep commander '
                             'answers); use 1, or the realtime mode')
        self.task = task
        self.first_deployment = first_deployment
        self.step_ns = step_ns
        self.hidden_in_events = hidden_in_events
        self.timing = timing
        self.state_rate = state_rate
        hidden_key, _ = jax.random.split(jax.random.PRNGKey(seed))  # the second: the simulator
        # Row k is deployment k's whatever the count drawn (JAX's counter-based draws).
        self.hidden = np.asarray(sample_hidden_parameters(
            hidden_key, task.schedule, first_deployment + deployments,
            task.episodes_per_deployment, random_phase))[first_deployment:]
        self.simulator = simulator_for(task, seed, state_rate)
        self.deployment = self.episode = self.t = 0
        self.time_ns = 0      # the stamp of the latest state
        self.part = 0         # ticks of the running control step already taken
        self._held: np.ndarray | None = None  # its command, from its first tick
        self._start_ns = 0    # and the stamp of the state it started from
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
        """Step with the awaited command (all `state_rate` ticks); then the next state, episode
        or deployment. RuntimeError when no state awaits one: the outputs would break the
        contract."""
        if not self.waiting or self.part:
            raise RuntimeError(f'no state awaits a command at sim time {self.where()}'
                               + (f' (tick {self.part} of {self.state_rate} of a step is under '
                                  'way)' if self.waiting else ''))
        outputs: list[Output] = []
        for _ in range(self.state_rate):
            outputs += self.tick(action)
        return outputs

    def tick(self, command: np.ndarray) -> list[Output]:
        """One of the `state_rate` ticks of a control step: its first holds `command` for the
        step, the others ignore theirs (the command of a step is the one at its start); the
        k-th is the step's end, as `command` returns it. RuntimeError when no state awaits a
        command."""
        if not self.waiting:
            raise RuntimeError(f'no state awaits a command at sim time {self.where()}')
        if self.part == 0:
            self._held, self._start_ns = np.asarray(command, np.float64), self.time_ns
        self.part += 1
        if self.part < self.state_rate:
            return list(self._sub_step())
        self.part = 0
        return list(self._command(self._held))

    def where(self) -> str:
        """The run's place, for messages: sim time, deployment id, episode and step."""
        return (f'{self.time_ns / 1e9:.3f} s (deployment '
                f'{self.first_deployment + self.deployment}, episode {self.episode}, '
                f'step {self.t})')

    def _sub_step(self) -> Iterator[Output]:
        """Tick `part` (1 .. k-1) of a step: the state j/k of the way (a fallen robot's again)."""
        state = self.state if self.fallen else self.simulator.advance(self._held)
        self.time_ns = self._start_ns + self.part * self.step_ns // self.state_rate
        yield SimTime(self.time_ns)
        yield State(state, self.time_ns)

    def _command(self, action: np.ndarray) -> Iterator[Output]:
        if not self.fallen:
            self.state, reward, self.fallen = self.simulator.step(np.asarray(action, np.float64))
        else:
            reward = 0.0
        state = self.state
        self.t, self.waiting = self.t + 1, False
        self.time_ns = self._start_ns + self.step_ns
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
        timing = {'timing': TIMING_REALTIME} if self.timing == TIMING_REALTIME else {}
        yield self._event(DEPLOYMENT_START, task=task_to_dict(self.task),
                          joint_names=list(self.task.joint_names),
                          hidden_recorded=self.hidden_in_events, **timing)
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
