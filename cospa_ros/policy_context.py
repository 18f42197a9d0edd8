"""The policy node's context, ROS-free: finished episodes in, codes and reports out.

Each episode's transitions (what was observed, what was commanded, the reward) are kept in an
`EpisodeRecord`: in lockstep the k-th reward of an episode belongs to its k-th command,
whatever order the topics arrive in; at a control rate the pairing rule (cospa_ros.pairing)
makes them of what the node saw, as the bag reader does of a realtime bag. A task whose reward
the messages determine (the legged robots) takes it from the states, as the bag reader does for
an archive without /reward, so a robot that publishes no /reward still gets its context;
/reward is then ignored. A finished episode goes to one background thread (`ContextWorker`),
which encodes it with the checkpoint's CPC encoder and predicts the next episode's code from
the last N_c codes; the controller adopts the result when it is ready
(`cospa_ros.policy_controller`). A context can be primed from an archive
(`context_codes_from_archive`).
"""
from __future__ import annotations

import queue
import threading
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from cospa_core.deployments import episode_transitions
from cospa_core.policy.deployed import DeployedPolicy
from cospa_core.tasks.interface import RobotState, Task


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


@dataclass
class EpisodeRecord:
    """One episode's transitions as the controller saw them: s_0..s_T, the commands
    c_0..c_{T-1} and their rewards (lockstep: as they come, a state per observation)."""

    states: list[RobotState] = field(default_factory=list)  # one per observation
    obs: list[np.ndarray | None] = field(default_factory=list)  # None: a dropped state
    commands: list[np.ndarray] = field(default_factory=list)
    rewards: list[float] = field(default_factory=list)
    dropped: bool = False  # a state dropped, or the safe command sent: the episode is no context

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
    if data.task.obs_dim != policy.task.obs_dim:
        raise ValueError(f'{path}: observations of {data.task.obs_dim} values '
                         f'({data.task.name}); the policy observes {policy.task.obs_dim}')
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


def episode_arrays(task: Task, episode: EpisodeRecord, steps: int) -> dict[str, np.ndarray]:
    """The episode's transitions as the trainer reads them from a bag of it (the same
    function: the actions the commands carried out, the task's reward where the robot
    publishes none, no step after a fall)."""
    steps = min(steps, task.horizon)
    states = RobotState(*(np.stack(x) for x in zip(*episode.states[:steps + 1], strict=True)))
    rewards = (None if task.reward_observable else
               np.asarray(episode.rewards[:steps], np.float32))
    return episode_transitions(states, np.asarray(episode.commands[:steps]), rewards, task)


class ContextWorker:
    """One background thread: encode each finished episode, then predict the next code.

    `results` holds an EpisodeReport per episode submitted (or the exception that encoding
    it raised), in order; the controller's thread takes them.
    """

    def __init__(self, policy: DeployedPolicy, codes: np.ndarray) -> None:
        self.policy = policy
        self.codes = [np.asarray(c, np.float32) for c in codes]
        self.jobs: queue.SimpleQueue = queue.SimpleQueue()
        self.results: queue.SimpleQueue = queue.SimpleQueue()
        self.thread = threading.Thread(target=self._run, name='cospa-context', daemon=True)
        self.thread.start()

    def submit(self, number: int, episode: EpisodeRecord, steps: int) -> None:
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

    def _encode(self, number: int, episode: EpisodeRecord, steps: int) -> EpisodeReport:
        """The episode's transitions (`episode_arrays`), its code, and the code predicted for
        the next episode."""
        t = episode_arrays(self.policy.task, episode, steps)
        valid = t['mask']
        code = self.policy.encode(t['obs'][valid], t['action'][valid], t['reward'][valid],
                                  t['next_obs'][valid])
        self.codes.append(code)
        distance = self.policy.drift_distance(code)
        return EpisodeReport(number, steps, float(t['reward'][valid].sum()), code,
                             distance, distance > self.policy.drift_threshold,
                             self.policy.predict(np.asarray(self.codes[-self.policy.n_context:])))
