"""Write one deployment's bag: rosbag2 metadata v9 and an MCAP file of zstd chunks with CRCs.

Shared by the logger node (bytes straight from `raw=True` subscriptions) and by the fast path
that writes generated deployment arrays. The MCAP records are written here rather than by
rosbags' writer for three reasons that the bag format promises (docs/bag-format.md):

- every chunk carries the CRC32 of its records, so a reader detects a flipped bit instead of
  decoding a wrong value (rosbags writes CRC 0);
- a chunk closes after `chunk_seconds` of wall time as well as after `chunk_bytes`, so a
  recorder killed with kill -9 loses at most about that much;
- a message costs one struct pack and two appends, which keeps the logger's CPU low.
"""
from __future__ import annotations

import json
import struct
import time
import zlib
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import yaml
import zstandard
from tqdm import tqdm

from cospa_core.deployments import Deployments
from cospa_core.tasks.interface import RobotEpisodes, RobotState, Task
from cospa_core.tasks.registry import task_to_dict
from cospa_ros.bag_format.cdr import (
    TYPESTORE,
    bulk_encode,
    command_template,
    event_message,
    float64_layout,
    joint_state_template,
    odometry_template,
    serialize,
)
from cospa_ros.contract import (
    COMMANDS_TOPIC,
    DEPLOYMENT_END,
    DEPLOYMENT_START,
    EPISODE_END,
    EPISODE_START,
    EPISODE_TOPIC,
    FORMAT_VERSION,
    JOINT_STATES_TOPIC,
    META_DEPLOYMENT_ID,
    META_FORMAT_VERSION,
    META_HIDDEN_RECORDED,
    META_JOINT_NAMES,
    META_TASK,
    ODOMETRY_TOPIC,
    POINT_MASS_STEP_NS,
    REWARD_TOPIC,
    REWARD_TYPE,
    EpisodeEvent,
    bag_name,
    recorded_topics,
)
from cospa_ros.observations import command_from_action, joint_state_arrays

MCAP_MAGIC = b'\x89MCAP0\r\n'
ROSBAG2_VERSION = 9
CHUNK_BYTES = 2**20      # close a chunk past 1 MiB of records ...
CHUNK_SECONDS = 0.5      # ... or once it has been open this long
ZSTD_LEVEL = 3

_RECORD = struct.Struct('<BQ')
_MESSAGE = struct.Struct('<BQHIQQ')            # record header + channel, sequence, times
_STR = struct.Struct('<I')
_U16, _U32, _U64 = struct.Struct('<H'), struct.Struct('<I'), struct.Struct('<Q')


def _string(text: str) -> bytes:
    data = text.encode()
    return _STR.pack(len(data)) + data


def _record(op: int, body: bytes) -> bytes:
    return _RECORD.pack(op, len(body)) + body


class DeploymentBagWriter:
    """A bag directory for one deployment, with a channel per topic; messages are CDR bytes.

    The bag is `path/metadata.yaml` plus `path/<name>.mcap`. metadata.yaml is written at
    `close`; until then the mcap holds every closed chunk, and `tick` (called by a recorder
    between messages) closes a chunk that has been open for `chunk_seconds`.
    """

    def __init__(self, path: Path | str,
                 topics: Mapping[str, str] = recorded_topics(odometry=False),
                 compress: bool = True, chunk_bytes: int = CHUNK_BYTES,
                 chunk_seconds: float = CHUNK_SECONDS) -> None:
        self.path = Path(path)
        if self.path.exists():
            raise FileExistsError(f'{self.path}: a bag is already there; choose a new directory')
        self.path.mkdir(parents=True)
        self.topics = dict(topics)
        self.counts = dict.fromkeys(self.topics, 0)
        self.closed = False
        self._metadata = {META_FORMAT_VERSION: FORMAT_VERSION}
        self._compressor = zstandard.ZstdCompressor(level=ZSTD_LEVEL) if compress else None
        self._chunk_bytes, self._chunk_ns = chunk_bytes, round(chunk_seconds * 1e9)
        self._file = (self.path / f'{self.path.name}.mcap').open('xb', buffering=0)
        self._channels = {topic: i + 1 for i, topic in enumerate(self.topics)}
        self._schemas = b''.join(self._schema(i, self.topics[t]) for t, i in self._channels.items())
        self._channel_records = b''.join(self._channel(i, t) for t, i in self._channels.items())
        self._offset = 0
        self._write_out(MCAP_MAGIC + _record(0x01, _string('ros2') + _string('cospa_ros')))
        self._chunk_indexes: list[bytes] = []
        self._first_ns, self._last_ns = 2**63 - 1, 0
        self._new_chunk()
        self._chunk.extend(self._schemas + self._channel_records)  # first chunk: definitions

    @staticmethod
    def _schema(i: int, msgtype: str) -> bytes:
        definition = TYPESTORE.generate_msgdef(msgtype, ros_version=2)[0].encode()
        return _record(0x03, _U16.pack(i) + _string(msgtype) + _string('ros2msg') +
                       _STR.pack(len(definition)) + definition)

    @staticmethod
    def _channel(i: int, topic: str) -> bytes:
        metadata = _string('offered_qos_profiles') + _string('')
        return _record(0x04, _U16.pack(i) + _U16.pack(i) + _string(topic) + _string('cdr') +
                       _STR.pack(len(metadata)) + metadata)

    def _write_out(self, data: bytes) -> None:
        self._file.write(data)
        self._offset += len(data)

    def _new_chunk(self) -> None:
        self._chunk = bytearray()
        self._index: dict[int, list[int]] = {}   # channel -> [time, offset, time, offset, ...]
        self._chunk_first_ns, self._chunk_last_ns = 2**63 - 1, 0
        self._chunk_opened = 0  # monotonic time of the chunk's first message

    def write(self, topic: str, time_ns: int, data: bytes, published_ns: int | None = None
              ) -> None:
        """Write one CDR-serialized message received (or stamped) at `time_ns` and published
        at `published_ns` (its DDS source timestamp; default `time_ns`), as rosbag2 writes
        a message's receive and send times."""
        channel = self._channels[topic]
        chunk = self._chunk
        if not self._index:
            self._chunk_opened = time.monotonic_ns()
        self._index.setdefault(channel, []).extend((time_ns, len(chunk)))
        chunk += _MESSAGE.pack(0x05, 22 + len(data), channel, 0, time_ns,
                               time_ns if published_ns is None else published_ns)
        chunk += data
        self._chunk_first_ns = min(self._chunk_first_ns, time_ns)
        self._chunk_last_ns = max(self._chunk_last_ns, time_ns)
        self.counts[topic] += 1
        if len(chunk) > self._chunk_bytes:
            self._close_chunk()

    def tick(self) -> None:
        """Close the open chunk when it holds messages and has been open `chunk_seconds`."""
        if self._index and time.monotonic_ns() - self._chunk_opened >= self._chunk_ns:
            self._close_chunk()

    def _close_chunk(self) -> None:
        if not self._index:
            return
        records = bytes(self._chunk)
        compressed = self._compressor.compress(records) if self._compressor else records
        compression = 'zstd' if self._compressor else ''
        start, end = self._chunk_first_ns, self._chunk_last_ns
        chunk = _record(0x06, struct.pack('<QQQI', start, end, len(records), zlib.crc32(records))
                        + _string(compression) + _U64.pack(len(compressed)) + compressed)
        chunk_offset = self._offset
        indexes, offsets = [], []
        position = chunk_offset + len(chunk)
        for channel, pairs in sorted(self._index.items()):
            entries = struct.pack(f'<{len(pairs)}Q', *pairs)
            index = _record(0x07, _U16.pack(channel) + _STR.pack(len(entries)) + entries)
            offsets.append(_U16.pack(channel) + _U64.pack(position))
            position += len(index)
            indexes.append(index)
        index_bytes = b''.join(indexes)
        self._write_out(chunk + index_bytes)  # one write: the chunk reaches the OS whole
        offset_map = b''.join(offsets)
        self._chunk_indexes.append(_record(0x08, struct.pack('<QQQQ', start, end, chunk_offset,
                                                             len(chunk))
                                           + _STR.pack(len(offset_map)) + offset_map
                                           + _U64.pack(len(index_bytes)) + _string(compression)
                                           + _U64.pack(len(compressed))
                                           + _U64.pack(len(records))))
        self._first_ns, self._last_ns = min(self._first_ns, start), max(self._last_ns, end)
        self._new_chunk()

    def set_metadata(self, key: str, value: str) -> None:
        """Set one entry of the bag's custom metadata (rosbag2 custom_data, string values)."""
        if not isinstance(value, str):
            raise TypeError(f'custom metadata {key!r} must be a str, not {value!r}')
        self._metadata[key] = value

    def close(self) -> None:
        """Write the last chunk, the MCAP summary and footer, then metadata.yaml; idempotent."""
        if self.closed:
            return
        self.closed = True
        self._close_chunk()
        self._write_out(_record(0x0F, _U32.pack(0)))
        summary_start = self._offset
        groups = [(0x03, self._schemas), (0x04, self._channel_records),
                  (0x08, b''.join(self._chunk_indexes))]
        total = sum(self.counts.values())
        counts = b''.join(_U16.pack(self._channels[t]) + _U64.pack(n)
                          for t, n in self.counts.items())
        statistics = _record(0x0B, struct.pack('<QHIIII', total, len(self.topics),
                                               len(self.topics), 0, 0, len(self._chunk_indexes))
                             + struct.pack('<QQ', *self._times()) + _STR.pack(len(counts))
                             + counts)
        groups.append((0x0B, statistics))
        summary, offsets = b'', b''
        for op, data in groups:
            if data:
                offsets += _record(0x0E, struct.pack('<BQQ', op, summary_start + len(summary),
                                                     len(data)))
                summary += data
        offset_start = summary_start + len(summary)
        footer = _record(0x02, struct.pack('<QQI', summary_start, offset_start, 0))
        self._write_out(summary + offsets + footer + MCAP_MAGIC)
        self._file.close()
        self._write_metadata()

    def _times(self) -> tuple[int, int]:
        return (self._first_ns, self._last_ns) if self._chunk_indexes else (0, 0)

    def _write_metadata(self) -> None:
        start, end = self._times()
        mcap = f'{self.path.name}.mcap'
        total = sum(self.counts.values())
        info = {
            'version': ROSBAG2_VERSION, 'storage_identifier': 'mcap', 'ros_distro': 'jazzy',
            'relative_file_paths': [mcap],
            'duration': {'nanoseconds': end - start},
            'starting_time': {'nanoseconds_since_epoch': start},
            'message_count': total,
            'topics_with_message_count': [
                {'message_count': self.counts[topic], 'topic_metadata': {
                    'name': topic, 'type': msgtype, 'serialization_format': 'cdr',
                    'offered_qos_profiles': [],
                    'type_description_hash': TYPESTORE.hash_rihs01(msgtype)}}
                for topic, msgtype in self.topics.items()],
            'compression_format': '', 'compression_mode': '',
            'files': [{'path': mcap, 'starting_time': {'nanoseconds_since_epoch': start},
                       'duration': {'nanoseconds': end - start}, 'message_count': total}],
            'custom_data': dict(sorted(self._metadata.items())),
        }
        text = yaml.safe_dump({'rosbag2_bagfile_information': info}, sort_keys=False)
        (self.path / 'metadata.yaml').write_text(text)

    def __enter__(self) -> DeploymentBagWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# -- deployment arrays as bags ------------------------------------------------------------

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
                      dt: float = POINT_MASS_STEP_NS / 1e9, start_ns: int = 0, first_id: int = 0,
                      progress: bool = True) -> list[Path]:
    """Write each deployment to its own bag, out_dir/deployment_{id:05d}; returns their paths.

    For a task whose observation is its joint positions (the point masses): the arrays
    determine the messages. Times are sim time from `start_ns` in steps of `dt`. The true z
    of each episode is recorded when it is known (not NaN).
    """
    d = Deployments(*(np.asarray(x) for x in deployments))
    _check_writable(d, task)
    joint_state_arrays(d.obs[:0, 0, 0], task)  # refuses a task whose observations are not
    paths = []
    for i in tqdm(range(len(d.reward)), 'writing bags', unit='bag', disable=not progress):
        one = d.select(i)
        steps = one.mask.sum(-1)
        valid = one.mask.astype(bool)
        position = np.concatenate([np.concatenate([one.obs[j, :max(s, 1)],
                                                   one.next_obs[j, s - 1:s]])
                                   for j, s in enumerate(steps)]).astype(np.float64)
        empty = np.zeros((len(position), 0))
        paths.append(_write_deployment(
            out_dir, first_id + i, task, RobotState(position, empty, empty), steps,
            command_from_action(one.action[valid], task), one.reward[valid], one.hidden,
            dt, start_ns))
    return paths


def write_robot_deployments(episodes: RobotEpisodes, task: Task, out_dir: Path,
                            start_ns: int = 0, first_id: int = 0,
                            progress: bool = True) -> list[Path]:
    """Write episodes played in process (cospa_core.sim.rollout), M per deployment in
    order, as the simulator node and the logger would record them: JointState with
    velocities, /odom, /commands and /reward each control step, in sim time."""
    m = task.episodes_per_deployment
    if len(episodes.hidden) % m:
        raise ValueError(f'{len(episodes.hidden)} episodes do not make deployments of {m}')
    h = episodes.commands.shape[1]
    paths = []
    for i in tqdm(range(len(episodes.hidden) // m), 'writing bags', unit='bag',
                  disable=not progress):
        one = episodes.select(slice(i * m, (i + 1) * m))
        paths.append(_write_deployment(
            out_dir, first_id + i, task,
            RobotState(*(x.reshape(m * (h + 1), -1) for x in one.states)), np.full(m, h),
            one.commands.reshape(m * h, -1), one.rewards.reshape(-1), one.hidden,
            task.control_dt, start_ns))
    return paths


def _write_deployment(out_dir: Path, deployment: int, task: Task, states: RobotState,
                      steps: np.ndarray, commands: np.ndarray, rewards: np.ndarray,
                      hidden: np.ndarray, dt: float, start_ns: int) -> Path:
    """One deployment's bag: the states of its episodes one after another (steps + 1 each),
    the commands and rewards of their steps; the state s_k of an episode at T + k dt, its
    command with it, its reward with s_{k+1}."""
    dt_ns = round(dt * 1e9)
    if dt_ns <= 0:
        raise ValueError(f'dt must be positive, got {dt}')
    path = Path(out_dir) / bag_name(deployment)
    path.parent.mkdir(parents=True, exist_ok=True)
    episode_start = start_ns + dt_ns * (1 + np.concatenate([[0], np.cumsum(steps + 1)[:-1]]))
    stamps = np.concatenate([t + dt_ns * np.arange(s + 1)
                             for t, s in zip(episode_start, steps, strict=True)])
    sec, nanosec = np.divmod(stamps, 10**9)
    joint_states = joint_state_template(task.joint_names, velocity=task.needs_velocity)
    values = {'velocity': states.velocity} if task.needs_velocity else {}
    state_msgs = bulk_encode(*joint_states, sec=sec, nanosec=nanosec,
                             position=states.position, **values)
    odometry_msgs = (bulk_encode(*odometry_template(), sec=sec, nanosec=nanosec,
                                 pose=states.odometry[:, :7], twist=states.odometry[:, 7:])
                     if task.needs_odometry else None)
    command_msgs = bulk_encode(*command_template(task.act_dim), data=commands)
    reward_raw = serialize(TYPESTORE.types[REWARD_TYPE](0.0), REWARD_TYPE)
    reward_msgs = bulk_encode(reward_raw, float64_layout(reward_raw),
                              data=np.asarray(rewards, np.float64))
    hidden = np.asarray(hidden, np.float32)
    recorded = bool(np.isfinite(hidden).any())

    with DeploymentBagWriter(path, recorded_topics(odometry=task.needs_odometry)) as bag:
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
                if odometry_msgs is not None:
                    bag.write(ODOMETRY_TOPIC, t, odometry_msgs[state + k])
                bag.write(JOINT_STATES_TOPIC, t, state_msgs[state + k])
                if k < s:
                    bag.write(COMMANDS_TOPIC, t, command_msgs[action + k])
            state, action = state + s + 1, action + s
            bag.write(EPISODE_TOPIC, t0 + s * dt_ns, event_message(EpisodeEvent(
                EPISODE_END, deployment, j, (('steps', s),))))
        end_ns = int(episode_start[-1] + (steps[-1] + 1) * dt_ns) if len(steps) else start_ns + 1
        bag.write(EPISODE_TOPIC, end_ns, event_message(EpisodeEvent(
            DEPLOYMENT_END, deployment, fields=(('episodes', len(steps)),))))
    return path
