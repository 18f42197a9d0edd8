"""Deployment arrays <-> a bag archive: one rosbag2 bag (mcap, zstd chunks) per deployment.

The format is documented in docs/bag-format.md. Both directions work on whole topics at once:
every message of a topic in one bag has the same CDR layout (same joint names, same lengths),
so the values sit at fixed byte offsets and numpy reads or writes them for all messages in one
go; any message that breaks the pattern sends the topic through per-message (de)serialization.
CDR, not storage, is the bottleneck of bags in Python (docs/bag-format.md, "Recording with
logger_node"). The bytes themselves are read by cospa_ros.bag_storage, and decoded archives are
cached by cospa_ros.bag_cache.
"""
from __future__ import annotations

import hashlib
import json
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from cospa_core.deployments import Deployments
from cospa_core.task_interface import RobotState, Task
from cospa_core.tasks import get_task, task_from_dict, task_to_dict
from cospa_ros import bag_cache
from cospa_ros.bag_checks import (
    BagError,
    BagProblem,
    Episode,
    check_finite,
    check_increasing,
    format_time,
    segment_episodes,
)
from cospa_ros.bag_storage import RECORD_HINT, RawBag, read_storage
from cospa_ros.bag_writer import TYPESTORE, DeploymentBagWriter, event_message
from cospa_ros.contract import (
    COMMANDS_TOPIC,
    COMMANDS_TYPE,
    DEPLOYMENT_END,
    DEPLOYMENT_START,
    EPISODE_END,
    EPISODE_START,
    EPISODE_TOPIC,
    EPISODE_TYPE,
    FORMAT_VERSION,
    JOINT_STATE_TYPE,
    JOINT_STATES_TOPIC,
    META_DEPLOYMENT_ID,
    META_FORMAT_VERSION,
    META_HIDDEN_RECORDED,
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
    command_from_action,
    joint_state_arrays,
    odometry_values,
    robot_state,
)

CACHE_VERSION = '3'  # bump when a change of the reader changes what it accepts
CDR_LE = b'\x00\x01\x00\x00'


# -- CDR layouts: where the values of a message sit, learned from one message ------------------

@dataclass(frozen=True)
class _Layout:
    """A message size, a numpy record dtype over its value fields, and which bytes vary."""

    size: int
    dtype: np.dtype
    variable: np.ndarray  # bool [size]: bytes that may differ between messages


class _Cursor:
    """Walks little-endian CDR (XCDR1) as rosbags and rmw write it: aligned from byte 4."""

    def __init__(self, raw: bytes) -> None:
        if bytes(raw[:4]) != CDR_LE:
            raise ValueError('not little-endian CDR')
        self.raw, self.pos, self.fields = raw, 4, []

    def align(self, n: int) -> int:
        self.pos += -(self.pos - 4) % n
        return self.pos

    def uint32(self) -> int:
        self.align(4)
        self.pos += 4
        if self.pos > len(self.raw):
            raise ValueError('CDR ends inside a length')
        return int.from_bytes(self.raw[self.pos - 4:self.pos], 'little')

    def count(self) -> int:
        """A sequence length, which no message can exceed in bytes."""
        n = self.uint32()
        if n > len(self.raw) - self.pos:
            raise ValueError(f'a sequence of {n} elements in {len(self.raw)} bytes')
        return n

    def string(self) -> str:
        n = self.count()
        self.pos += n
        return bytes(self.raw[self.pos - n:self.pos - 1]).decode()

    def scalar(self, name: str, fmt: str) -> None:
        size = np.dtype(fmt).itemsize
        self.fields.append((name, fmt, self.align(size), size))
        self.pos += size

    def fixed_float64s(self, name: str, n: int) -> None:
        self.fields.append((name, ('<f8', (n,)), self.align(8), 8 * n))
        self.pos += 8 * n

    def float64s(self, name: str) -> int:
        n = self.count()
        if n:
            self.fields.append((name, ('<f8', (n,)), self.align(8), 8 * n))
            self.pos += 8 * n
        return n

    def layout(self) -> _Layout:
        if self.pos != len(self.raw):
            raise ValueError(f'layout ends at byte {self.pos} of {len(self.raw)}')
        variable = np.zeros(self.pos, bool)
        for _, _, offset, size in self.fields:
            variable[offset:offset + size] = True
        dtype = np.dtype({'names': [f[0] for f in self.fields],
                          'formats': [f[1] for f in self.fields],
                          'offsets': [f[2] for f in self.fields], 'itemsize': self.pos})
        return _Layout(self.pos, dtype, variable)


def _joint_state_layout(raw: bytes) -> tuple[tuple[str, ...], tuple[int, ...], _Layout]:
    """(names, lengths of position, velocity and effort, layout) of a JointState."""
    c = _Cursor(raw)
    c.scalar('sec', '<i4')
    c.scalar('nanosec', '<u4')
    c.string()  # frame_id
    names = tuple(c.string() for _ in range(c.count()))
    lengths = tuple(c.float64s(name) for name in ('position', 'velocity', 'effort'))
    return names, lengths, c.layout()


def _odometry_layout(raw: bytes) -> _Layout:
    """An Odometry: header, child_frame_id, pose (7 values, covariance), twist (6, covariance)."""
    c = _Cursor(raw)
    c.scalar('sec', '<i4')
    c.scalar('nanosec', '<u4')
    c.string()  # frame_id
    c.string()  # child_frame_id
    c.fixed_float64s('pose', 7)
    c.fixed_float64s('pose_covariance', 36)
    c.fixed_float64s('twist', 6)
    c.fixed_float64s('twist_covariance', 36)
    return c.layout()


def _multiarray_layout(raw: bytes) -> _Layout:
    c = _Cursor(raw)
    for _ in range(c.count()):  # layout.dim: label, size, stride
        c.string()
        c.uint32()
        c.uint32()
    c.uint32()  # layout.data_offset
    c.float64s('data')
    return c.layout()


def _float64_layout(raw: bytes) -> _Layout:
    c = _Cursor(raw)
    c.scalar('data', '<f8')
    return c.layout()


def _bulk_decode(raws: Sequence[bytes], layout: _Layout) -> np.ndarray | None:
    """The value records [n] of messages that all share `layout`; None when one does not."""
    if set(map(len, raws)) != {layout.size}:
        return None
    joined = b''.join(raws)
    rows = np.frombuffer(joined, np.uint8).reshape(len(raws), layout.size)
    fixed = ~layout.variable
    if not (rows[:, fixed] == rows[0, fixed]).all():
        return None
    return np.frombuffer(joined, layout.dtype)


def _bulk_encode(template: bytes, layout: _Layout, **values: np.ndarray) -> list[bytes]:
    """Messages equal to `template` except for the given fields, one per row of the values."""
    n = len(next(iter(values.values())))
    records = np.tile(np.frombuffer(template, np.uint8), n).view(layout.dtype)
    for name, value in values.items():
        records[name] = value
    data, size = records.tobytes(), layout.size
    return [data[i * size:(i + 1) * size] for i in range(n)]


def _serialize(msg: object, msgtype: str) -> bytes:
    return bytes(TYPESTORE.serialize_cdr(msg, msgtype))


def _joint_state_template(names: Sequence[str]) -> tuple[bytes, _Layout]:
    types = TYPESTORE.types
    msg = types[JOINT_STATE_TYPE](
        types['std_msgs/msg/Header'](types['builtin_interfaces/msg/Time'](0, 0), ''),
        list(names), np.zeros(len(names)), np.zeros(0), np.zeros(0))
    raw = _serialize(msg, JOINT_STATE_TYPE)
    return raw, _joint_state_layout(raw)[2]


def _command_template(n: int) -> tuple[bytes, _Layout]:
    types = TYPESTORE.types
    msg = types[COMMANDS_TYPE](types['std_msgs/msg/MultiArrayLayout']([], 0), np.zeros(n))
    raw = _serialize(msg, COMMANDS_TYPE)
    return raw, _multiarray_layout(raw)


# -- writing --------------------------------------------------------------------------------

def _check_writable(d: Deployments, task: Task) -> None:
    """Refuse arrays the format cannot hold, or that the reader would reject."""
    n, m, h = d.reward.shape
    if d.obs.shape != (n, m, h, task.obs_dim) or d.action.shape != (n, m, h, task.act_dim):
        raise ValueError(f'deployments of shape obs {d.obs.shape}, action {d.action.shape} do '
                         f'not fit task {task.name!r} (obs_dim {task.obs_dim})')
    if (d.mask[..., 1:] > d.mask[..., :-1]).any():
        raise ValueError('mask must be a prefix per episode: steps happen until the episode ends')
    if d.terminal.any():
        raise ValueError('the bag format records no terminal states (episodes end by time limit)')
    pairs = d.mask[..., 1:, None]
    if not np.where(pairs, d.next_obs[..., :-1, :] == d.obs[..., 1:, :], True).all():
        raise ValueError('next_obs[k] must equal obs[k+1]: a bag holds one state per step')
    for name in ('obs', 'action', 'reward', 'next_obs'):
        values = getattr(d, name)
        mask = d.mask if values.ndim == 3 else d.mask[..., None]
        if not np.where(mask, np.isfinite(values), True).all():
            raise ValueError(f'{name} holds NaN or infinite values on valid steps')


def write_deployments(deployments: Deployments, task: Task, out_dir: Path,
                      dt: float = 0.02, start_ns: int = 0, first_id: int = 0,
                      progress: bool = True) -> list[Path]:
    """Write each deployment to its own bag, out_dir/deployment_{id:05d}; returns their paths.

    Times are sim time from `start_ns` in steps of `dt`: an episode's states s_k at
    T + k*dt, its commands a_k with s_k and its rewards r_k with s_{k+1}. The true z of each
    episode is recorded when it is known (not NaN).
    """
    d = Deployments(*(np.asarray(x) for x in deployments))
    _check_writable(d, task)
    dt_ns = round(dt * 1e9)
    if dt_ns <= 0:
        raise ValueError(f'dt must be positive, got {dt}')
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    names, _, _ = joint_state_arrays(d.obs[:0, 0, 0], task)
    templates = {JOINT_STATES_TOPIC: _joint_state_template(names),
                 COMMANDS_TOPIC: _command_template(task.act_dim)}
    reward_raw = _serialize(TYPESTORE.types[REWARD_TYPE](0.0), REWARD_TYPE)
    templates[REWARD_TOPIC] = reward_raw, _float64_layout(reward_raw)
    paths = []
    for i in tqdm(range(len(d.reward)), 'writing bags', unit='bag', disable=not progress):
        path = out_dir / f'deployment_{first_id + i:05d}'
        _write_deployment(path, first_id + i, d.select(i), task, templates, dt_ns, start_ns)
        paths.append(path)
    return paths


def _write_deployment(path: Path, deployment: int, d: Deployments, task: Task,
                      templates: dict, dt_ns: int, start_ns: int) -> None:
    steps = d.mask.sum(-1)
    states = np.concatenate([np.concatenate([d.obs[j, :max(s, 1)], d.next_obs[j, s - 1:s]])
                             for j, s in enumerate(steps)])
    valid = d.mask.astype(bool)
    episode_start = start_ns + dt_ns * (1 + np.concatenate([[0], np.cumsum(steps + 1)[:-1]]))
    stamps = np.concatenate([t + dt_ns * np.arange(s + 1)
                             for t, s in zip(episode_start, steps, strict=True)])
    _, position, _ = joint_state_arrays(states, task)
    sec, nanosec = np.divmod(stamps, 10**9)
    state_msgs = _bulk_encode(*templates[JOINT_STATES_TOPIC], sec=sec, nanosec=nanosec,
                              position=position)
    command_msgs = _bulk_encode(*templates[COMMANDS_TOPIC],
                                data=command_from_action(d.action[valid], task))
    reward_msgs = _bulk_encode(*templates[REWARD_TOPIC], data=d.reward[valid].astype(np.float64))
    hidden = d.hidden.astype(np.float32)
    recorded = bool(np.isfinite(hidden).any())

    with DeploymentBagWriter(path) as bag:
        bag.set_metadata(META_TASK, json.dumps(task_to_dict(task), sort_keys=True))
        bag.set_metadata(META_JOINT_NAMES, json.dumps(list(task.joint_names)))
        bag.set_metadata(META_DEPLOYMENT_ID, str(deployment))
        bag.set_metadata(META_HIDDEN_RECORDED, 'true' if recorded else 'false')
        bag.write(EPISODE_TOPIC, start_ns, event_message(EpisodeEvent(
            DEPLOYMENT_START, deployment,
            fields=(('joint_names', list(task.joint_names)), ('task', task_to_dict(task))))))
        state, action = 0, 0
        for j, (t0, s) in enumerate(zip(episode_start.tolist(), steps.tolist(), strict=True)):
            z = () if np.isnan(hidden[j]) else (('hidden', float(hidden[j])),)
            bag.write(EPISODE_TOPIC, t0, event_message(EpisodeEvent(EPISODE_START, deployment,
                                                                     j, z)))
            for k in range(s + 1):
                t = t0 + k * dt_ns
                if k:
                    bag.write(REWARD_TOPIC, t, reward_msgs[action + k - 1])
                bag.write(JOINT_STATES_TOPIC, t, state_msgs[state + k])
                if k < s:
                    bag.write(COMMANDS_TOPIC, t, command_msgs[action + k])
            state, action = state + s + 1, action + s
            bag.write(EPISODE_TOPIC, t0 + s * dt_ns, event_message(EpisodeEvent(
                EPISODE_END, deployment, j, (('steps', s),))))
        end_ns = int(episode_start[-1] + (steps[-1] + 1) * dt_ns) if len(steps) else start_ns + 1
        bag.write(EPISODE_TOPIC, end_ns, event_message(EpisodeEvent(
            DEPLOYMENT_END, deployment, fields=(('episodes', len(steps)),))))


# -- reading one bag -------------------------------------------------------------------------

@dataclass
class _LoadedBag:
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
            text = TYPESTORE.deserialize_cdr(data, EPISODE_TYPE).data
            events.append((t, EpisodeEvent.from_json(text)))
        except Exception as error:  # noqa: BLE001 - rosbags raises many types on bad CDR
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
            names, lengths, layout = _joint_state_layout(raws[0])
        except ValueError:
            layout = None
        records = _bulk_decode(raws, layout) if layout else None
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
    if bulk:
        try:
            records = _bulk_decode(raws, _odometry_layout(raws[0]))
        except ValueError:
            records = None
        if records is not None:
            stamps = records['sec'].astype(np.int64) * 10**9 + records['nanosec']
            return stamps, np.concatenate([records['pose'], records['twist']], -1)
    msgs = [TYPESTORE.deserialize_cdr(r, ODOMETRY_TYPE) for r in raws]
    stamps = np.array([m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for m in msgs])
    return stamps, np.stack([odometry_values(m) for m in msgs])


def _decode_commands(raws: list[bytes], bulk: bool) -> list[np.ndarray] | np.ndarray:
    """Command data [n, J], or a list of arrays when the lengths differ."""
    if bulk:
        try:
            records = _bulk_decode(raws, _multiarray_layout(raws[0]))
        except ValueError:
            records = None
        if records is not None and 'data' in records.dtype.names:
            return records['data']
    data = [TYPESTORE.deserialize_cdr(r, COMMANDS_TYPE).data for r in raws]
    return np.stack(data) if len({len(x) for x in data}) == 1 else data


def _decode_rewards(raws: list[bytes], bulk: bool) -> np.ndarray:
    if bulk:
        try:
            records = _bulk_decode(raws, _float64_layout(raws[0]))
        except ValueError:
            records = None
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


def _load_bag(bag: Path, task: Task | None, salvage: bool, bulk: bool) -> _LoadedBag:
    """Decode and check one deployment bag: every check of the format happens here."""
    out = _LoadedBag(bag)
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
    """[M, H, ...] arrays of the episodes, through the task's own functions of the messages:
    observations, rewards where /reward is not recorded, and falls (steps after one are
    masked; the transition into it is terminal)."""
    m, h = len(episodes), task.horizon
    out = {'obs': np.zeros((m, h, task.obs_dim), np.float32),
           'action': np.zeros((m, h, task.act_dim), np.float32),
           'reward': np.zeros((m, h), np.float32),
           'next_obs': np.zeros((m, h, task.obs_dim), np.float32),
           'mask': np.zeros((m, h), bool),
           'terminal': np.zeros((m, h), bool),
           'hidden': np.array([e.hidden for e in episodes], np.float32)}
    for j, e in enumerate(episodes):
        s = RobotState(*(x[e.slices[JOINT_STATES_TOPIC]] for x in states[:2]),
                       states.odometry[e.slices[ODOMETRY_TOPIC]] if task.needs_odometry
                       else states.odometry[e.slices[JOINT_STATES_TOPIC]])
        c = commands[e.slices[COMMANDS_TOPIC]]
        obs = task.observation(s, c)
        r = (rewards[e.slices[REWARD_TOPIC]] if rewards is not None else task.reward(s, c))
        fell = np.flatnonzero(task.terminated(RobotState(*(x[1:] for x in s))))
        k = e.steps if not len(fell) else int(fell[0]) + 1
        out['obs'][j, :k], out['next_obs'][j, :k] = obs[:k], obs[1:k + 1]
        out['action'][j, :k] = action_from_command(c[:k], task)
        out['reward'][j, :k] = r[:k]
        out['mask'][j, :k] = True
        out['terminal'][j, k - 1] = bool(len(fell))
    return out


# -- archives ---------------------------------------------------------------------------------

@dataclass
class ArchiveData:
    """The deployments of an archive as arrays, and what was read, skipped or salvaged."""

    deployments: Deployments       # numpy arrays [N, M, H, ...]
    task: Task
    bags: list[Path]               # the bag of each deployment, in order
    skipped: list[BagProblem]      # problems of the bags left out (skip_bad)
    deployment_ids: list[int]
    salvaged: list[Path]           # bags read up to their cut (salvage)


def find_bags(path: Path) -> list[Path]:
    """The deployment bags of an archive (a directory of bag directories, or one bag)."""
    path = Path(path)
    if not path.is_dir():
        reason = 'does not exist' if not path.exists() else 'is not a directory'
        raise BagError([BagProblem(path, None, None, f'archive {reason}',
                                   'pass a bag directory or a directory of bag directories')])
    if (path / 'metadata.yaml').exists() or any(path.glob('*.mcap')):
        return [path]
    bags = sorted(p for p in path.iterdir() if p.is_dir() and not p.name.startswith('.'))
    if not bags:
        raise BagError([BagProblem(path, None, None, 'no bags found',
                                   'an archive holds one bag directory per deployment, '
                                   'e.g. deployment_00000/metadata.yaml')])
    return bags


def task_difference(a: Task, b: Task) -> str:
    """The fields in which two tasks differ, e.g. "horizon 50 vs 5"."""
    x, y = task_to_dict(a), task_to_dict(b)
    return ', '.join(f'{k} {x.get(k)!r} vs {y.get(k)!r}' for k in sorted(set(x) | set(y))
                     if x.get(k) != y.get(k))


def _check_one_task(loaded: list[_LoadedBag]) -> None:
    """Bags whose task differs from the one most bags hold are the odd ones out."""
    tasks = Counter(json.dumps(task_to_dict(x.task), sort_keys=True)
                    for x in loaded if x.task is not None)
    if len(tasks) < 2:
        return
    majority, n = tasks.most_common(1)[0]
    holders = [x for x in loaded if x.task is not None
               and json.dumps(task_to_dict(x.task), sort_keys=True) == majority]
    main = holders[0].task
    for x in loaded:
        if x.task is not None and x.task != main:
            x.refuse(BagProblem(x.path, None, None, f'task {x.task.name!r} differs from the '
                                f'task {main.name!r} of {n} of the {sum(tasks.values())} bags '
                                f'(e.g. {holders[0].path.name}) in '
                                f'{task_difference(x.task, main)}',
                                'keep one task per archive, or pass --task'))


def _check_duplicates(loaded: list[_LoadedBag]) -> None:
    """One deployment, one bag: among the readable bags, refuse repeated ids, and copies of
    another bag's recording (a bag refused for other reasons spoils no good one)."""
    by_id: dict[int, list[_LoadedBag]] = {}
    first_of: dict[bytes, _LoadedBag] = {}
    for x in (x for x in loaded if x.arrays is not None):
        by_id.setdefault(x.deployment_id, []).append(x)
        if first_of.setdefault(x.digest, x) is not x:
            x.refuse(BagProblem(x.path, None, None, f'holds the same states, commands and '
                                f'rewards as {first_of[x.digest].path.name}: a copy of that '
                                'recording', 'remove the copy from the archive'))
    for deployment, holders in by_id.items():
        names = [x.path.name for x in holders]
        for x in holders if len(holders) > 1 else ():
            x.refuse(BagProblem(x.path, None, None, f'deployment id {deployment} is in '
                                f'{len(holders)} bags ({", ".join(names)})',
                                'give each deployment its own id (cospa.deployment_id and '
                                'the events), or remove the wrong bag'))


def _scan(bags: list[Path], task: Task | None, salvage: bool, bulk: bool,
          progress: bool) -> list[_LoadedBag]:
    """Load every bag, then check the archive as a whole: one task, each deployment once."""
    loaded = [_load_bag(bag, task, salvage, bulk)
              for bag in tqdm(bags, 'reading bags', unit='bag', disable=not progress)]
    if task is None:
        _check_one_task(loaded)
    _check_duplicates(loaded)
    return loaded


def validate_archive(path: Path, task: Task | str | None = None,
                     salvage: bool = False) -> list[BagProblem]:
    """Every problem that `read_archive` would raise or skip; [] for a clean archive."""
    task = get_task(task) if isinstance(task, str) else task
    try:
        bags = find_bags(path)
    except BagError as error:
        return error.problems
    return [p for x in _scan(bags, task, salvage, True, False) for p in x.problems]


def read_archive(path: Path, task: Task | str | None = None, skip_bad: bool = False,
                 salvage: bool = False, cache: bool = True, progress: bool = True,
                 bulk: bool = True, train_fraction: float | None = None) -> ArchiveData:
    """Decode an archive into Deployments [N, M, H, ...], checking every bag.

    A bad bag raises BagError, or with `skip_bad` is left out and listed in `skipped`.
    Episodes shorter than H and deployments with fewer than M episodes are padded with
    mask False; hidden is NaN where it was not recorded. `salvage` reads bags that were cut
    off up to their last complete chunk and keeps their complete episodes. Decoded archives
    are cached by content (cospa_ros.bag_cache). `bulk=False` decodes message by message (the
    reference path, for tests and benchmarks). `task` may be a name or YAML path. With
    `train_fraction`, too few readable deployments to split into training and held-out ones
    is a BagError too.
    """
    task = get_task(task) if isinstance(task, str) else task
    bags = find_bags(path)
    key = bag_cache.cache_key([CACHE_VERSION, FORMAT_VERSION, salvage,
                               task and task_to_dict(task)], bags) if cache else None
    data = _from_cache(key, bags) if key else None
    if data is None:
        data = _assemble(_scan(bags, task, salvage, bulk, progress), task)
        if key:
            _to_cache(key, bags, data)
    if data.skipped and not skip_bad:
        raise BagError(data.skipped)
    if train_fraction is not None:
        _check_split(path, data, train_fraction)
    return data


def _check_split(path: Path, data: ArchiveData, fraction: float) -> None:
    n = len(data.bags)
    if 0 < round(n * fraction) < n:
        return
    need = next(k for k in range(2, 10**6) if 0 < round(k * fraction) < k)
    skipped = sorted({p.bag.name for p in data.skipped})
    raise BagError([BagProblem(Path(path), None, None, f'{n} readable deployment(s)'
                               + (f' ({len(skipped)} bad bag(s) skipped: {", ".join(skipped)})'
                                  if skipped else '')
                               + f'; a train fraction of {fraction} needs at least {need}, so '
                               'that training and held-out evaluation each get one',
                               'record more deployments, or fix the skipped bags')])


def _assemble(loaded: list[_LoadedBag], task: Task | None) -> ArchiveData:
    good = [x for x in loaded if x.arrays is not None]
    skipped = [p for x in loaded for p in x.problems]
    if not good:
        raise BagError(skipped or [BagProblem(loaded[0].path, None, None, 'no deployments')])
    task = task or good[0].task
    m = task.episodes_per_deployment
    arrays = {}
    for name in ('obs', 'action', 'reward', 'next_obs', 'mask', 'terminal', 'hidden'):
        parts = []
        for x in good:
            a = x.arrays[name]
            pad = [(0, m - len(a))] + [(0, 0)] * (a.ndim - 1)
            parts.append(np.pad(a, pad, constant_values=np.nan if name == 'hidden' else 0))
        arrays[name] = np.stack(parts)
    deployments = Deployments(arrays['obs'], arrays['action'], arrays['reward'],
                              arrays['next_obs'], arrays['mask'], arrays['terminal'],
                              arrays['hidden'])
    return ArchiveData(deployments, task, [x.path for x in good], skipped,
                       [x.deployment_id for x in good], [x.path for x in good if x.salvaged])


def _from_cache(key: str, bags: list[Path]) -> ArchiveData | None:
    """The cached decode of `key`, or None when absent, broken or not for these bags."""
    entry = bag_cache.load(key)
    if entry is None:
        return None
    arrays, info = entry
    try:
        deployments = Deployments(*(arrays[name] for name in Deployments._fields))
        if info['bags'] != [str(b) for b in bags] or any(len(x) != len(info['good'])
                                                         for x in deployments):
            return None
        return ArchiveData(deployments, task_from_dict(info['task']),
                           [Path(b) for b in info['good']],
                           [BagProblem.from_dict(p) for p in info['skipped']],
                           info['deployment_ids'], [Path(b) for b in info['salvaged']])
    except (KeyError, TypeError, ValueError):
        return None


def _to_cache(key: str, bags: list[Path], data: ArchiveData) -> None:
    bag_cache.save(key, data.deployments._asdict(), {
        'bags': [str(b) for b in bags], 'good': [str(b) for b in data.bags],
        'task': task_to_dict(data.task), 'skipped': [p.to_dict() for p in data.skipped],
        'deployment_ids': data.deployment_ids, 'salvaged': [str(b) for b in data.salvaged]})


# -- inspection --------------------------------------------------------------------------------

def inspect_archive(path: Path, salvage: bool = False) -> dict:
    """A summary of an archive: deployments, episodes, topics with counts and rates, task, z."""
    bags = find_bags(path)
    loaded = _scan(bags, None, salvage, True, False)
    good = [x for x in loaded if x.arrays is not None]
    task = next((x.task for x in loaded if x.task is not None), None)
    duration = sum((x.span_ns[1] - x.span_ns[0]) / 1e9 for x in loaded if x.span_ns)
    topics: dict[str, dict] = {}
    for x in loaded:
        for topic, count in x.counts.items():
            entry = topics.setdefault(topic, {'type': x.types.get(topic), 'count': 0})
            entry['count'] += count
    for entry in topics.values():
        entry['rate_hz'] = entry['count'] / duration if duration > 0 else None
    steps = [int(x.arrays['mask'].sum()) for x in good]
    hidden = [[None if np.isnan(z) else z for z in x.arrays['hidden'].tolist()] for x in good]
    return {
        'archive': str(path), 'bags': len(bags), 'deployments': len(good),
        'episodes': sum(len(x.arrays['mask']) for x in good), 'steps': sum(steps),
        'task': task and task_to_dict(task),
        'duration_s': duration, 'deployment_duration_s': duration / len(loaded) if loaded else 0,
        'topics': dict(sorted(topics.items())),
        'hidden': hidden if any(z is not None for zs in hidden for z in zs) else None,
        'salvaged': [str(x.path) for x in loaded if x.salvaged],
        'problems': [str(p) for x in loaded for p in x.problems],
    }


def format_inspection(info: dict) -> str:
    """The text form of `inspect_archive`."""
    task = info['task']
    kind = task and (task.get('dynamics') or f'{task.get("robot")}, z scales {task.get("hidden")}')
    lines = [f'archive   {info["archive"]}',
             f'task      {task["name"]} ({kind}, H={task["horizon"]}, '
             f'M={task["episodes_per_deployment"]})' if task else 'task      unknown',
             f'bags      {info["bags"]} ({info["deployments"]} readable deployments)',
             f'episodes  {info["episodes"]} ({info["steps"]} steps)',
             f'duration  {info["duration_s"]:.3f} s (mean {info["deployment_duration_s"]:.3f} s '
             'per deployment)', '']
    rows = [('topic', 'type', 'count', 'rate Hz')] + [
        (topic, entry['type'] or '?', str(entry['count']),
         '-' if entry['rate_hz'] is None else f'{entry["rate_hz"]:.1f}')
        for topic, entry in info['topics'].items()]
    widths = [max(len(row[i]) for row in rows) for i in range(4)]
    lines += ['  '.join([row[0].ljust(widths[0]), row[1].ljust(widths[1]),
                         row[2].rjust(widths[2]), row[3].rjust(widths[3])]) for row in rows]
    if info['hidden'] is not None:
        lines += ['', 'z per episode (recorded in simulation):']
        lines += [f'  {i:5d}: ' + ' '.join('-' if z is None else f'{z:.3g}' for z in zs)
                  for i, zs in enumerate(info['hidden'][:10])]
        if len(info['hidden']) > 10:
            lines.append(f'  ... {len(info["hidden"]) - 10} more deployments')
    if info['salvaged']:
        lines += ['', 'salvaged (read up to the cut):', *(f'  {b}' for b in info['salvaged'])]
    if info['problems']:
        lines += ['', f'{len(info["problems"])} problem(s):',
                  *(f'  {p}' for p in info['problems'])]
    return '\n'.join(lines)


__all__ = ['ArchiveData', 'BagError', 'BagProblem', 'find_bags', 'format_inspection', 'format_time',
           'inspect_archive', 'read_archive', 'task_difference', 'validate_archive',
           'write_deployments']
