"""The policy node's two ways of commanding, ROS-free, over the shared `PolicyController`.

Lockstep (`control_rate` 0, `LockstepController`): every state is answered at once, except
the last state s_H of each episode: an episode of H steps has H+1 states and H commands (the
bag contract), so the controller counts the states of each episode and leaves s_H unanswered,
as a lockstep simulator expects. H is the latest `deployment_start` task's horizon, else the
checkpoint's. A non-finite state of the robot's joints is still a step of the simulator's
episode (the watchdog answers it): it keeps its place, so that s_H is still found, and its
episode is no context. While the new code is encoded, the first few steps of the next episode
run on the previous one (on a schedule that alternates, steered toward the other goal); a
lockstep simulator may grant the wait a robot's reset between episodes would: with
`code_wait` > 0 the first state of an episode waits up to that long for the code of the
episode before. When the stream turns stale the safe command is sent once, and never before
the first state, because any extra command would be taken by a lockstep simulator as the
answer to its next state; `state_timeout` must therefore exceed the simulator's longest step.

Control rate (`ControlRateController`): `tick` commands from the latest state, and the
episodes are the spans between `episode_start` and `episode_end` events; once the stream is
stale the safe command is repeated on every watchdog tick.
"""
from __future__ import annotations

import queue
import time

import numpy as np

from cospa_core.policy.deployed import DeployedPolicy
from cospa_core.tasks.interface import RobotState
from cospa_ros.contract import DEPLOYMENT_START, EPISODE_END, EPISODE_START, EpisodeEvent
from cospa_ros.core_log import Log
from cospa_ros.policy_context import EpisodeRecord
from cospa_ros.policy_controller import PolicyController


class LockstepController(PolicyController):
    """One command per state, in order, none for an episode's s_H."""

    lockstep = True

    def __init__(self, policy: DeployedPolicy, log: Log, *, code_wait: float = 0.0,
                 **shared: object) -> None:
        super().__init__(policy, log, **shared)
        self.code_wait = code_wait
        self.horizon = policy.task.horizon
        self._open: list[EpisodeRecord] = []   # episodes still missing states or rewards
        self._pending: np.ndarray | None = None  # a state that awaits its command

    def on_event(self, event: EpisodeEvent) -> None:
        """The horizon from deployment_start (and z, for the oracle modes)."""
        super().on_event(event)
        if event.event == DEPLOYMENT_START:
            horizon = (event.get('task') or {}).get('horizon')
            if isinstance(horizon, int) and horizon > 0:
                self.horizon = horizon

    def _begin_state(self) -> None:
        """At s_0 (the first state, or the one after an s_H), a new episode."""
        if not self._open or len(self._open[-1].obs) >= self.horizon + 1:
            self._states, self._commands = [], []
            self._open.append(EpisodeRecord())

    def _hole(self, state: RobotState) -> None:
        """A dropped state of this robot takes its place in the episode (no command: the
        watchdog answers it), so that s_H is still found; the episode is no context."""
        self._open[-1].add(state, None)
        self._pending = None
        if len(self._open[-1].obs) == self.horizon + 1:
            self._complete_episodes()

    def _take(self, state: RobotState, obs: np.ndarray) -> np.ndarray | None:
        episode = self._open[-1]
        episode.add(state, obs)
        if len(episode.obs) == 1:
            self._await_code()
        if len(episode.obs) == self.horizon + 1:   # s_H: the episode is over, no command due
            self._pending = None
            self._complete_episodes()
            return None
        self._pending = obs
        return self._answer_pending() if self.active else None

    def _reward(self, reward: float) -> None:
        for episode in self._open:
            if len(episode.rewards) < self.horizon:
                episode.rewards.append(reward)
                self._complete_episodes()
                return

    def _safe_due(self) -> bool:
        """Once per stale spell, and only after a first state."""
        return self._last_state_ns is not None and not self._stale_sent

    def _on_activate(self) -> np.ndarray | None:
        return self._answer_pending() if self._pending is not None else None

    def _answer_pending(self) -> np.ndarray:
        command = self._act(self._pending)
        self._open[-1].commands.append(command)
        self._pending = None
        return command

    def _complete_episodes(self) -> None:
        while self._open and len(self._open[0].obs) == self.horizon + 1 and (
                self.task.reward_observable or len(self._open[0].rewards) == self.horizon):
            self._finish(self._open.pop(0), self.horizon)

    def _await_code(self) -> None:
        """At an episode's first state: up to `code_wait` for the worker's codes."""
        deadline = time.monotonic() + self.code_wait
        while self._encoding and (left := deadline - time.monotonic()) > 0:
            try:
                self._adopt(self._worker.results.get(timeout=left))
            except queue.Empty:
                return


class ControlRateController(PolicyController):
    """A command per `tick` from the latest state; episodes from the episode events."""

    lockstep = False

    def __init__(self, policy: DeployedPolicy, log: Log, **shared: object) -> None:
        super().__init__(policy, log, **shared)
        self._episode: EpisodeRecord | None = None  # the current episode
        self._latest: np.ndarray | None = None
        self._latest_state: RobotState | None = None
        self._latest_fresh = False              # not yet used by a tick

    def on_event(self, event: EpisodeEvent) -> None:
        """Episodes start and end with the events (and z, for the oracle modes)."""
        super().on_event(event)
        if event.event == EPISODE_START:
            self._finish_episode()
            self._episode = EpisodeRecord()
            self._states, self._commands = [], []
        elif event.event == EPISODE_END:
            if self._episode is not None and self._latest_fresh:
                self._episode.add(self._latest_state, self._latest)
            self._finish_episode()

    def tick(self, now_ns: int) -> np.ndarray | None:
        """The command for the latest state, unless it is stale."""
        if not self.active or self._latest is None or self.stale(now_ns):
            return None
        self._adopt_results()
        command = self._act(self._latest)
        self._latest_fresh = False
        if self._episode is not None:
            self._episode.add(self._latest_state, self._latest)
            self._episode.commands.append(command)
        return command

    def _take(self, state: RobotState, obs: np.ndarray) -> None:
        self._latest, self._latest_state, self._latest_fresh = obs, state, True

    def _reward(self, reward: float) -> None:
        if self._episode is not None:
            self._episode.rewards.append(reward)

    def _safe_due(self) -> bool:
        """On every watchdog tick while stale."""
        return True

    def _finish_episode(self) -> None:
        episode, self._episode = self._episode, None
        if episode is not None:
            rewarded = np.inf if self.task.reward_observable else len(episode.rewards)
            self._finish(episode, int(min(len(episode.obs) - 1, len(episode.commands),
                                          rewarded)))


def make_controller(policy: DeployedPolicy, log: Log, *, lockstep: bool = True,
                    code_wait: float = 0.0, **shared: object) -> PolicyController:
    """The controller of the mode: lockstep (`code_wait` applies), or at a control rate.
    `shared`: PolicyController's `state_timeout`, `context` and `odom_tolerance`."""
    if lockstep:
        return LockstepController(policy, log, code_wait=code_wait, **shared)
    return ControlRateController(policy, log, **shared)
