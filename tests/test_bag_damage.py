"""Issue 10's classes of damage, one test each: never a traceback, never silently wrong."""
from __future__ import annotations

import json
import shutil
import struct
import zlib

import lz4.frame
import numpy as np
import pytest
import yaml
import zstandard
from helpers import make_archive, masked_equal, read_bag, rewrite_bag, small_task
from rosbags.rosbag2 import StoragePlugin, Writer

from cospa_core.tasks.registry import TASKS, task_to_dict
from cospa_ros.bag_format import (
    BagError,
    format_inspection,
    inspect_archive,
    read_archive,
    validate_archive,
)
from cospa_ros.bag_format.cdr import TYPESTORE, event_message
from cospa_ros.bag_format.writer import DeploymentBagWriter
from cospa_ros.cli import bags as bags_cli
from cospa_ros.contract import (
    COMMANDS_TOPIC,
    EPISODE_TOPIC,
    EPISODE_TYPE,
    JOINT_STATE_TYPE,
    JOINT_STATES_TOPIC,
    REWARD_TOPIC,
    EpisodeEvent,
)

TASK = small_task(TASKS['goal2d'])
BAG = 'deployment_00001'

pytestmark = pytest.mark.usefixtures('private_cache')


def _copy(good, tmp_path):
    archive = tmp_path / 'archive'
    shutil.copytree(good[0], archive)
    return archive, archive / BAG


def _records(data: bytes) -> list[tuple[int, int, int]]:
    """(opcode, start, end) of the top-level MCAP records."""
    pos, out = 8, []
    while pos + 9 <= len(data) - 8:
        (length,) = struct.unpack_from('<Q', data, pos + 1)
        out.append((data[pos], pos, pos + 9 + length))
        pos += 9 + length
    return out


def _rebuild_chunk(data: bytes, compression: bytes, compress) -> bytes:
    """The file with its first chunk recompressed by `compress` under the name `compression`."""
    op, a, b = next(r for r in _records(data) if r[0] == 0x06)
    start, end, size, crc = struct.unpack_from('<QQQI', data, a + 9)
    (n,) = struct.unpack_from('<I', data, a + 9 + 28)
    at = a + 9 + 28 + 4 + n
    (m,) = struct.unpack_from('<Q', data, at)
    records = zstandard.ZstdDecompressor().decompress(data[at + 8:at + 8 + m],
                                                      max_output_size=size)
    payload = compress(records)
    body = (struct.pack('<QQQI', start, end, size, zlib.crc32(records))
            + struct.pack('<I', len(compression)) + compression
            + struct.pack('<Q', len(payload)) + payload)
    return data[:a] + bytes([0x06]) + struct.pack('<Q', len(body)) + body + data[b:]


def _top_level(data: bytes, record: bytes) -> bytes:
    """The file with `record` inserted before its DataEnd record."""
    op, a, _ = next(r for r in _records(data) if r[0] == 0x0F)
    return data[:a] + record + data[a:]


def _mcap_record(op: int, body: bytes) -> bytes:
    return bytes([op]) + struct.pack('<Q', len(body)) + body


def _flip_in_chunk(data):
    op, a, b = next(r for r in _records(data) if r[0] == 0x06)
    i = (a + b) // 2
    return data[:i] + bytes([data[i] ^ 0x10]) + data[i + 1:]


# Each damage, and what salvage makes of it: the whole deployment where the damage lies after
# the last message (or in a record no message needs), nothing where it is in the first chunk.
CHUNK_DAMAGE = {
    'flipped byte in a zstd chunk': (_flip_in_chunk, 'refused'),
    'broken lz4 frame': (lambda d: (lambda x: x[:-40] + bytes(40))(
        _rebuild_chunk(d, b'lz4', lz4.frame.compress)), 'whole'),
    'compression name not UTF-8': (lambda d: _rebuild_chunk(d, b'\xff\xfe\xfd\xfc',
                                                           lambda r: r), 'refused'),
    'top-level message on an unknown channel': (lambda d: _top_level(d, _mcap_record(
        0x05, struct.pack('<HIQQ', 99, 0, 5, 5) + b'\0\1\0\0')), 'whole'),
    'top-level channel with invalid UTF-8': (lambda d: _top_level(d, _mcap_record(
        0x04, struct.pack('<HHI', 9, 1, 2) + b'\xff\xfe' + struct.pack('<I', 0)
        + struct.pack('<I', 0))), 'whole'),
}


@pytest.mark.parametrize('name', sorted(CHUNK_DAMAGE))
def test_damaged_storage_is_a_problem_of_its_bag(good, tmp_path, name, capsys):
    archive, bag = _copy(good, tmp_path)
    mcap = bag / f'{BAG}.mcap'
    damage, salvaged = CHUNK_DAMAGE[name]
    mcap.write_bytes(damage(mcap.read_bytes()))
    with pytest.raises(BagError, match='corrupt') as info:
        read_archive(archive, cache=False, progress=False)
    assert [p.bag for p in info.value.problems] == [bag]
    assert f'{BAG}.mcap' in str(info.value)
    # The hint offers salvage only where it would keep something.
    assert ('--salvage' if salvaged == 'whole' else 'salvage would keep nothing') in \
        info.value.problems[0].hint
    data = read_archive(archive, skip_bad=True, cache=False, progress=False)
    assert data.deployment_ids == [0, 2]
    assert validate_archive(archive) == info.value.problems
    assert inspect_archive(archive)['deployments'] == 2
    if salvaged == 'whole':  # salvage keeps what precedes the damage, and says so
        data = read_archive(archive, salvage=True, cache=False, progress=False)
        assert bag in data.salvaged and data.deployment_ids == [0, 1, 2]
        assert masked_equal(data.deployments, good[1])
    else:
        with pytest.raises(BagError, match='no complete messages to salvage') as refused:
            read_archive(archive, salvage=True, cache=False, progress=False)
        assert {p.bag for p in refused.value.problems} == {bag}
    assert bags_cli.main(['validate', str(archive)]) == 2
    assert str(bag) in capsys.readouterr().err


def test_lz4_chunks_read_as_zstd_chunks(good, tmp_path):
    archive, bag = _copy(good, tmp_path)
    mcap = bag / f'{BAG}.mcap'
    mcap.write_bytes(_rebuild_chunk(mcap.read_bytes(), b'lz4', lz4.frame.compress))
    assert masked_equal(read_archive(archive, cache=False, progress=False).deployments, good[1])


def _edit_metadata(bag, change):
    path = bag / 'metadata.yaml'
    info = yaml.safe_load(path.read_text())
    change(info['rosbag2_bagfile_information'])
    path.write_text(yaml.safe_dump(info))


@pytest.mark.parametrize('paths', [[''], ['sub'], ['.']])
def test_file_paths_that_are_not_files(good, tmp_path, paths):
    archive, bag = _copy(good, tmp_path)
    (bag / 'sub').mkdir()
    _edit_metadata(bag, lambda info: info.update(relative_file_paths=paths))
    with pytest.raises(BagError, match='are not files of this bag directory'):
        read_archive(archive, cache=False, progress=False)


def test_too_few_deployments_to_split(good, tmp_path):
    archive, bag = _copy(good, tmp_path)
    shutil.rmtree(archive / 'deployment_00002')
    (bag / 'metadata.yaml').unlink()
    with pytest.raises(BagError, match=r'1 readable deployment\(s\) \(1 bad bag\(s\) skipped: '
                       r'deployment_00001\); a train fraction of 0.8 needs at least 3'):
        read_archive(archive, skip_bad=True, cache=False, progress=False, train_fraction=0.8)
    assert len(read_archive(good[0], cache=False, progress=False, train_fraction=0.8).bags) == 3


def _states(change):
    def edit(messages, types, metadata):
        for i, (topic, t, raw) in enumerate(messages):
            if topic == JOINT_STATES_TOPIC:
                msg = TYPESTORE.deserialize_cdr(raw, JOINT_STATE_TYPE)
                change(msg)
                messages[i] = (topic, t, bytes(TYPESTORE.serialize_cdr(msg, JOINT_STATE_TYPE)))
    return edit


def _value(topic, msgtype, field, value, at=3):
    def edit(messages, types, metadata):
        hits = [i for i, m in enumerate(messages) if m[0] == topic]
        t, raw = messages[hits[at]][1:]
        msg = TYPESTORE.deserialize_cdr(raw, msgtype)
        old = getattr(msg, field)
        setattr(msg, field, np.full_like(old, value) if isinstance(old, np.ndarray) else value)
        messages[hits[at]] = (topic, t, bytes(TYPESTORE.serialize_cdr(msg, msgtype)))
    return edit


@pytest.mark.parametrize('topic, msgtype, field', [
    (JOINT_STATES_TOPIC, JOINT_STATE_TYPE, 'position'),
    (COMMANDS_TOPIC, 'std_msgs/msg/Float64MultiArray', 'data'),
    (REWARD_TOPIC, 'std_msgs/msg/Float64', 'data')])
@pytest.mark.parametrize('bulk', [True, False])
def test_finite_float64_beyond_float32_is_refused(good, tmp_path, topic, msgtype, field, bulk):
    archive, bag = _copy(good, tmp_path)
    shutil.rmtree(bag)
    rewrite_bag(good[0] / BAG, bag, _value(topic, msgtype, field, 1e39))
    with pytest.raises(BagError, match='beyond-float32') as info:
        read_archive(archive, cache=False, progress=False, bulk=bulk)
    assert info.value.problems[0].topic == topic and '1e+39' in str(info.value)


def _split_without_metadata(good, tmp_path, files: int):
    """Bag 1 recorded as `files` .mcap files (rosbag2 splitting), with no metadata.yaml."""
    archive, bag = _copy(good, tmp_path)
    messages, types, metadata = read_bag(bag)
    shutil.rmtree(bag)
    bag.mkdir()
    cuts = np.linspace(0, len(messages), files + 1).astype(int)
    for k in range(files):
        part = tmp_path / f'part{k}'
        with DeploymentBagWriter(part, types) as writer:
            for topic, t, raw in messages[cuts[k]:cuts[k + 1]]:
                writer.write(topic, t, raw)
        (part / f'part{k}.mcap').rename(bag / f'{BAG}_{k}.mcap')
    return archive, bag


def test_salvage_reads_every_file_of_a_split_bag(good, tmp_path):
    archive, bag = _split_without_metadata(good, tmp_path, files=11)  # _10 sorts after _9
    data = read_archive(archive, salvage=True, cache=False, progress=False)
    assert list(data.salvaged) == [bag]
    assert masked_equal(data.deployments, good[1])


@pytest.mark.parametrize('change, text', [
    (lambda info: info.update(version=99), 'version 99'),
    (lambda info: info.update(version=10), 'version 10'),
    (lambda info: info.update(version='9'), "version '9'"),
    (lambda info: info['topics_with_message_count'][0].update(message_count=3),
     'says 3 messages'),
    (lambda info: info['topics_with_message_count'][2]['topic_metadata'].update(
        type='std_msgs/msg/Float32'), 'messages of std_msgs/msg/Float32'),
    (lambda info: info['topics_with_message_count'].pop(1), 'missing from metadata.yaml'),
    (lambda info: info.update(message_count=7), 'says 7 messages'),
])
def test_metadata_is_checked_against_the_storage(good, tmp_path, change, text):
    archive, bag = _copy(good, tmp_path)
    _edit_metadata(bag, change)
    with pytest.raises(BagError, match=text) as info:
        read_archive(archive, cache=False, progress=False)
    assert {p.bag for p in info.value.problems} == {bag}


@pytest.mark.parametrize('field, n', [('velocity', 1), ('effort', 1), ('effort', 3)])
@pytest.mark.parametrize('bulk', [True, False])
def test_joint_state_lengths_in_every_message(good, tmp_path, field, n, bulk):
    archive, bag = _copy(good, tmp_path)
    shutil.rmtree(bag)
    rewrite_bag(good[0] / BAG, bag, _states(lambda msg: setattr(msg, field, np.ones(n))))
    with pytest.raises(BagError, match='for 2 names') as info:
        read_archive(archive, cache=False, progress=False, bulk=bulk)
    assert info.value.problems[0].topic == JOINT_STATES_TOPIC


def _relabel(**changes):
    """An edit that changes fields of every episode event and of the custom metadata."""
    def edit(messages, types, metadata):
        for key, value in changes.items():
            if key == 'task':
                metadata['cospa.task'] = json.dumps(value, sort_keys=True)
            if key == 'deployment':
                metadata['cospa.deployment_id'] = str(value)
        for i, (topic, t, raw) in enumerate(messages):
            body = json.loads(TYPESTORE.deserialize_cdr(raw, EPISODE_TYPE).data) \
                if topic == EPISODE_TOPIC else None
            if body is not None:
                body.update({k: v for k, v in changes.items() if k in body})
                messages[i] = (topic, t, event_message(EpisodeEvent.from_json(json.dumps(body))))
    return edit


def test_more_episodes_than_m(good, tmp_path):
    make_archive(tmp_path / 'a', small_task(TASKS['goal2d'], episodes=4), n=1)
    rewrite_bag(tmp_path / 'a' / 'deployment_00000', tmp_path / 'b' / 'deployment_00000',
                _relabel(task=task_to_dict(TASK)))
    with pytest.raises(BagError, match=r"4 episodes; task 'goal2d' has 3 per deployment"):
        read_archive(tmp_path / 'b', cache=False, progress=False)
    with pytest.raises(BagError, match='differ in episodes_per_deployment 4 vs 3'):
        read_archive(tmp_path / 'a', task=TASK, cache=False, progress=False)


def test_the_same_deployment_twice(good, tmp_path):
    archive, bag = _copy(good, tmp_path)
    shutil.copytree(bag, archive / 'deployment_00009')           # a copy under another name
    with pytest.raises(BagError) as info:
        read_archive(archive, cache=False, progress=False)
    assert {p.bag.name for p in info.value.problems} == {BAG, 'deployment_00009'}
    assert 'deployment id 1 is in 2 bags' in str(info.value)
    data = read_archive(archive, skip_bad=True, cache=False, progress=False)
    assert data.deployment_ids == [0, 2]                         # neither copy is trusted

    other = tmp_path / 'relabelled'                              # the same data, another id
    shutil.copytree(good[0], other)

    rewrite_bag(good[0] / BAG, other / 'deployment_00007', _relabel(deployment=7))
    problems = validate_archive(other)
    assert any('same states, commands and rewards as deployment_00001' in p.message
               for p in problems if p.bag.name == 'deployment_00007')


def test_the_majority_task_decides_the_odd_one_out(good, tmp_path):
    archive = tmp_path / 'mixed'
    shutil.copytree(good[0], archive)
    other = small_task(TASKS['goal2d'], horizon=8)
    make_archive(tmp_path / 'other', other, n=1, seed=5)
    shutil.copytree(tmp_path / 'other' / 'deployment_00000', archive / 'deployment_0000')
    with pytest.raises(BagError) as info:
        read_archive(archive, cache=False, progress=False)
    assert [p.bag.name for p in info.value.problems] == ['deployment_0000']  # sorts first
    assert "differs from the task 'goal2d' of 3 of the 4 bags" in str(info.value)
    assert 'horizon 8 vs 5' in str(info.value)


def test_one_topic_on_two_channels_reads_all_its_messages(good, tmp_path):
    from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability
    from rosbags.interfaces import QosTime as T
    from rosbags.rosbag2 import CompressionFormat, CompressionMode
    other_qos = Qos(QosHistory.KEEP_LAST, 5, QosReliability.BEST_EFFORT, QosDurability.VOLATILE,
                    T(0, 0), T(0, 0), QosLiveliness.AUTOMATIC, T(0, 0), False)
    archive, bag = _copy(good, tmp_path)
    messages, types, metadata = read_bag(bag)
    shutil.rmtree(bag)
    writer = Writer(bag, version=9, storage_plugin=StoragePlugin.MCAP)
    writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
    with writer:
        connections = {t: writer.add_connection(t, m, typestore=TYPESTORE)
                       for t, m in types.items()}
        second = writer.add_connection(REWARD_TOPIC, types[REWARD_TOPIC], typestore=TYPESTORE,
                                       offered_qos_profiles=[other_qos])
        for key, value in metadata.items():
            writer.set_custom_data(key, value)
        for k, (topic, t, raw) in enumerate(messages):
            use = second if topic == REWARD_TOPIC and k % 2 else connections[topic]
            writer.write(use, t, raw)
    assert masked_equal(read_archive(archive, cache=False, progress=False).deployments, good[1])


def test_undecodable_message_names_topic_time_and_file(good, tmp_path):
    archive, bag = _copy(good, tmp_path)
    shutil.rmtree(bag)

    def cut_one_state(messages, types, metadata):
        i = [i for i, m in enumerate(messages) if m[0] == JOINT_STATES_TOPIC][4]
        messages[i] = (messages[i][0], messages[i][1], messages[i][2][:30])
    rewrite_bag(good[0] / BAG, bag, cut_one_state)
    times = [t for topic, t, _ in read_bag(bag)[0] if topic == JOINT_STATES_TOPIC]
    for bulk in (True, False):
        with pytest.raises(BagError, match='undecodable sensor_msgs/msg/JointState') as info:
            read_archive(archive, cache=False, progress=False, bulk=bulk)
        problem = info.value.problems[0]
        assert problem.topic == JOINT_STATES_TOPIC and problem.time_ns == times[4]
        assert f'in {BAG}.mcap' in problem.message


def test_hints_name_commands_that_have_the_flag(good, tmp_path, capsys):
    archive, bag = _copy(good, tmp_path)
    shutil.rmtree(bag)
    rewrite_bag(good[0] / BAG, bag, _value(REWARD_TOPIC, 'std_msgs/msg/Float64', 'data',
                                           float('nan')))
    assert bags_cli.main(['validate', str(archive)]) == 2
    err = capsys.readouterr().err
    assert '--skip-bad' in err and all('cospa train --skip-bad' in line
                                       for line in err.splitlines() if '--skip-bad' in line)


def test_inspect_columns_stay_apart_at_any_rate(good):
    info = inspect_archive(good[0])
    for entry in info['topics'].values():
        entry['rate_hz'], entry['count'] = 123456789012.5, 98765432109
    rows = format_inspection(info).splitlines()
    first = rows.index(next(r for r in rows if r.startswith('topic'))) + 1
    table = rows[first:first + 4]
    assert all(len(row.split()) == 4 for row in table), table
    assert json.dumps(info)  # still JSON for --json
