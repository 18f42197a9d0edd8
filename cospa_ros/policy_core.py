"""The policy node's controller, ROS-free: states in, commands out, its own context kept.

`PolicyController` is the whole behaviour of `policy_node`; the node only turns messages into
calls and return values into messages, so a plain unit test drives every rule below.

Commanding. In lockstep (`control_rate` 0) every state is answered at once, except the last
state s_H of each episode: an episode of H steps has H+1 states and H commands (the bag
contract), so the controller counts the states of each episode and leaves s_H unanswered, as
a lockstep simulator expects. H is the latest `deployment_start` task's horizon, else the
checkpoint's. With a control rate, `tick` commands from the latest state instead, and the
episodes are the spans between `episode_start` and `episode_end` events.

Context. Each episode's transitions (what was observed, what was commanded, the reward) are
kept; the k-th reward of an episode belongs to its k-th command, whatever order the topics
arrive in. A task whose reward the messages determine (the legged robots) takes it from the
states, as the bag reader does for an archive without /reward, so a robot that publishes no
/reward still gets its context; /reward is then ignored. A finished episode goes to one
background worker thread, which encodes it with the checkpoint's CPC encoder and predicts the
next episode's code from the last N_c codes.
The command stream never waits for it: the previous episode input is used until the new code
is ready (in lockstep, typically the first few steps of the next episode, which on a schedule
that alternates are steered toward the other goal). A lockstep simulator may grant the wait
a robot's reset between episodes would: with `code_wait` > 0 the first state of an episode
waits up to that long for the code of the episode before. Before the first
code the input is the predictor's forecast from the zero window, and with fewer than N_c codes
from a window padded with the oldest code (`cospa_core.policy.codes.padded_window`): the windows the
predictor trained on for a deployment's first episodes. The status says "no context yet"
until the first code. A context can be primed from an archive (`context_codes`).
Oracle modes take z from each `episode_start` event's `hidden` as it arrives (simulation only).

Safety. Commands come from `DeployedPolicy.act`: clipped to the action bounds, never NaN. A
state with other joint names, another length, or a NaN or infinite value is dropped and
counted. In lockstep a non-finite state of the robot's joints is still a step of the
simulator's episode (the watchdog answers it): it keeps its place, so that s_H is still found,
and its episode is no context. The watchdog measures state age in wall time (the caller's
steady clock, so a stopped /clock cannot hide a dead stream): once the latest state is older
than `state_timeout`, the safe command (`Task.safe_command`) is due. With a control rate it is
repeated on every watchdog tick; in lockstep it is sent once when the stream turns stale, and
never before the first state, because any extra command would be taken by a lockstep simulator
as the answer to its next state. `state_timeout` must therefore exceed the simulator's longest
step.

Drift. Each encoded episode's code is compared with the training codes
(`DeployedPolicy.drift_distance`); beyond the checkpoint's `drift_threshold` (a margin times
the 99th percentile of held-out codes' distances, `cospa_core.policy.drift.drift_reference`)
the drift alarm is raised, and it stays raised until an episode's code is back in range.
"""
from __future__ import annotations

import queue
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from cospa_core.deployments import episode_transitions
from cospa_core.methods import NEEDS_Z
from cospa_core.policy.deployed import DeployedPolicy
from cospa_core.tasks.interface import RobotState
from cospa_ros.contract import (
    DEPLOYMENT_START,
    EPISODE_END,
    EPISODE_START,
    JOINT_STATES_TOPIC,
    EpisodeEvent,
)
from cospa_ros.core_log import Log
from cospa_ros.observations import command_from_action, robot_state


@dataclass(frozen=True)
class EpisodeReport:
    """One finished episode, for the monitoring topics and the log."""

    episode: int                       # episodes finished since start, from 0
    steps: int
    episode_return: float
    code: np.ndarray | None            # the episode's code (modes with a context)
    drift_distance: float | None
    drift_alarm: bool
    next_input: np.ndarray | None      # the code predicted for the next episode


@dataclass(frozen=True)
class Status:
    """What the diagnostics report: every condition that is not ok, worst first."""

    active: bool
    state_age: float | None            # seconds since the latest valid state; None: none yet
    stale: bool
    context_episodes: int              # codes in the context (modes with a context)
    needs_context: bool                # the mode predicts from a context
    drift_alarm: bool
    drift_distance: float | None
    episodes: int
    dropped_states: int

    @property
    def conditions(self) -> list[str]:
        found = []
        if self.stale:
            found.append('stale state')
        if self.drift_alarm:
            found.append('drift alarm')
        if self.needs_context and self.context_episodes == 0:
            found.append('no context yet')
        return found


@dataclass
class _Episode:
    states: list[RobotState] = field(default_factory=list)  # one per observation
    obs: list[np.ndarray | None] = field(default_factory=list)  # None: a dropped state
    commands: list[np.ndarray] = field(default_factory=list)
    rewards: list[float] = field(default_factory=list)

    def add(self, state: RobotState, obs: np.ndarray | None) -> None:
        self.states.append(state)
        self.obs.append(obs)


def context_codes_from_archive(policy: DeployedPolicy, path: Path | str) -> np.ndarray:
    """The codes [k, d] of an archive's last N_c complete episodes (k <= N_c), oldest first.

    The archive must be of the policy's robot (joint names) and drift (the task's dynamics:
    a wind archive encoded by a goal encoder would give codes of nothing); its schedule and
    episode counts may differ. Raises cospa_ros.bag_format.checks.BagError or ValueError.
    """
    from cospa_ros.bag_format import read_archive  # rosbags only when a context is primed

    data = read_archive(Path(path), progress=False)
    if list(data.task.joint_names) != list(policy.task.joint_names):
        raise ValueError(f'{path}: recorded joints {list(data.task.joint_names)}, the policy '
                         f'drives {list(policy.task.joint_names)}')
    if data.task.dynamics != policy.task.dynamics:
        raise ValueError(f'{path}: an archive of {data.task.dynamics} dynamics ({data.task.name}); '
                         f'the policy was trained on {policy.task.dynamics} ({policy.task.name})')
    d = data.deployments
    mask = np.asarray(d.mask).reshape(-1, d.mask.shape[-1])
    flat = [np.asarray(x).reshape(-1, *np.shape(x)[2:]) for x in (d.obs, d.action, d.reward,
                                                                  d.next_obs)]
    episodes = [i for i in range(len(mask)) if mask[i].any()][-policy.n_context:]
    codes = [policy.encode(*(x[i][mask[i]] for x in flat)) for i in episodes]
    return np.asarray(codes, np.float32).reshape(len(codes), policy.latent_dim)


class _ContextWorker:
    """One background thread: encode each finished episode, then predict the next code."""

    def __init__(self, policy: DeployedPolicy, codes: np.ndarray) -> None:
        self.policy = policy
        self.codes = [np.asarray(c, np.float32) for c in codes]
        self.jobs: queue.SimpleQueue = queue.SimpleQueue()
        self.results: queue.SimpleQueue = queue.SimpleQueue()
        self.thread = threading.Thread(target=self._run, name='cospa-context', daemon=True)
        self.thread.start()

    def submit(self, number: int, episode: _Episode, steps: int) -> None:
        self.jobs.put((number, episode, steps))

    def close(self) -> None:
        self.jobs.put(None)
        self.thread.join(timeout=10.0)

    def _run(self) -> None:
        while (job := self.jobs.get()) is not None:
            try:
                self.results.put(self._encode(*job))
            except Exception as error:  # noqa: BLE001 - reported by the controller's thread
                self.results.put(error)

    def _encode(self, number: int, episode: _Episode, steps: int) -> EpisodeReport:
        """The episode's transitions as the trainer reads them from a bag of it (the same
        function: the actions the commands carried out, no step after a fall), its code, and
        the code predicted for the next episode."""
        task = self.policy.task
        steps = min(steps, task.horizon)
        states = RobotState(*(np.stack(x) for x in zip(*episode.states[:steps + 1],
                                                         strict=True)))
        rewards = (None if task.reward_observable else
                   np.asarray(episode.rewards[:steps], np.float32))
        t = episode_transitions(states, np.asarray(episode.commands[:steps]), rewards, task)
        valid = t['mask']
        code = self.policy.encode(t['obs'][valid], t['action'][valid], t['reward'][valid],
                                  t['next_obs'][valid])
        self.codes.append(code)
        distance = self.policy.drift_distance(code)
        return EpisodeReport(number, steps, float(t['reward'][valid].sum()), code,
                             distance, distance > self.policy.drift_threshold,
                             self.policy.predict(np.asarray(self.codes[-self.policy.n_context:])))


class OdometryPairing:
    """Pairs each JointState with the Odometry stamped nearest to it, within `tolerance_ns`,
    whichever of the two arrives first: a floating base's state is the pair.

    The last `keep` odometry messages are kept; a JointState whose odometry has not arrived
    waits for it (the latest such state only: a newer one replaces it, and the one replaced
    is counted in `unpaired`, the stamp of the latest in `unpaired_stamp_ns`).
    """

    def __init__(self, tolerance_ns: int, keep: int = 16) -> None:
        self.tolerance_ns = tolerance_ns
        self.keep = keep
        self.unpaired = 0
        self.unpaired_stamp_ns: int | None = None
        self._odometry: dict[int, np.ndarray] = {}
        self._waiting: tuple[int, object] | None = None

    def on_odometry(self, stamp_ns: int, values: np.ndarray) -> tuple[object, np.ndarray] | None:
        """Keep an odometry; (the waiting state, its odometry) when it completes that one."""
        self._odometry[stamp_ns] = values
        while len(self._odometry) > self.keep:
            del self._odometry[next(iter(self._odometry))]
        if self._waiting is not None and abs(self._waiting[0] - stamp_ns) <= self.tolerance_ns:
            state, self._waiting = self._waiting[1], None
            return state, values
        return None

    def on_joint_state(self, stamp_ns: int, state: object) -> np.ndarray | None:
        """The odometry of a JointState, or None: then the state waits for it."""
        near = [t for t in self._odometry if abs(t - stamp_ns) <= self.tolerance_ns]
        if near:
            return self._odometry[min(near, key=lambda t: abs(t - stamp_ns))]
        if self._waiting is not None:
            self.unpaired += 1
            self.unpaired_stamp_ns = self._waiting[0]
        self._waiting = (stamp_ns, state)
        return None


class PolicyController:
    """The controller of one deployed policy; see the module docstring for the rules.

    Times are nanoseconds of one steady clock, supplied by the caller. The caller publishes
    every command returned, in order. All methods run on one thread (the executor's); only
    the context worker runs beside it.
    """

    def __init__(self, policy: DeployedPolicy, log: Log, *, lockstep: bool = True,
                 state_timeout: float = 0.5, context: np.ndarray | None = None,
                 code_wait: float = 0.0) -> None:
        self.policy = policy
        self.task = policy.task
        self.log = log
        self.lockstep = lockstep
        self.timeout_ns = round(state_timeout * 1e9)
        self.code_wait = code_wait
        self.horizon = policy.task.horizon
        self.active = False
        self.needs_context = policy.uses_context
        codes = np.zeros((0, policy.latent_dim)) if context is None else np.asarray(context)
        self._context_episodes = len(codes)
        self._worker = _ContextWorker(policy, codes) if self.needs_context else None
        self._encoding = 0                      # episodes handed to the worker, not yet adopted
        self._input = policy.predict(codes) if self.needs_context else policy.fallback_input()
        self._open: list[_Episode] = []       # lockstep: episodes still missing rewards
        self._episode: _Episode | None = None  # control-rate mode: the current episode
        self._pending: np.ndarray | None = None  # lockstep: a state that awaits its command
        self._latest: np.ndarray | None = None
        self._latest_state: RobotState | None = None
        # This episode's latest states and the commands after them: what an observation of
        # `task.history` states needs (Barkour stacks three).
        self._states: list[RobotState] = []
        self._commands: list[np.ndarray] = []
        self._latest_fresh = False              # control-rate mode: not yet used by a tick
        self._last_state_ns: int | None = None
        self._active_since_ns: int | None = None
        self._stale_sent = False
        self._finished = 0
        self._reports: list[EpisodeReport] = []
        self._drift_alarm = False
        self._drift_distance: float | None = None
        self.dropped_states = 0

    # -- inputs ----------------------------------------------------------------------------

    def on_event(self, event: EpisodeEvent) -> None:
        """Horizon from deployment_start, z for the oracle, episodes in control-rate mode."""
        if event.event == DEPLOYMENT_START:
            horizon = (event.get('task') or {}).get('horizon')
            if isinstance(horizon, int) and horizon > 0:
                self.horizon = horizon
        elif event.event == EPISODE_START:
            if self.policy.method in NEEDS_Z:
                self._oracle_input(event)
            if not self.lockstep:
                self._finish_timed_episode()
                self._episode = _Episode()
                self._states, self._commands = [], []
        elif event.event == EPISODE_END and not self.lockstep:
            if self._episode is not None and self._latest_fresh:
                self._episode.add(self._latest_state, self._latest)
            self._finish_timed_episode()

    def on_state(self, names: Sequence[str], position: Sequence[float],
                 velocity: Sequence[float] | None, now_ns: int,
                 odometry: Sequence[float] | None = None, stamp_ns: int = 0
                 ) -> np.ndarray | None:
        """Take a JointState (with its Odometry, for a floating base; `stamp_ns`, its header
        stamp, names it in a warning); in lockstep, the command to publish for it (None:
        none due)."""
        try:
            state = robot_state(names, position, velocity, odometry, self.task)
        except ValueError as error:  # not this robot's joints: no step of its episodes
            self._drop(str(error), stamp_ns)
            return None
        new_episode = self.lockstep and (not self._open or
                                         len(self._open[-1].obs) >= self.horizon + 1)
        if new_episode:
            self._states, self._commands = [], []
        if not all(np.isfinite(x).all() for x in state):
            self._drop(f'state {np.concatenate(state).tolist()} holds NaN or infinite values',
                       stamp_ns)
            if self.lockstep:  # still a step of the simulator's episode: it keeps the count
                self._lockstep_gap(state, new_episode)
            return None
        self._states = [*self._states, state][-self.task.history:]
        obs = self._window_observation()
        self._adopt_results()
        if self._stale_sent:
            self.log.info('state stream is back')
        self._last_state_ns, self._stale_sent, self._latest = now_ns, False, obs
        self._latest_state = self._states[-1]
        if not self.lockstep:
            self._latest_fresh = True
            return None
        if new_episode:
            self._open.append(_Episode())
        episode = self._open[-1]
        episode.add(self._latest_state, obs)
        if len(episode.obs) == 1:
            self._await_code()
        if len(episode.obs) == self.horizon + 1:   # s_H: the episode is over, no command due
            self._pending = None
            self._complete_lockstep_episodes()
            return None
        self._pending = obs
        return self._answer_pending() if self.active else None

    def on_reward(self, reward: float) -> None:
        """The reward of the oldest command that has none yet."""
        if self.task.reward_observable:
            return
        if self.lockstep:
            for episode in self._open:
                if len(episode.rewards) < self.horizon:
                    episode.rewards.append(float(reward))
                    self._complete_lockstep_episodes()
                    return
        elif self._episode is not None:
            self._episode.rewards.append(float(reward))

    def tick(self, now_ns: int) -> np.ndarray | None:
        """Control-rate mode: the command for the latest state, unless it is stale."""
        if self.lockstep or not self.active or self._latest is None or self.stale(now_ns):
            return None
        self._adopt_results()
        command = self._act(self._latest)
        self._commands = [*self._commands, command][-self.task.history:]
        self._latest_fresh = False
        if self._episode is not None:
            self._episode.add(self._latest_state, self._latest)
            self._episode.commands.append(command)
        return command

    def watchdog(self, now_ns: int) -> np.ndarray | None:
        """The safe command when it is due (see the module docstring), else None."""
        self._adopt_results()
        if not self.stale(now_ns):
            return None
        if self.lockstep and (self._last_state_ns is None or self._stale_sent):
            return None
        if not self._stale_sent:
            age = ('no state yet' if self._last_state_ns is None else
                   f'latest state {(now_ns - self._last_state_ns) / 1e9:.3f} s old')
            self.log.warning(f'stale state ({age}, timeout {self.timeout_ns / 1e9:g} s): '
                             'publishing the safe command')
        self._stale_sent = True
        return self.task.safe_command.copy()

    # -- lifecycle -------------------------------------------------------------------------

    def activate(self, now_ns: int) -> np.ndarray | None:
        """Start commanding; in lockstep, the command for a state that is already waiting."""
        self.active, self._active_since_ns, self._stale_sent = True, now_ns, False
        return self._answer_pending() if self.lockstep and self._pending is not None else None

    def deactivate(self) -> np.ndarray:
        """Stop commanding; the safe command to publish last, so the robot holds still."""
        self.active = False
        return self.task.safe_command.copy()

    def close(self) -> None:
        """Stop the context worker (it finishes the episode it is encoding)."""
        if self._worker is not None:
            self._worker.close()

    # -- state -----------------------------------------------------------------------------

    def stale(self, now_ns: int) -> bool:
        """Active, and no valid state for `state_timeout` (since activation, if none yet)."""
        if not self.active:
            return False
        since = self._active_since_ns if self._last_state_ns is None else self._last_state_ns
        return now_ns - since > self.timeout_ns

    def episode_input(self) -> np.ndarray:
        """What the policy is conditioned on now (code, z feature, or empty)."""
        return self._input

    def take_reports(self) -> list[EpisodeReport]:
        """The episodes finished since the last call, oldest first."""
        self._adopt_results()
        reports, self._reports = self._reports, []
        return reports

    def status(self, now_ns: int) -> Status:
        self._adopt_results()
        age = None if self._last_state_ns is None else (now_ns - self._last_state_ns) / 1e9
        return Status(self.active, age, self.stale(now_ns),
                      self._context_episodes, self.needs_context, self._drift_alarm,
                      self._drift_distance, self._finished, self.dropped_states)

    # -- internals -------------------------------------------------------------------------

    def _drop(self, reason: str, stamp_ns: int) -> None:
        self.dropped_states += 1
        if self.dropped_states & (self.dropped_states - 1) == 0:  # 1st, 2nd, 4th, 8th, ...
            self.log.warning(f'dropped a state on {JOINT_STATES_TOPIC} stamped '
                             f'{stamp_ns * 1e-9:.3f} s ({self.dropped_states} so far): {reason}')

    def _lockstep_gap(self, state: RobotState, new_episode: bool) -> None:
        """A dropped state of this robot takes its place in the episode (no command: the
        watchdog answers it), so that s_H is still found; the episode is no context."""
        if new_episode:
            self._open.append(_Episode())
        self._open[-1].add(state, None)
        self._pending = None
        if len(self._open[-1].obs) == self.horizon + 1:
            self._complete_lockstep_episodes()

    def _window_observation(self) -> np.ndarray:
        """task.observation of the latest states and the commands between them, the same
        function the bag reader applies to whole episodes (the episode's start pads alike)."""
        n = len(self._states)
        states = RobotState(*(np.stack(x) for x in zip(*self._states, strict=True)))
        commands = self._commands[-(n - 1):] if n > 1 else []
        commands = [self.task.safe_command] * (n - 1 - len(commands)) + commands
        commands = (np.stack(commands) if commands else
                    np.zeros((0, self.task.act_dim)))
        return self.task.observation(states, commands)[-1]

    def _act(self, obs: np.ndarray) -> np.ndarray:
        return command_from_action(self.policy.act(obs, self._input), self.task)

    def _answer_pending(self) -> np.ndarray:
        command = self._act(self._pending)
        self._open[-1].commands.append(command)
        self._commands = [*self._commands, command][-self.task.history:]
        self._pending = None
        return command

    def _oracle_input(self, event: EpisodeEvent) -> None:
        z = event.get('hidden')
        if isinstance(z, (int, float)) and np.isfinite(z):
            self._input = self.policy.oracle_input(float(z))
        else:
            self.log.warning(f'episode_start without hidden z: the {self.policy.method} mode '
                             'keeps its previous input (it needs a simulator that sends z)')

    def _complete_lockstep_episodes(self) -> None:
        while self._open and len(self._open[0].obs) == self.horizon + 1 and (
                self.task.reward_observable or len(self._open[0].rewards) == self.horizon):
            self._finish(self._open.pop(0), self.horizon)

    def _finish_timed_episode(self) -> None:
        episode, self._episode = self._episode, None
        if episode is not None:
            rewarded = np.inf if self.task.reward_observable else len(episode.rewards)
            self._finish(episode, int(min(len(episode.obs) - 1, len(episode.commands),
                                          rewarded)))

    def _finish(self, episode: _Episode, steps: int) -> None:
        """Hand a finished episode to the worker, or report its return at once."""
        number = self._finished
        self._finished += 1
        if steps < 1 or len(episode.commands) < steps:
            self.log.info(f'episode {number}: {len(episode.commands)} command(s) for '
                          f'{steps} step(s) (not all commanded here): not used as context')
            return
        if any(obs is None for obs in episode.obs[:steps + 1]):
            self.log.info(f'episode {number}: a state was dropped: not used as context')
            return
        if self._worker is not None:
            self._worker.submit(number, episode, steps)
            self._encoding += 1
            return
        self._reports.append(EpisodeReport(number, steps, float(np.sum(episode.rewards[:steps])),
                                           None, None, False, None))

    def _await_code(self) -> None:
        """Lockstep, at an episode's first state: up to `code_wait` for the worker's codes."""
        deadline = time.monotonic() + self.code_wait
        while self._encoding and (left := deadline - time.monotonic()) > 0:
            try:
                self._adopt(self._worker.results.get(timeout=left))
            except queue.Empty:
                return

    def _adopt_results(self) -> None:
        if self._worker is None:
            return
        while True:
            try:
                self._adopt(self._worker.results.get_nowait())
            except queue.Empty:
                return

    def _adopt(self, report: EpisodeReport | Exception) -> None:
        """Take the worker's result: the next input, the drift state and the report."""
        self._encoding -= 1
        if isinstance(report, Exception):
            self.log.warning(f'encoding an episode failed ({report!r}); the input stays')
            return
        self._context_episodes += 1
        self._input = report.next_input
        self._drift_distance = report.drift_distance
        if report.drift_alarm and not self._drift_alarm:
            self.log.warning(f'drift alarm: episode {report.episode} code is '
                             f'{report.drift_distance:.3f} from the training codes '
                             f'(threshold {self.policy.drift_threshold:.3f})')
        self._drift_alarm = report.drift_alarm
        self._reports.append(report)
