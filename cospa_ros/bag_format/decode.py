"""A bag's topics decoded into arrays: in bulk with numpy where the layout allows, else message
by message (the reference path, `bulk=False`).

The decoders check what they must to decode (one joint order, one value per joint name) and
report what is wrong to the bag's Problems (cospa_ros.bag_format.checks); one that cannot go
on returns None.
"""
from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from cospa_ros.bag_format.cdr import (
    TYPESTORE,
    bulk_decode,
    bulk_records,
    event_from_cdr,
    float64_layout,
    header_layout,
    joint_state_layout,
    multiarray_layout,
    odometry_layout,
)
from cospa_ros.bag_format.checks import Problems
from cospa_ros.bag_format.storage import RECORD_HINT, RawBag
from cospa_ros.contract import (
    COMMAND_STAMP_TYPE,
    COMMANDS_TYPE,
    EPISODE_TOPIC,
    JOINT_STATE_TYPE,
    JOINT_STATES_TOPIC,
    ODOMETRY_TYPE,
    REWARD_TYPE,
    TOPIC_TYPES,
    EpisodeEvent,
)
from cospa_ros.observations import odometry_values


def decode_events(problems: Problems, raw: RawBag) -> list[tuple[int, EpisodeEvent]]:
    """(receive time, event) of each episode event that decodes; a problem for each other."""
    events = []
    for t, data in zip(raw.times[EPISODE_TOPIC].tolist(), raw.raws[EPISODE_TOPIC],
                       strict=True):
        try:
            events.append((t, event_from_cdr(data)))
        except ValueError as error:
            problems.add(EPISODE_TOPIC, t, f'bad episode event: {error}',
                         'send the events of cospa_ros.contract as JSON')
    return events


def _joint_state_lengths_fit(problems: Problems, time_ns: int, names: Sequence[str],
                             lengths: Sequence[int]) -> bool:
    """A JointState's position has one value per name; velocity and effort one each or none."""
    n, (position, velocity, effort) = len(names), lengths
    if position != n or velocity not in (0, n) or effort not in (0, n):
        problems.add(JOINT_STATES_TOPIC, time_ns, f'{position} positions, {velocity} velocities '
                     f'and {effort} efforts for {n} names', 'the arrays of a JointState must '
                     'have one value per name (velocity and effort may be empty)')
        return False
    return True


def decode_states(problems: Problems, times: np.ndarray, raws: list[bytes], bulk: bool):
    """(names, stamps int64 ns, position [n, J], velocity [n, J or 0]) of the JointStates, or
    None when their names or array lengths do not fit together."""
    if bulk:
        try:
            names, lengths, layout = joint_state_layout(raws[0])
        except ValueError:
            layout = None
        records = bulk_decode(raws, layout) if layout else None
        if records is not None:
            if not _joint_state_lengths_fit(problems, int(times[0]), names, lengths):
                return None
            stamps = records['sec'].astype(np.int64) * 10**9 + records['nanosec']
            position, velocity = (records[name] if n else np.zeros((len(raws), 0))
                                  for name, n in zip(('position', 'velocity'), lengths[:2],
                                                     strict=True))
            return names, stamps, position, velocity
    msgs = [TYPESTORE.deserialize_cdr(r, JOINT_STATE_TYPE) for r in raws]
    names = tuple(msgs[0].name)
    for t, msg in zip(times.tolist(), msgs, strict=True):
        if tuple(msg.name) != names:
            return problems.add(JOINT_STATES_TOPIC, t, f'joint names change from {list(names)} '
                                f'to {list(msg.name)}', 'keep one fixed joint order for the '
                                'whole deployment')
        if not _joint_state_lengths_fit(problems, t, names, (len(msg.position), len(msg.velocity),
                                                             len(msg.effort))):
            return None
    stamps = np.array([m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for m in msgs])
    velocity = (np.stack([m.velocity for m in msgs]) if len({len(m.velocity) for m in msgs}) == 1
                else None)
    if velocity is None:  # some messages carry velocities and some none
        first = next(t for t, m in zip(times.tolist(), msgs, strict=True)
                     if len(m.velocity) != len(msgs[0].velocity))
        return problems.add(JOINT_STATES_TOPIC, first, 'some JointStates carry velocities and '
                            'some none', 'publish velocities in every state or in none')
    return names, stamps, np.stack([m.position for m in msgs]), velocity


def decode_odometry(raws: list[bytes], bulk: bool) -> tuple[np.ndarray, np.ndarray]:
    """(stamps int64 ns, values [n, 13] in observations.odometry_values' order)."""
    records = bulk_records(raws, odometry_layout) if bulk else None
    if records is not None:
        stamps = records['sec'].astype(np.int64) * 10**9 + records['nanosec']
        return stamps, np.concatenate([records['pose'], records['twist']], -1)
    msgs = [TYPESTORE.deserialize_cdr(r, ODOMETRY_TYPE) for r in raws]
    stamps = np.array([m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for m in msgs])
    return stamps, np.stack([odometry_values(m) for m in msgs])


def decode_commands(raws: list[bytes], bulk: bool) -> list[np.ndarray] | np.ndarray:
    """Command data [n, J], or a list of arrays when the lengths differ."""
    records = bulk_records(raws, multiarray_layout) if bulk else None
    if records is not None and 'data' in records.dtype.names:
        return records['data']
    data = [TYPESTORE.deserialize_cdr(r, COMMANDS_TYPE).data for r in raws]
    return np.stack(data) if len({len(x) for x in data}) == 1 else data


def decode_rewards(raws: list[bytes], bulk: bool) -> np.ndarray:
    records = bulk_records(raws, float64_layout) if bulk else None
    if records is not None:
        return records['data']
    return np.array([TYPESTORE.deserialize_cdr(r, REWARD_TYPE).data for r in raws], np.float64)


def decode_header_stamps(raws: list[bytes], bulk: bool) -> np.ndarray:
    """The stamps (int64 ns) of std_msgs/Header messages: the command stamps."""
    records = bulk_records(raws, header_layout) if bulk and raws else None
    if records is not None:
        return records['sec'].astype(np.int64) * 10**9 + records['nanosec']
    msgs = [TYPESTORE.deserialize_cdr(r, COMMAND_STAMP_TYPE) for r in raws]
    return np.array([m.stamp.sec * 10**9 + m.stamp.nanosec for m in msgs], np.int64)


def found_undecodable(problems: Problems, raw: RawBag) -> bool:
    """Report the first message of a contract topic that its type cannot deserialize; False
    when every message deserializes."""
    for topic, msgtype in TOPIC_TYPES.items():
        for i, (t, data) in enumerate(zip(raw.times.get(topic, np.zeros(0)).tolist(),
                                          raw.raws.get(topic, []), strict=True)):
            try:
                TYPESTORE.deserialize_cdr(data, msgtype)
            except Exception as error:  # noqa: BLE001 - rosbags raises many types on bad CDR
                problems.add(topic, t, f'undecodable {msgtype} message ({len(data)} bytes, in '
                             f'{raw.file_of(topic, i)}): {type(error).__name__}: {error}',
                             RECORD_HINT)
                return True
    return False
