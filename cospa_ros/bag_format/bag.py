"""One deployment bag: decode its messages and check them, every check of the format in one place.

`load_bag` reads a bag's bytes (storage), its identity (task, deployment id, format version),
its topics as the task needs them, the episode windows, and turns them into the [M, H, ...]
arrays of one deployment through the task's own functions of the messages. What is wrong is
collected as BagProblems, so `--skip-bad` can leave the bag out and the validator reports
exactly what the reader would refuse.
"""
from __future__ import annotations

import hashlib
import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from cospa_core.deployments import episode_transitions, transition_arrays
from cospa_core.tasks.interface import RobotState, Task
from cospa_core.tasks.registry import task_from_dict, task_to_dict
from cospa_ros.bag_format.cdr import (
    TYPESTORE,
    bulk_decode,
    bulk_records,
    event_from_cdr,
    float64_layout,
    joint_state_layout,
    multiarray_layout,
    odometry_layout,
)
from cospa_ros.bag_format.checks import (
    BagError,
    BagProblem,
    Episode,
    check_finite,
    check_increasing,
    format_time,
    segment_episodes,
)
from cospa_ros.bag_format.storage import RECORD_HINT, RawBag, read_storage
from cospa_ros.contract import (
    COMMANDS_TOPIC,
    COMMANDS_TYPE,
    DEPLOYMENT_START,
    EPISODE_TOPIC,
    FORMAT_VERSION,
    JOINT_STATE_TYPE,
    JOINT_STATES_TOPIC,
    META_DEPLOYMENT_ID,
    META_FORMAT_VERSION,
    META_JOINT_NAMES,
    META_TASK,
    ODOMETRY_TOPIC,
    ODOMETRY_TYPE,
    READABLE_FORMAT_VERSIONS,
    REWARD_TOPIC,
    REWARD_TYPE,
    STEP_TOPICS,
    TOPIC_TYPES,
    EpisodeEvent,
)
from cospa_ros.observations import (
    action_from_command,
    check_joint_names,
    odometry_values,
    robot_state,
)


@dataclass
class LoadedBag:
    """What one bag holds once decoded and checked; `arrays` is None when it has problems."""

    path: Path
    problems: list[BagProblem] = field(default_factory=list)
    task: Task | None = None
    deployment_id: int | None = None
    arrays: dict[str, np.ndarray] | None = None
    counts: dict[str, int] = field(default_factory=dict)
    types: dict[str, str] = field(default_factory=dict)
    span_ns: tuple[int, int] | None = None
    salvaged: bool = False
    digest: bytes = b''  # sha256 of the step topics' messages: one recording, one digest

    def refuse(self, problem: BagProblem) -> None:
        self.problems.append(problem)
        self.arrays = None


def _decode_events(bag: Path, raw: RawBag) -> tuple[list[tuple[int, EpisodeEvent]],
                                                      list[BagProblem]]:
    events, problems = [], []
    for t, data in zip(raw.times[EPISODE_TOPIC].tolist(), raw.raws[EPISODE_TOPIC],
                       strict=True):
        try:
            events.append((t, event_from_cdr(data)))
        except ValueError as error:
            problems.append(BagProblem(bag, EPISODE_TOPIC, t, f'bad episode event: {error}',
                                       'send the events of cospa_ros.contract as JSON'))
    return events, problems


def _identity(bag: Path, raw: RawBag, events: list[tuple[int, EpisodeEvent]],
              task: Task | None) -> tuple[Task | None, int | None,
                                                   list[BagProblem]]:
    """The bag's task and deployment id, from its custom metadata (or, salvaged, its events)."""
    problems = []
    start = events[0][1] if events and events[0][1].event == DEPLOYMENT_START else None
    if start is None:
        problems.append(BagProblem(bag, EPISODE_TOPIC, events[0][0] if events else None,
                                   'the first episode event is not deployment_start',
                                   'publish deployment_start (task, joint_names) first'))
    if raw.metadata is None:  # salvaged without metadata.yaml: the events carry the same
        meta = {} if start is None else {
            META_FORMAT_VERSION: FORMAT_VERSION,
            META_TASK: json.dumps(start.get('task')),
            META_JOINT_NAMES: json.dumps(start.get('joint_names')),
            META_DEPLOYMENT_ID: str(start.deployment)}
    else:
        meta = raw.metadata
    missing = [k for k in (META_FORMAT_VERSION, META_TASK, META_JOINT_NAMES, META_DEPLOYMENT_ID)
               if k not in meta]
    if missing:
        problems.append(BagProblem(bag, None, None, f'custom metadata {missing} missing',
                                   RECORD_HINT))
        return None, None, problems
    if meta[META_FORMAT_VERSION] not in READABLE_FORMAT_VERSIONS:
        problems.append(BagProblem(bag, None, None, f'format version {meta[META_FORMAT_VERSION]!r}'
                                   f'; this reader reads {READABLE_FORMAT_VERSIONS}',
                                   RECORD_HINT))
    try:
        bag_task = task_from_dict(json.loads(meta[META_TASK]), source=f'{META_TASK} metadata')
        names = json.loads(meta[META_JOINT_NAMES])
        deployment = int(meta[META_DEPLOYMENT_ID])
        if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
            raise ValueError(f'{META_JOINT_NAMES} is {names!r}, not a JSON list of names')
    except (ValueError, TypeError, AttributeError) as error:
        problems.append(BagProblem(bag, None, None, f'malformed or unknown task metadata: {error}',
                                   'cospa.task must be the JSON of task_to_dict of a known task'))
        return None, None, problems
    try:
        check_joint_names(names, bag_task)
    except ValueError as error:
        problems.append(BagProblem(bag, None, None, f'{META_JOINT_NAMES} metadata: {error}',
                                   RECORD_HINT))
    if task is not None and bag_task != task:
        problems.append(BagProblem(bag, None, None, f'recorded for task {bag_task.name!r}, '
                                   f'not for the requested task {task.name!r}: they differ in '
                                   f'{task_difference(bag_task, task)}', 'pass the task the '
                                   'archive was recorded '
                                   'for (--task), or choose the archive of this task'))
    if start is not None and (start.deployment != deployment or
                              start.get('task') != task_to_dict(bag_task)):
        problems.append(BagProblem(bag, EPISODE_TOPIC, events[0][0], 'deployment_start '
                                   'disagrees with the bag metadata on deployment or task',
                                   RECORD_HINT))
    wrong_ids = [t for t, e in events if e.deployment != deployment]
    if wrong_ids:
        problems.append(BagProblem(bag, EPISODE_TOPIC, wrong_ids[0], f'{len(wrong_ids)} event(s) '
                                   f'name another deployment than {deployment}', RECORD_HINT))
    return bag_task, deployment, problems


def _check_joint_state_lengths(bag: Path, time_ns: int, names: Sequence[str],
                               lengths: Sequence[int]) -> None:
    """A JointState's position has one value per name; velocity and effort one each or none."""
    n, (position, velocity, effort) = len(names), lengths
    if position != n or velocity not in (0, n) or effort not in (0, n):
        raise BagError([BagProblem(bag, JOINT_STATES_TOPIC, time_ns,
                                   f'{position} positions, {velocity} velocities and {effort} '
                                   f'efforts for {n} names', 'the arrays of a JointState must '
                                   'have one value per name (velocity and effort may be empty)')])


def _decode_states(bag: Path, times: np.ndarray, raws: list[bytes], bulk: bool):
    """(names, stamps int64 ns, position [n, J], velocity [n, J or 0]) of the JointStates."""
    if bulk:
        try:
            names, lengths, layout = joint_state_layout(raws[0])
        except ValueError:
            layout = None
        records = bulk_decode(raws, layout) if layout else None
        if records is not None:
            _check_joint_state_lengths(bag, int(times[0]), names, lengths)
            stamps = records['sec'].astype(np.int64) * 10**9 + records['nanosec']
            position, velocity = (records[name] if n else np.zeros((len(raws), 0))
                                  for name, n in zip(('position', 'velocity'), lengths[:2],
                                                     strict=True))
            return names, stamps, position, velocity
    msgs = [TYPESTORE.deserialize_cdr(r, JOINT_STATE_TYPE) for r in raws]
    names = tuple(msgs[0].name)
    for t, msg in zip(times.tolist(), msgs, strict=True):
        if tuple(msg.name) != names:
            raise BagError([BagProblem(bag, JOINT_STATES_TOPIC, t, f'joint names change from '
                                       f'{list(names)} to {list(msg.name)}',
                                       'keep one fixed joint order for the whole deployment')])
        _check_joint_state_lengths(bag, t, names, (len(msg.position), len(msg.velocity),
                                                   len(msg.effort)))
    stamps = np.array([m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for m in msgs])
    velocity = (np.stack([m.velocity for m in msgs]) if len({len(m.velocity) for m in msgs}) == 1
                else None)
    if velocity is None:  # some messages carry velocities and some none
        first = next(t for t, m in zip(times.tolist(), msgs, strict=True)
                     if len(m.velocity) != len(msgs[0].velocity))
        raise BagError([BagProblem(bag, JOINT_STATES_TOPIC, first, 'some JointStates carry '
                                   'velocities and some none', 'publish velocities in every '
                                   'state or in none')])
    return names, stamps, np.stack([m.position for m in msgs]), velocity


def _decode_odometry(raws: list[bytes], bulk: bool) -> tuple[np.ndarray, np.ndarray]:
    """(stamps int64 ns, values [n, 13] in observations.odometry_values' order)."""
    records = bulk_records(raws, odometry_layout) if bulk else None
    if records is not None:
        stamps = records['sec'].astype(np.int64) * 10**9 + records['nanosec']
        return stamps, np.concatenate([records['pose'], records['twist']], -1)
    msgs = [TYPESTORE.deserialize_cdr(r, ODOMETRY_TYPE) for r in raws]
    stamps = np.array([m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for m in msgs])
    return stamps, np.stack([odometry_values(m) for m in msgs])


def _decode_commands(raws: list[bytes], bulk: bool) -> list[np.ndarray] | np.ndarray:
    """Command data [n, J], or a list of arrays when the lengths differ."""
    records = bulk_records(raws, multiarray_layout) if bulk else None
    if records is not None and 'data' in records.dtype.names:
        return records['data']
    data = [TYPESTORE.deserialize_cdr(r, COMMANDS_TYPE).data for r in raws]
    return np.stack(data) if len({len(x) for x in data}) == 1 else data


def _decode_rewards(raws: list[bytes], bulk: bool) -> np.ndarray:
    records = bulk_records(raws, float64_layout) if bulk else None
    if records is not None:
        return records['data']
    return np.array([TYPESTORE.deserialize_cdr(r, REWARD_TYPE).data for r in raws], np.float64)


def _first_undecodable(bag: Path, raw: RawBag) -> BagProblem | None:
    """The first message of a contract topic that its type cannot deserialize, if any."""
    for topic, msgtype in TOPIC_TYPES.items():
        for i, (t, data) in enumerate(zip(raw.times.get(topic, np.zeros(0)).tolist(),
                                          raw.raws.get(topic, []), strict=True)):
            try:
                TYPESTORE.deserialize_cdr(data, msgtype)
            except Exception as error:  # noqa: BLE001 - rosbags raises many types on bad CDR
                return BagProblem(bag, topic, t, f'undecodable {msgtype} message ({len(data)} '
                                  f'bytes, in {raw.file_of(topic, i)}): '
                                  f'{type(error).__name__}: {error}', RECORD_HINT)
    return None


def _task_topics(task: Task, counts: dict[str, int]) -> list[str]:
    """The topics a bag of `task` must hold beside the states, commands and events: /odom for a
    floating base, and /reward unless the task computes it from the states."""
    return ([ODOMETRY_TOPIC] if task.needs_odometry else []) + (
        [] if task.reward_observable and not counts.get(REWARD_TOPIC) else [REWARD_TOPIC])


def _step_topics(task: Task, counts: dict[str, int]) -> list[str]:
    """The step topics this bag of `task` is read from (STEP_TOPICS that it must hold)."""
    needed = {JOINT_STATES_TOPIC, COMMANDS_TOPIC, *_task_topics(task, counts)}
    return [t for t in STEP_TOPICS if t in needed]


def _missing_topics(bag: Path, types: dict[str, str], counts: dict[str, int],
                    topics: Sequence[str]) -> list[BagProblem]:
    """A problem for each of `topics` that the bag lacks or holds no message of."""
    problems = []
    for topic in topics:
        hint = f'record {topic}; {RECORD_HINT}'
        if topic == REWARD_TOPIC:
            hint = (f'record {topic}: the reward of this task depends on z, so the states do '
                    f'not determine it; {RECORD_HINT}')
        if topic not in types:
            problems.append(BagProblem(bag, topic, None, f'topic {topic} ({TOPIC_TYPES[topic]}) '
                                       'is missing', hint))
        elif not counts.get(topic):
            problems.append(BagProblem(bag, topic, None, 'no messages', hint))
    return problems


def load_bag(bag: Path, task: Task | None, salvage: bool, bulk: bool) -> LoadedBag:
    """Decode and check one deployment bag: every check of the format happens here."""
    out = LoadedBag(bag)
    try:
        raw = read_storage(bag, salvage)
    except BagError as error:
        out.problems = error.problems
        return out
    out.salvaged, out.types = raw.salvaged, raw.types
    out.counts = {topic: len(t) for topic, t in raw.times.items()}
    if spans := [(int(t[0]), int(t[-1])) for t in raw.times.values() if len(t)]:
        out.span_ns = min(a for a, _ in spans), max(b for _, b in spans)
    for topic, msgtype in TOPIC_TYPES.items():
        got = raw.types.get(topic)
        if got is not None and got != msgtype:
            out.problems.append(BagProblem(bag, topic, None, f'type {got}; expected {msgtype}',
                                           f'publish {msgtype} on {topic}'))
    out.problems += _missing_topics(bag, raw.types, out.counts,
                                    (JOINT_STATES_TOPIC, COMMANDS_TOPIC, EPISODE_TOPIC))
    if out.problems:
        return out
    events, out.problems = _decode_events(bag, raw)
    out.task, out.deployment_id, problems = _identity(bag, raw, events, task)
    out.problems += problems
    if out.task is None:
        return out
    out.problems += _missing_topics(bag, raw.types, out.counts,
                                    _task_topics(out.task, out.counts))
    if out.problems:
        return out
    out.digest = hashlib.sha256(b''.join(r for topic in _step_topics(out.task, out.counts)
                                         for r in raw.raws[topic])).digest()
    try:
        arrays = _decode_and_check(bag, raw, events, out.task, salvage, bulk, out.problems)
    except BagError as error:
        out.problems += error.problems
        return out
    except Exception:
        undecodable = _first_undecodable(bag, raw)
        if undecodable is None:
            raise  # every message decodes: this is a bug of the reader, not of the bag
        out.problems.append(undecodable)
        return out
    if not out.problems:
        out.arrays = arrays
    return out


def _float32_values(bag: Path, topic: str, times: np.ndarray, values: np.ndarray,
                    what: str, problems: list[BagProblem]) -> np.ndarray:
    """float32 values, with a problem for any that are NaN, infinite or beyond float32."""
    with np.errstate(over='ignore'):
        single = np.asarray(values, np.float64).astype(np.float32)
    problems += check_finite(bag, topic, times, single, what, np.asarray(values, np.float64))
    return single


def _decode_and_check(bag: Path, raw: RawBag, events: list, task: Task,
                      salvage: bool, bulk: bool, problems: list[BagProblem]) -> dict:
    times = {topic: raw.times[topic] for topic in _step_topics(task, {
        t: len(x) for t, x in raw.times.items()})}
    state_times = times[JOINT_STATES_TOPIC]
    names, stamps, position, velocity = _decode_states(bag, state_times,
                                                       raw.raws[JOINT_STATES_TOPIC], bulk)
    odometry = None
    if ODOMETRY_TOPIC in times:
        odometry_stamps, odometry = _decode_odometry(raw.raws[ODOMETRY_TOPIC], bulk)
        odometry = _float32_values(bag, ODOMETRY_TOPIC, times[ODOMETRY_TOPIC], odometry,
                                   'poses or twists', problems)
        problems += check_increasing(bag, ODOMETRY_TOPIC, times[ODOMETRY_TOPIC],
                                     odometry_stamps)
        if len(odometry_stamps) == len(stamps) and (odometry_stamps != stamps).any():
            k = int(np.argmax(odometry_stamps != stamps))
            problems.append(BagProblem(bag, ODOMETRY_TOPIC, int(times[ODOMETRY_TOPIC][k]),
                                       f'odometry stamped {format_time(int(odometry_stamps[k]))}'
                                       f' beside the JointState of {format_time(int(stamps[k]))}',
                                       'stamp each /odom with the time of its JointState'))
    try:
        states = robot_state(names, _float32_values(bag, JOINT_STATES_TOPIC, state_times,
                                                    position, 'positions', problems),
                             _float32_values(bag, JOINT_STATES_TOPIC, state_times, velocity,
                                             'velocities', problems), odometry, task)
    except ValueError as error:
        raise BagError([BagProblem(bag, JOINT_STATES_TOPIC, int(state_times[0]), str(error),
                                   'publish the task joints in the task order, with what the '
                                   'task observes (docs/bag-format.md)')]) from None
    commands = _decode_commands(raw.raws[COMMANDS_TOPIC], bulk)
    bad = [i for i, c in enumerate(commands) if len(c) != task.act_dim]
    if bad:
        try:
            action_from_command(commands[bad[0]], task)
        except ValueError as error:
            raise BagError([BagProblem(bag, COMMANDS_TOPIC, int(times[COMMANDS_TOPIC][bad[0]]),
                                       f'{len(bad)} command(s) of the wrong length: {error}',
                                       'send one value per joint (forward_command_controller '
                                       'ignores other lengths)')]) from None
    commands = _float32_values(bag, COMMANDS_TOPIC, times[COMMANDS_TOPIC],
                               np.asarray(commands), 'commands', problems)
    rewards = (_float32_values(bag, REWARD_TOPIC, times[REWARD_TOPIC],
                               _decode_rewards(raw.raws[REWARD_TOPIC], bulk), 'rewards', problems)
               if REWARD_TOPIC in times else None)
    problems += check_increasing(bag, JOINT_STATES_TOPIC, state_times, stamps)
    episodes, segment_problems = segment_episodes(bag, events, times, salvage)
    problems += segment_problems
    long = [e for e in episodes if e.steps > task.horizon]
    if long:
        problems.append(BagProblem(bag, EPISODE_TOPIC, long[0].start_ns,
                                   f'episode {long[0].index} has {long[0].steps} steps; task '
                                   f'{task.name!r} has horizon {task.horizon}',
                                   'end episodes at the task horizon, or use a task (YAML) '
                                   'with a longer horizon'))
    if len(episodes) > task.episodes_per_deployment:
        extra = episodes[task.episodes_per_deployment]
        problems.append(BagProblem(bag, EPISODE_TOPIC, extra.start_ns,
                                   f'{len(episodes)} episodes; task {task.name!r} has '
                                   f'{task.episodes_per_deployment} per deployment (M)',
                                   'end the deployment after M episodes, or use a task (YAML) '
                                   'with a larger episodes_per_deployment'))
    if problems or long:
        return {}
    return _episode_arrays(episodes, states, commands, rewards, task)


def _episode_arrays(episodes: list[Episode], states: RobotState, commands: np.ndarray,
                    rewards: np.ndarray | None, task: Task) -> dict[str, np.ndarray]:
    """[M, H, ...] arrays of the episodes (cospa_core.deployments.episode_transitions)."""
    arrays = []
    for e in episodes:
        s = RobotState(*(x[e.slices[JOINT_STATES_TOPIC]] for x in states[:2]),
                       states.odometry[e.slices[ODOMETRY_TOPIC]] if task.needs_odometry
                       else states.odometry[e.slices[JOINT_STATES_TOPIC]])
        arrays.append(episode_transitions(
            s, commands[e.slices[COMMANDS_TOPIC]],
            None if rewards is None else rewards[e.slices[REWARD_TOPIC]], task))
    out = ({key: np.stack([a[key] for a in arrays]) for key in arrays[0]} if arrays
           else transition_arrays(task, 0))
    out['hidden'] = np.array([e.hidden for e in episodes], np.float32)
    return out


def task_difference(a: Task, b: Task) -> str:
    """The fields in which two tasks differ, e.g. "horizon 50 vs 5"."""
    x, y = task_to_dict(a), task_to_dict(b)
    return ', '.join(f'{k} {x.get(k)!r} vs {y.get(k)!r}' for k in sorted(set(x) | set(y))
                     if x.get(k) != y.get(k))
