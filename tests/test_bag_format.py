"""Deployment arrays -> bags -> arrays: bit-exact, readable by other tools, fast path == slow path.
"""
from __future__ import annotations

import json
import os
import shutil
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from helpers import make_archive, make_deployments, masked_equal, read_bag, rewrite_bag, small_task

from cospa_core.deployments import Deployments
from cospa_core.tasks.point_mass import POINT_MASS_TASKS
from cospa_core.tasks.registry import TASKS, task_from_dict
from cospa_ros import user_cache
from cospa_ros.bag_format import cache as bag_cache
from cospa_ros.bag_format import (
    format_inspection,
    inspect_archive,
    read_archive,
    write_deployments,
)
from cospa_ros.bag_format.archive import CACHE_VERSION
from cospa_ros.bag_format.cdr import TYPESTORE
from cospa_ros.bag_format.storage import read_storage
from cospa_ros.contract import (
    COMMANDS_TOPIC,
    EPISODE_END,
    EPISODE_TOPIC,
    EPISODE_TYPE,
    FORMAT_VERSION,
    JOINT_STATE_TYPE,
    JOINT_STATES_TOPIC,
    META_DEPLOYMENT_ID,
    META_HIDDEN_RECORDED,
    META_JOINT_NAMES,
    META_TASK,
    REWARD_TOPIC,
    EpisodeEvent,
    recorded_topics,
)
from cospa_ros.observations import (
    action_from_command,
    check_joint_names,
    command_from_action,
    joint_state_arrays,
    robot_state,
    task_joint_indices,
)
from cospa_ros.user_cache import cache_dir

pytestmark = pytest.mark.usefixtures('private_cache')


@pytest.mark.parametrize('name', sorted(POINT_MASS_TASKS))
def test_round_trip_is_bit_exact_for_every_task(tmp_path, name):
    task = small_task(TASKS[name])
    d = make_archive(tmp_path / 'archive', task, n=3)
    data = read_archive(tmp_path / 'archive', cache=False, progress=False)
    assert data.task == task and data.deployment_ids == [0, 1, 2] and not data.skipped
    out = data.deployments
    assert out.obs.dtype == np.float32 and out.mask.dtype == bool and not out.terminal.any()
    for a, b, field in zip(out, d, Deployments._fields, strict=True):
        assert a.dtype == b.dtype and np.array_equal(a, b), field


def test_padding_and_unrecorded_hidden(tmp_path):
    task = small_task(TASKS['goal2d'], horizon=6, episodes=4)
    d = make_deployments(task, 2)
    mask = d.mask.copy()
    mask[0, 1, 3:] = False                    # an early end
    mask[1, 2, :] = False                     # an episode of no steps
    hidden = d.hidden.copy()
    hidden[1] = np.nan                        # a real robot: z unknown
    d = d._replace(mask=mask, hidden=hidden)
    write_deployments(d, task, tmp_path / 'a', progress=False)
    out = read_archive(tmp_path / 'a', cache=False, progress=False).deployments
    assert masked_equal(out, d)
    assert np.isnan(out.hidden[1]).all() and (out.obs[~out.mask] == 0).all()


def test_fewer_episodes_than_m_are_padded(tmp_path):
    task = small_task(TASKS['goal1d'], episodes=3)
    make_archive(tmp_path / 'a', task, n=1)
    bag = tmp_path / 'a' / 'deployment_00000'
    read_archive(tmp_path / 'a', cache=False, progress=False)   # clean before the edit

    def drop_last_episode(messages, types, metadata):
        last_start = max(t for topic, t, _ in messages if topic == EPISODE_TOPIC and
                         b'episode_start' in _)
        messages[:] = [m for m in messages if m[1] < last_start]

    rewrite_bag(bag, tmp_path / 'b' / 'deployment_00000', drop_last_episode)
    out = read_archive(tmp_path / 'b', task=task, cache=False, progress=False).deployments
    assert out.mask.shape == (1, 3, 5) and out.mask[0, :2].all() and not out.mask[0, 2].any()
    assert np.isnan(out.hidden[0, 2])


def test_writer_emits_the_contract(tmp_path):
    task = small_task(TASKS['goal2d'])
    make_archive(tmp_path / 'a', task, n=1)
    messages, types, metadata = read_bag(tmp_path / 'a' / 'deployment_00000')
    assert types == recorded_topics(odometry=False)  # a point mass has no /odom
    assert json.loads(metadata[META_JOINT_NAMES]) == ['x', 'y']
    assert metadata[META_DEPLOYMENT_ID] == '0' and metadata[META_HIDDEN_RECORDED] == 'true'
    assert task_from_dict(json.loads(metadata[META_TASK])) == task
    counts = Counter(topic for topic, _, _ in messages)
    m, h = task.episodes_per_deployment, task.horizon
    assert counts == {JOINT_STATES_TOPIC: m * (h + 1), COMMANDS_TOPIC: m * h, REWARD_TOPIC: m * h,
                      EPISODE_TOPIC: 2 * m + 2}
    events = [EpisodeEvent.from_json(TYPESTORE.deserialize_cdr(raw, EPISODE_TYPE).data)
              for topic, _, raw in messages if topic == EPISODE_TOPIC]
    assert events[0].event == 'deployment_start' and events[0].get('joint_names') == ['x', 'y']
    assert events[1].event == 'episode_start' and events[1].get('hidden') is not None
    assert events[-1].event == 'deployment_end' and events[-1].get('episodes') == m
    states = [TYPESTORE.deserialize_cdr(raw, JOINT_STATE_TYPE)
              for topic, t, raw in messages if topic == JOINT_STATES_TOPIC]
    times = [t for topic, t, _ in messages if topic == JOINT_STATES_TOPIC]
    assert [s.header.stamp.sec * 10**9 + s.header.stamp.nanosec for s in states] == times


def test_fast_cdr_is_byte_identical_to_serialize_cdr(tmp_path):
    task = small_task(TASKS['goal2d'])
    make_archive(tmp_path / 'a', task, n=1)
    messages, types, _ = read_bag(tmp_path / 'a' / 'deployment_00000')
    for topic, _, raw in messages:
        msg = TYPESTORE.deserialize_cdr(raw, types[topic])
        assert bytes(TYPESTORE.serialize_cdr(msg, types[topic])) == raw, topic


def test_an_independent_mcap_reader_decodes_every_message(tmp_path):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    task = small_task(TASKS['wind2d'])
    d = make_archive(tmp_path / 'a', task, n=1)
    mcap_file = next((tmp_path / 'a' / 'deployment_00000').glob('*.mcap'))
    with mcap_file.open('rb') as stream:
        reader = make_reader(stream, decoder_factories=[DecoderFactory()])
        decoded = [(channel.topic, msg) for _, channel, _, msg in reader.iter_decoded_messages()]
    messages, _, _ = read_bag(mcap_file.parent)
    assert len(decoded) == len(messages)
    states = np.array([m.position for topic, m in decoded if topic == JOINT_STATES_TOPIC])
    assert np.array_equal(states[:task.horizon].astype(np.float32), d.obs[0, 0])
    rewards = np.array([m.data for topic, m in decoded if topic == REWARD_TOPIC], np.float32)
    assert np.array_equal(rewards, d.reward[0].reshape(-1))
    commands = [m.data for topic, m in decoded if topic == COMMANDS_TOPIC]
    assert np.array_equal(np.array(commands, np.float32), d.action[0].reshape(-1, 2))
    names = {tuple(m.name) for topic, m in decoded if topic == JOINT_STATES_TOPIC}
    assert names == {('x', 'y')}


def test_own_mcap_walker_matches_rosbags_reader(tmp_path):
    task = small_task(TASKS['goal1d'])
    make_archive(tmp_path / 'a', task, n=1)
    bag = tmp_path / 'a' / 'deployment_00000'
    raw = read_storage(bag, salvage=False)
    messages, rosbags_types, _ = read_bag(bag)
    assert raw.salvage_note is None and raw.types == rosbags_types
    for topic in raw.types:
        assert raw.times[topic].tolist() == [t for x, t, _ in messages if x == topic]
        assert [bytes(r) for r in raw.raws[topic]] == [r for x, _, r in messages if x == topic]


def test_bulk_decode_equals_per_message_decode(tmp_path):
    task = small_task(TASKS['goal2d'], horizon=20, episodes=4)
    make_archive(tmp_path / 'a', task, n=3)
    fast = read_archive(tmp_path / 'a', cache=False, progress=False, bulk=True).deployments
    slow = read_archive(tmp_path / 'a', cache=False, progress=False, bulk=False).deployments
    for a, b in zip(fast, slow, strict=True):
        assert a.dtype == b.dtype and np.array_equal(a, b, equal_nan=True)


def test_bulk_decode_falls_back_when_layouts_differ(tmp_path):
    """A frame_id that changes between messages changes the layout: decode one by one."""
    task = small_task(TASKS['goal1d'])
    d = make_archive(tmp_path / 'a', task, n=1)

    def vary_frame_ids(messages, types, metadata):
        for i, (topic, t, raw) in enumerate(messages):
            if topic == JOINT_STATES_TOPIC and i % 2:
                msg = TYPESTORE.deserialize_cdr(raw, JOINT_STATE_TYPE)
                msg.header.frame_id = 'base_link'
                messages[i] = (topic, t, bytes(TYPESTORE.serialize_cdr(msg, JOINT_STATE_TYPE)))

    rewrite_bag(tmp_path / 'a' / 'deployment_00000', tmp_path / 'b' / 'd0', vary_frame_ids)
    out = read_archive(tmp_path / 'b', cache=False, progress=False).deployments
    assert masked_equal(out, d)


def test_cache_hit_is_identical_and_a_changed_bag_invalidates_it(tmp_path):
    task = small_task(TASKS['goal1d'])
    make_archive(tmp_path / 'a', task, n=2)
    first = read_archive(tmp_path / 'a', progress=False)
    entries = sorted(cache_dir().glob('*.npz'))
    assert len(entries) == 1
    second = read_archive(tmp_path / 'a', progress=False)
    for a, b in zip(first.deployments, second.deployments, strict=True):
        assert a.dtype == b.dtype and np.array_equal(a, b, equal_nan=True)
    assert second.bags == first.bags and second.task == first.task

    entries[0].write_bytes(b'not an npz')                  # a broken entry is ignored
    assert masked_equal(read_archive(tmp_path / 'a', progress=False).deployments,
                        first.deployments)
    data = entries[0].read_bytes()                         # rewritten; now cut off mid-zip
    entries[0].write_bytes(data[:len(data) // 2])
    assert masked_equal(read_archive(tmp_path / 'a', progress=False).deployments,
                        first.deployments)

    bag = tmp_path / 'a' / 'deployment_00001'              # replace one bag with other data
    shutil.rmtree(bag)
    other = make_deployments(task, 1, seed=7)
    write_deployments(other, task, tmp_path / 'a', first_id=1, progress=False)
    third = read_archive(tmp_path / 'a', progress=False)
    assert np.array_equal(third.deployments.obs[1], other.obs[0])
    assert not np.array_equal(third.deployments.obs[1], first.deployments.obs[1])
    assert len(list(cache_dir().glob('*.npz'))) == 2


def test_observation_conversion_checks_names():
    task = TASKS['goal2d']
    names, position, velocity = joint_state_arrays(np.ones((3, 2), np.float32), task)
    states = robot_state(names, position, velocity, None, task)
    obs = task.observation(states, np.zeros((2, 2)))
    assert obs.dtype == np.float32 and obs.shape == (3, 2)
    # A driver's own order, and joints the task leaves out: the task's are picked by name.
    driver = np.concatenate([position[:, ::-1] * [1, 2], np.full((3, 1), np.nan)], 1)
    picked = robot_state(['y', 'x', 'gripper'], driver, None, None, task)
    np.testing.assert_array_equal(picked.position, position * [2, 1])
    # Found once per list of names (a driver sends the same with every state), and read-only:
    # no caller can change what the next one gets.
    index = task_joint_indices(['y', 'x', 'gripper'], task)
    assert index is task_joint_indices(('y', 'x', 'gripper'), task)
    assert index.tolist() == [1, 0] and not index.flags.writeable
    with pytest.raises(ValueError, match=r"lack the task's joints \['x'\].*each of \['x', 'y'\]"):
        robot_state(['y', 'a'], position, None, None, task)
    with pytest.raises(ValueError, match=r"repeat \['x'\]"):
        robot_state(['x', 'x', 'y'], driver, None, None, task)
    with pytest.raises(ValueError, match='wrong order'):       # the metadata's list is exact
        check_joint_names(['y', 'x'], task)
    with pytest.raises(ValueError, match='different joints'):
        check_joint_names(['a', 'b'], task)
    with pytest.raises(ValueError, match='expects 2'):
        action_from_command([0.1], task)
    assert command_from_action(np.zeros(2, np.float32), task).dtype == np.float64


def test_writer_refuses_what_the_format_cannot_hold(tmp_path):
    task = small_task(TASKS['goal1d'])
    d = make_deployments(task, 1)
    with pytest.raises(ValueError, match='next_obs'):
        write_deployments(d._replace(next_obs=d.next_obs + 1), task, tmp_path / 'a',
                          progress=False)
    with pytest.raises(ValueError, match='NaN'):
        write_deployments(d._replace(reward=d.reward * np.nan), task, tmp_path / 'b',
                          progress=False)
    with pytest.raises(ValueError, match='terminal'):
        write_deployments(d._replace(terminal=~d.terminal), task, tmp_path / 'c', progress=False)


def test_inspect_summarises(tmp_path):
    task = small_task(TASKS['goal2d'])
    make_archive(tmp_path / 'a', task, n=2)
    info = inspect_archive(tmp_path / 'a')
    assert info['deployments'] == 2 and info['episodes'] == 6 and info['steps'] == 30
    assert info['topics'][JOINT_STATES_TOPIC]['count'] == 2 * 3 * 6
    assert info['task']['name'] == 'goal2d' and len(info['hidden'][0]) == 3
    text = format_inspection(info)
    assert '/joint_states' in text and 'goal2d' in text and 'z per episode' in text


def test_cache_is_bounded_and_clears(tmp_path, monkeypatch, capsys):

    task = small_task(TASKS['goal1d'])
    for name in ('a', 'b'):
        make_archive(tmp_path / name, task, n=1)
        read_archive(tmp_path / name, progress=False)
    assert len(list(cache_dir().glob('*.npz'))) == 2
    read_archive(tmp_path / 'a', progress=False)           # a is now the most recently used
    size = sum(f.stat().st_size for f in cache_dir().iterdir())
    monkeypatch.setenv('COSPA_CACHE_MAX_BYTES', str(size + size // 4))  # room for two
    make_archive(tmp_path / 'c', task, n=1, seed=4)
    read_archive(tmp_path / 'c', progress=False)            # evicts b, the least recently used
    keys = {n: bag_cache.cache_key([CACHE_VERSION, FORMAT_VERSION, False, None],
                                   [tmp_path / n / 'deployment_00000']) for n in 'abc'}
    assert {p.stem for p in cache_dir().glob('*.npz')} == {keys['a'], keys['c']}
    monkeypatch.setenv('COSPA_CACHE_MAX_BYTES', '2G')      # a typo: warned, the default used
    make_archive(tmp_path / 'd', task, n=1, seed=5)
    read_archive(tmp_path / 'd', progress=False)
    assert "COSPA_CACHE_MAX_BYTES='2G' is not a number of bytes" in capsys.readouterr().err
    assert len(list(cache_dir().glob('*.npz'))) == 3
    from cospa_ros import cli
    assert cli.main(['cache', 'clear']) == 0
    assert 'removed 3 cached archive(s)' in capsys.readouterr().out
    assert not any(cache_dir().iterdir())


def test_cli_last_resort_is_one_line_and_a_log(monkeypatch, capsys):
    from cospa_ros import cli
    from cospa_ros.cli import bags as bags_cli

    def broken(args):
        raise ZeroDivisionError('a bug')
    monkeypatch.setattr(bags_cli, 'run_cache_clear', broken)
    assert cli.main(['cache', 'clear']) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and 'ZeroDivisionError: a bug' in err
    log = err.split('traceback is in ')[1].split(' ')[0]
    assert 'Traceback' in Path(log).read_text() and 'broken' in Path(log).read_text()
    Path(log).unlink()


def test_an_unwritable_cache_folder_turns_the_compilation_cache_off(tmp_path, monkeypatch,
                                                                     capsys):
    """A cache under a file: one line that says so, and no cache folder handed to JAX."""
    (tmp_path / 'file').write_text('')
    monkeypatch.setenv('XDG_CACHE_HOME', str(tmp_path / 'file' / 'cache'))
    monkeypatch.delenv(user_cache.COMPILATION_CACHE_ENV, raising=False)
    user_cache.use_compilation_cache()
    assert user_cache.COMPILATION_CACHE_ENV not in os.environ
    err = capsys.readouterr().err
    assert 'compiled programs are not cached' in err and str(tmp_path / 'file') in err


@pytest.mark.parametrize('text', [
    '[1, 2]', '"episode_start"', 'null', '{"event": "episode_start"}',
    '{"event": "episode_start", "deployment": 0, "episode": null}',
    '{"event": "episode_start", "deployment": "0", "episode": 1}',
    '{"event": "episode_start", "deployment": true, "episode": 1}',
    '{"event": "episode_end", "deployment": 0, "episode": 1.5, "steps": 3}',
    '{"event": "episode_end", "deployment": 0, "episode": 1, "steps": "3"}',
    '{"event": "deployment_start", "deployment": 0, "task": "goal1d"}',
    '{"event": "deployment_start", "deployment": 0, "joint_names": "x"}',
    '{"event": "deployment_end", "deployment": 0, "episodes": [10]}',
    '{"event": "launch", "deployment": 0}'])
def test_a_foreign_message_on_the_episode_topic_is_refused_with_its_reason(text):
    """Every node parses the episode topic with from_json and drops what it refuses, so a
    ValueError here is what keeps an outside publisher from stopping them."""
    with pytest.raises(ValueError, match=r'episode event|must be a JSON'):
        EpisodeEvent.from_json(text)


def test_an_episode_event_survives_its_json():
    event = EpisodeEvent(EPISODE_END, 3, 7, (('steps', 50),))
    assert EpisodeEvent.from_json(event.to_json()) == event
