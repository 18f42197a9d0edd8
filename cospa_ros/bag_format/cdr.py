"""CDR layouts: where the values of a message sit, learned from one message.

Every message of a topic in one bag has the same CDR layout (same joint names, same lengths),
so the values sit at fixed byte offsets and numpy reads or writes them for all messages in one
go (`bulk_decode`, `bulk_encode`); a message that breaks the pattern sends the topic through
rosbags' per-message (de)serialization. CDR, not storage, is the bottleneck of bags in Python
(docs/bag-format.md, "Recording with logger_node").
"""
from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from rosbags.typesys import Stores, get_typestore
from rosbags.typesys.store import Typestore

from cospa_ros.contract import (
    COMMANDS_TYPE,
    EPISODE_TYPE,
    JOINT_STATE_TYPE,
    ODOMETRY_TYPE,
    EpisodeEvent,
)

TYPESTORE: Typestore = get_typestore(Stores.ROS2_JAZZY)
CDR_LE = b'\x00\x01\x00\x00'

@dataclass(frozen=True)
class Layout:
    """A message size, a numpy record dtype over its value fields, and which bytes vary."""

    size: int
    dtype: np.dtype
    variable: np.ndarray  # bool [size]: bytes that may differ between messages


class Cursor:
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

    def layout(self) -> Layout:
        if self.pos != len(self.raw):
            raise ValueError(f'layout ends at byte {self.pos} of {len(self.raw)}')
        variable = np.zeros(self.pos, bool)
        for _, _, offset, size in self.fields:
            variable[offset:offset + size] = True
        dtype = np.dtype({'names': [f[0] for f in self.fields],
                          'formats': [f[1] for f in self.fields],
                          'offsets': [f[2] for f in self.fields], 'itemsize': self.pos})
        return Layout(self.pos, dtype, variable)


def joint_state_layout(raw: bytes) -> tuple[tuple[str, ...], tuple[int, ...], Layout]:
    """(names, lengths of position, velocity and effort, layout) of a JointState."""
    c = Cursor(raw)
    c.scalar('sec', '<i4')
    c.scalar('nanosec', '<u4')
    c.string()  # frame_id
    names = tuple(c.string() for _ in range(c.count()))
    lengths = tuple(c.float64s(name) for name in ('position', 'velocity', 'effort'))
    return names, lengths, c.layout()


def odometry_layout(raw: bytes) -> Layout:
    """An Odometry: header, child_frame_id, pose (7 values, covariance), twist (6, covariance)."""
    c = Cursor(raw)
    c.scalar('sec', '<i4')
    c.scalar('nanosec', '<u4')
    c.string()  # frame_id
    c.string()  # child_frame_id
    c.fixed_float64s('pose', 7)
    c.fixed_float64s('pose_covariance', 36)
    c.fixed_float64s('twist', 6)
    c.fixed_float64s('twist_covariance', 36)
    return c.layout()


def header_layout(raw: bytes) -> Layout:
    """A std_msgs/Header: stamp and frame_id (a command stamp)."""
    c = Cursor(raw)
    c.scalar('sec', '<i4')
    c.scalar('nanosec', '<u4')
    c.string()  # frame_id
    return c.layout()


def multiarray_layout(raw: bytes) -> Layout:
    c = Cursor(raw)
    for _ in range(c.count()):  # layout.dim: label, size, stride
        c.string()
        c.uint32()
        c.uint32()
    c.uint32()  # layout.data_offset
    c.float64s('data')
    return c.layout()


def float64_layout(raw: bytes) -> Layout:
    c = Cursor(raw)
    c.scalar('data', '<f8')
    return c.layout()


def bulk_decode(raws: Sequence[bytes], layout: Layout) -> np.ndarray | None:
    """The value records [n] of messages that all share `layout`; None when one does not."""
    if set(map(len, raws)) != {layout.size}:
        return None
    joined = b''.join(raws)
    rows = np.frombuffer(joined, np.uint8).reshape(len(raws), layout.size)
    fixed = ~layout.variable
    if not (rows[:, fixed] == rows[0, fixed]).all():
        return None
    return np.frombuffer(joined, layout.dtype)


def bulk_records(raws: Sequence[bytes], layout_of: Callable[[bytes], Layout]
                 ) -> np.ndarray | None:
    """`bulk_decode` with the layout of the first message; None when that is not a message of
    this layout, or another message breaks it (the caller then decodes one by one)."""
    try:
        layout = layout_of(raws[0])
    except ValueError:
        return None
    return bulk_decode(raws, layout)


def bulk_encode(template: bytes, layout: Layout, **values: np.ndarray) -> list[bytes]:
    """Messages equal to `template` except for the given fields, one per row of the values."""
    n = len(next(iter(values.values())))
    records = np.tile(np.frombuffer(template, np.uint8), n).view(layout.dtype)
    for name, value in values.items():
        records[name] = value
    data, size = records.tobytes(), layout.size
    return [data[i * size:(i + 1) * size] for i in range(n)]


def serialize(msg: object, msgtype: str) -> bytes:
    return bytes(TYPESTORE.serialize_cdr(msg, msgtype))


def event_message(event: EpisodeEvent) -> bytes:
    """The CDR bytes of an episode event (a std_msgs/String of its JSON)."""
    return serialize(TYPESTORE.types[EPISODE_TYPE](event.to_json()), EPISODE_TYPE)


def event_from_cdr(data: bytes) -> EpisodeEvent:
    """The episode event in `event_message`'s bytes; ValueError for bytes that hold none."""
    try:
        text = TYPESTORE.deserialize_cdr(data, EPISODE_TYPE).data
    except Exception as error:  # noqa: BLE001 - rosbags raises many types on bad CDR
        raise ValueError(f'not a std_msgs/String ({error})') from None
    return EpisodeEvent.from_json(text)


def joint_state_template(names: Sequence[str], velocity: bool = False) -> tuple[bytes, Layout]:
    """A JointState of `names` with positions, and velocities where `velocity`."""
    types = TYPESTORE.types
    msg = types[JOINT_STATE_TYPE](
        types['std_msgs/msg/Header'](types['builtin_interfaces/msg/Time'](0, 0), ''),
        list(names), np.zeros(len(names)), np.zeros(len(names) if velocity else 0), np.zeros(0))
    raw = serialize(msg, JOINT_STATE_TYPE)
    return raw, joint_state_layout(raw)[2]


def odometry_template() -> tuple[bytes, Layout]:
    """An Odometry of the base in the odom frame, as the simulator node publishes it."""
    types = TYPESTORE.types
    header = types['std_msgs/msg/Header'](types['builtin_interfaces/msg/Time'](0, 0), 'odom')
    vector = types['geometry_msgs/msg/Vector3']
    msg = types[ODOMETRY_TYPE](
        header, 'base_link',
        types['geometry_msgs/msg/PoseWithCovariance'](
            types['geometry_msgs/msg/Pose'](types['geometry_msgs/msg/Point'](0.0, 0.0, 0.0),
                                            types['geometry_msgs/msg/Quaternion'](0.0, 0.0,
                                                                                  0.0, 1.0)),
            np.zeros(36)),
        types['geometry_msgs/msg/TwistWithCovariance'](
            types['geometry_msgs/msg/Twist'](vector(0.0, 0.0, 0.0), vector(0.0, 0.0, 0.0)),
            np.zeros(36)))
    raw = serialize(msg, ODOMETRY_TYPE)
    return raw, odometry_layout(raw)


def command_template(n: int) -> tuple[bytes, Layout]:
    types = TYPESTORE.types
    msg = types[COMMANDS_TYPE](types['std_msgs/msg/MultiArrayLayout']([], 0), np.zeros(n))
    raw = serialize(msg, COMMANDS_TYPE)
    return raw, multiarray_layout(raw)
