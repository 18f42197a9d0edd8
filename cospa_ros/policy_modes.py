"""The policy node's two ways of commanding, ROS-free, over the shared `PolicyController`.

Lockstep (`control_rate` 0, `LockstepController`): every state is answered at once, except the
last state s_H of each episode: an episode of H steps has H+1 states and H commands (the bag
contract), so the controller counts the states of each episode and leaves s_H unanswered, as a
lockstep simulator expects. A non-finite state of the robot's joints is still a step of the
simulator's episode (the watchdog answers it): it keeps its place, so that s_H is still found,
and its episode is no context. While the new code is encoded, the first few steps of the next
episode run on the previous one (on a schedule that alternates, steered toward the other goal);
a lockstep simulator may grant the wait a robot's reset between episodes would: with
`code_wait` > 0 the first state of an episode waits up to that long for the code of the episode
before. When the stream turns stale the safe command is sent once, and never before the first
state, because any extra command would be taken by a lockstep simulator as the answer to its
next state; `state_timeout` must therefore exceed the simulator's longest step. After a
`deployment_end`, until the next `deployment_start`, no state awaits a command: the states
stopping is no stale state, and a deactivate (or a stop) sends no safe command.

Control rate (`ControlRateController`): `tick` commands from the latest state, and the
episodes are the spans between `episode_start` and `episode_end` events; once the stream is
stale the safe command is repeated on every watchdog tick. What the node saw of an episode (its
states, the commands it sent, the rewards, in the order it saw or sent them) is made
transitions by the pairing rule (cospa_ros.pairing) that the bag reader applies to a realtime
bag of it, so that the code computed here is the code training computes. A stacked
observation (Barkour's) is of the states and commands of the latest transitions by that rule.
"""
from __future__ import annotations

import queue
import time
from dataclasses import dataclass, field

import numpy as np

from cospa_core.policy.deployed import DeployedPolicy
from cospa_core.tasks.interface import RobotState
from cospa_ros.contract import (
    DEPLOYMENT_END,
    DEPLOYMENT_START,
    EPISODE_END,
    EPISODE_START,
    TIMING_REALTIME,
    EpisodeEvent,
    control_period,
)
from cospa_ros.core_log import Log
from cospa_ros.observations import latest_observation
from cospa_ros.pairing import pair_episode
from cospa_ros.policy_context import EpisodeRecord
from cospa_ros.policy_controller import PolicyController


class LockstepController(PolicyController):
    """One command per state, in order, none for an episode's s_H."""

    lockstep = True

    def __init__(self, policy: DeployedPolicy, log: Log, *, code_wait: float = 0.0,
                 **shared: object) -> None:
        super().__init__(policy, log, **shared)
        self.code_wait = code_wait
        self._open: list[EpisodeRecord] = []   # episodes still missing states or rewards
        self._pending: tuple[np.ndarray, int] | None = None  # a state (obs, stamp) to answer
        # This episode's latest states and the commands after them: what an observation of
        # `task.history` states needs (Barkour stacks three).
        self._states: list[RobotState] = []
        self._commands: list[np.ndarray] = []
        self._ended = False   # a deployment_end came after the latest deployment_start

    def on_event(self, event: EpisodeEvent) -> None:
        """After a deployment_end no state awaits a command until the next deployment. A
        deployment that keeps its own time (a robot's) is warned of: lockstep answers every
        state, at whatever rate the robot publishes them, not at the task's control period."""
        super().on_event(event)
        if event.event in (DEPLOYMENT_START, DEPLOYMENT_END):
            self._ended = event.event == DEPLOYMENT_END
        if event.event == DEPLOYMENT_START and event.get('timing') == TIMING_REALTIME:
            self.log.warning(
                f'deployment {event.deployment} keeps its own time (timing realtime), and this '
                'node answers every state (lockstep, control_rate 0): set -p control_rate:='
                f'{1.0 / control_period(self.task):g}, the rate the task was trained at')

    def _idle(self) -> bool:
        """The deployment has ended (the simulator has stopped, or is between deployments):
        its states stopping is no fault, and a command would answer no state."""
        return self._ended

    def _begin_state(self) -> None:
        """At s_0 (the first state, or the one after an s_H), a new episode. A new episode
        after a deployment_end is a robot running on without a deployment_start: the watchdog
        guards it again (not the s_H that may be taken after its deployment_end came)."""
        if not self._open or len(self._open[-1].obs) >= self.horizon + 1:
            self._ended = False
            self._states, self._commands = [], []
            self._open.append(EpisodeRecord())

    def _hole(self, state: RobotState) -> None:
        """A dropped state of this robot takes its place in the episode (no command: the
        watchdog answers it), so that s_H is still found; the episode is no context."""
        self._open[-1].add(state, None)
        self._open[-1].dropped = True
        self._pending = None
        if len(self._open[-1].obs) == self.horizon + 1:
            self._complete_episodes()

    def _spoil(self) -> None:
        if self._open and len(self._open[-1].obs) <= self.horizon:  # an episode underway
            self._open[-1].dropped = True

    def _take(self, state: RobotState, stamp_ns: int) -> np.ndarray | None:
        self._states = [*self._states, state][-self.task.history:]
        obs = latest_observation(self.task, self._states, self._commands)
        episode = self._open[-1]
        episode.add(state, obs)
        if len(episode.obs) == 1:
            self._await_code()
        if len(episode.obs) == self.horizon + 1:   # s_H: the episode is over, no command due
            self._pending = None
            self._complete_episodes()
            return None
        self._pending = (obs, stamp_ns)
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
        command = self._act(*self._pending)
        self._commands = [*self._commands, command][-self.task.history:]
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
        while self.encoding and (left := deadline - time.monotonic()) > 0:
            try:
                self._adopt(self._worker.results.get(timeout=left))
            except queue.Empty:
                return


@dataclass
class EpisodeStreams:
    """What the node saw of one control-rate episode, each message with its place in the order
    in which the node saw or sent them: what a bag of the episode holds, to be paired (from the
    latest state before the episode_start, which its first commands may pair with)."""

    start: int                                           # the episode_start's place
    states: list[RobotState] = field(default_factory=list)
    state_places: list[int] = field(default_factory=list)
    commands: list[np.ndarray] = field(default_factory=list)
    command_places: list[int] = field(default_factory=list)
    rewards: list[float] = field(default_factory=list)
    reward_places: list[int] = field(default_factory=list)
    dropped: bool = False       # a state of the robot's was dropped, or the safe command sent

    def transitions(self, end: int, horizon: int, rewarded: bool) -> tuple[EpisodeRecord, int]:
        """The episode's transitions by the pairing rule, up to the episode_end's place `end`,
        with the rewards summed where `rewarded`; and how many there are."""
        steps = pair_episode((self.start, end), np.array(self.state_places, np.int64),
                             np.array(self.command_places, np.int64), horizon,
                             reward_times=(np.array(self.reward_places, np.int64) if rewarded
                                           else None),
                             reward_values=np.array(self.rewards, np.float64))
        return EpisodeRecord(states=[self.states[i] for i in steps.states],
                             commands=[self.commands[i] for i in steps.commands],
                             rewards=[] if steps.rewards is None else steps.rewards.tolist(),
                             dropped=self.dropped), steps.count


class ControlRateController(PolicyController):
    """A command per `tick` from the latest state; episodes from the episode events, made
    transitions by the pairing rule."""

    lockstep = False

    def __init__(self, policy: DeployedPolicy, log: Log, **shared: object) -> None:
        super().__init__(policy, log, **shared)
        self._episode: EpisodeStreams | None = None  # the current episode
        self._latest: tuple[RobotState, int] | None = None  # the latest valid state, its stamp
        self._latest_in_deployment = True   # it came after the latest deployment_start (if any)
        # The latest transitions (s_k, c_k) by the rule, which a stacked observation looks back
        # on, and the latest command with its state: a transition once a newer state comes.
        self._window: list[tuple[RobotState, np.ndarray]] = []
        self._last_sent: tuple[RobotState, np.ndarray] | None = None
        self._seen = 0                   # messages seen or sent: their order

    def on_event(self, event: EpisodeEvent) -> None:
        """Episodes start and end with the events (and z, for the oracle modes); a state from
        before the deployment_start is in no bag of the deployment, so no command pairs with it."""
        super().on_event(event)
        if event.event == DEPLOYMENT_START:
            self._latest_in_deployment = False
        elif event.event == EPISODE_START:
            self._finish_episode()
            before = ([(self._latest[0], self._place())]
                      if self._latest is not None and self._latest_in_deployment else [])
            self._episode = EpisodeStreams(self._place(), states=[s for s, _ in before],
                                           state_places=[place for _, place in before])
            self._window, self._last_sent = [], None
        elif event.event == EPISODE_END:
            self._finish_episode()

    def tick(self, now_ns: int) -> np.ndarray | None:
        """The command for the latest state, unless it is stale."""
        if not self.active or self._latest is None or self.stale(now_ns):
            return None
        self._adopt_results()
        state, stamp_ns = self._latest
        obs = latest_observation(self.task, [s for s, _ in self._window] + [state],
                                 [c for _, c in self._window])
        return self._act(obs, stamp_ns)

    def _take(self, state: RobotState, stamp_ns: int) -> None:
        if self._last_sent is not None:  # a newer state came: the latest command is a step
            window = [*self._window, self._last_sent]
            self._window = window[max(0, len(window) - (self.task.history - 1)):]
            self._last_sent = None
        self._latest, self._latest_in_deployment = (state, stamp_ns), True
        if self._episode is not None:
            self._episode.states.append(state)
            self._episode.state_places.append(self._place())

    def _sent(self, command: np.ndarray) -> None:
        """Every command sent pairs with the latest state, as in the bag (the safe command's
        zero stamp pairs by time); none before the deployment's first state."""
        self._last_sent = ((self._latest[0], command) if self._latest is not None
                           and self._latest_in_deployment else None)
        if self._episode is not None:
            self._episode.commands.append(command)
            self._episode.command_places.append(self._place())

    def _hole(self, state: RobotState) -> None:
        self._spoil()

    def _spoil(self) -> None:
        if self._episode is not None:
            self._episode.dropped = True

    def _reward(self, reward: float) -> None:
        if self._episode is not None:
            self._episode.rewards.append(reward)
            self._episode.reward_places.append(self._place())

    def _safe_due(self) -> bool:
        """On every watchdog tick while stale."""
        return True

    def _place(self) -> int:
        """The next place in the order in which the node sees and sends messages."""
        self._seen += 1
        return self._seen

    def _finish_episode(self) -> None:
        streams, self._episode = self._episode, None
        if streams is not None:
            self._finish(*streams.transitions(self._place(), self.horizon,
                                              not self.task.reward_observable))


def make_controller(policy: DeployedPolicy, log: Log, *, lockstep: bool = True,
                    code_wait: float = 0.0, **shared: object) -> PolicyController:
    """The controller of the mode: lockstep (`code_wait` applies), or at a control rate.
    `shared`: PolicyController's `state_timeout`, `context`, `odom_tolerance`,
    `blend_periods`, `rate_limit`, `max_tilt` and `period_tolerance`."""
    if lockstep:
        return LockstepController(policy, log, code_wait=code_wait, **shared)
    return ControlRateController(policy, log, **shared)
