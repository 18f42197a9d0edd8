"""The point-mass simulator's core: deployments of episodes of steps, one command at a time.

ROS-free (it imports no rclpy): sim_nodes.point_mass_node publishes what it returns, and a plain
unit test plays it. The stepping is cospa_core's own PointMassTask.step/reset, jitted.
"""
from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import jax
import numpy as np

from cospa_core.schedules import sample_hidden_parameters
from cospa_core.tasks import PointMassTask, task_to_dict
from cospa_ros.contract import (
    DEPLOYMENT_END,
    DEPLOYMENT_START,
    EPISODE_END,
    EPISODE_START,
    EpisodeEvent,
)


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
    """The observation s_t (/joint_states), sampled at sim time `stamp_ns`."""

    obs: np.ndarray
    stamp_ns: int


# What a run returns, in publication order: an EpisodeEvent goes to the episode topic.
Output = EpisodeEvent | SimTime | Reward | State


class LockstepRun:
    """Deployments of episodes of steps, one command at a time.

    `begin()` and `command(action)` return the outputs to publish, in order. A step returns
    SimTime, Reward r_t, State s_{t+1}, so that a node on sim time receives r_t and s_{t+1} at
    the time of s_{t+1}; the first state of an episode comes as SimTime, State. Sim time advances
    by `step_ns` with each state. With `hidden_in_events` false, the events do not reveal z
    (`hidden` stays the schedule's truth, for tests).
    """

    def __init__(self, task: PointMassTask, deployments: int, first_deployment: int = 0,
                 seed: int = 0, random_phase: bool = False, step_ns: int = 20_000_000,
                 hidden_in_events: bool = True) -> None:
        self.task = task
        self.first_deployment = first_deployment
        self.step_ns = step_ns
        self.hidden_in_events = hidden_in_events
        hidden_key, self._reset_key = jax.random.split(jax.random.PRNGKey(seed))
        self.hidden = np.asarray(sample_hidden_parameters(
            hidden_key, task.schedule, deployments, task.episodes_per_deployment, random_phase))
        self._step = jax.jit(task.step)
        self._reset = jax.jit(task.reset)
        self.deployment = self.episode = self.t = 0
        self.obs = np.zeros(task.obs_dim, np.float32)
        self.time_ns = 0
        self.waiting = False  # a state is out and its command is awaited
        self.done = False

    def warm_up(self) -> None:
        """Compile step and reset now, not on the first command."""
        z = self.hidden[0, 0]
        obs = self._reset(self._reset_key, z)
        jax.block_until_ready(self._step(obs, np.zeros(self.task.act_dim, np.float32), z))

    def begin(self) -> list[Output]:
        """Start the first deployment."""
        return list(self._start_deployment())

    def command(self, action: np.ndarray) -> list[Output]:
        """Step with the awaited command; then the next state, episode or deployment."""
        return list(self._command(action))

    def _command(self, action: np.ndarray) -> Iterator[Output]:
        z = self.hidden[self.deployment, self.episode]
        obs, reward = self._step(self.obs, np.asarray(action, np.float32), z)
        self.obs, self.t, self.waiting = np.asarray(obs), self.t + 1, False
        self.time_ns += self.step_ns
        yield SimTime(self.time_ns)
        yield Reward(float(reward))
        yield State(self.obs, self.time_ns)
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
        key = jax.random.fold_in(jax.random.fold_in(self._reset_key, self.deployment), episode)
        self.obs = np.asarray(self._reset(key, z))
        fields = {'hidden': float(z)} if self.hidden_in_events else {}
        yield self._event(EPISODE_START, episode, **fields)
        self.time_ns += self.step_ns
        yield SimTime(self.time_ns)
        yield State(self.obs, self.time_ns)
        self.waiting = True

    def _event(self, name: str, episode: int = -1, **fields: object) -> EpisodeEvent:
        return EpisodeEvent(name, self.first_deployment + self.deployment, episode,
                            tuple(sorted(fields.items())))
