"""Corrupted and wrong archives: each is a BagError that names the bag (and topic and time)."""
from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from helpers import (
    make_archive,
    masked_equal,
    rewrite_bag,
    run_bags_cli,
    small_task,
    task_json,
)

from cospa_core.tasks.registry import TASKS
from cospa_ros import cli
from cospa_ros.bag_format import BagError, read_archive, validate_archive, write_deployments
from cospa_ros.bag_format.cdr import TYPESTORE
from cospa_ros.bag_format.checks import format_time
from cospa_ros.cli import bags as bags_cli
from cospa_ros.contract import (
    COMMANDS_TOPIC,
    EPISODE_TOPIC,
    EPISODE_TYPE,
    JOINT_STATES_TOPIC,
    META_JOINT_NAMES,
    META_TASK,
    REWARD_TOPIC,
)
from cospa_ros.user_cache import cache_dir

TASK = small_task(TASKS['goal2d'])
BAG = 'deployment_00001'

pytestmark = pytest.mark.usefixtures('private_cache')


def _edit_messages(topic, change):
    """An edit that applies change(msg, index) to each deserialized message of `topic`."""
    def edit(messages, types, metadata):
        index = 0
        for i, (t, time, raw) in enumerate(messages):
            if t == topic:
                msg = TYPESTORE.deserialize_cdr(raw, types[t])
                change(msg, index)
                messages[i] = (t, time, bytes(TYPESTORE.serialize_cdr(msg, types[t])))
                index += 1
    return edit


def _set(field, value, at=4):
    def change(msg, index):
        if index == at:
            old = getattr(msg, field)
            setattr(msg, field, np.full_like(old, value) if isinstance(old, np.ndarray) else value)
    return change


def _drop(predicate):
    def edit(messages, types, metadata):
        messages[:] = [m for m in messages if not predicate(m)]
    return edit


def _drop_reward_topic(messages, types, metadata):
    del types[REWARD_TOPIC]


def _events(name):
    return lambda m: m[0] == EPISODE_TOPIC and name.encode() in m[2]


def _drop_nth(predicate, n):
    """An edit that drops the n-th message (from 0) that `predicate` matches."""
    def edit(messages, types, metadata):
        del messages[[i for i, m in enumerate(messages) if predicate(m)][n]]
    return edit


def _wrong_reward_type(messages, types, metadata):
    types[REWARD_TOPIC] = 'std_msgs/msg/Float32'
    f32 = TYPESTORE.types['std_msgs/msg/Float32']
    messages[:] = [(t, time, bytes(TYPESTORE.serialize_cdr(f32(np.float32(0.5)), types[t])))
                   if t == REWARD_TOPIC else (t, time, raw) for t, time, raw in messages]


def _names(names):
    def change(msg, index):
        msg.name = list(names)
    return change


def _as_a_driver_publishes(msg, index):
    """The robot's joints in an order of its driver's, beside one the task leaves out (NaN)."""
    msg.name = ['gripper', *msg.name[::-1]]
    msg.position = np.concatenate([[np.nan], msg.position[::-1]])
    if len(msg.velocity):
        msg.velocity = np.concatenate([[np.nan], msg.velocity[::-1]])


def _unstamped(msg, index):
    """A driver that leaves header.stamp at zero."""
    msg.header.stamp.sec, msg.header.stamp.nanosec = 0, 0


def _stamps_back(msg, index):
    if index == 3:
        msg.header.stamp.sec, msg.header.stamp.nanosec = 0, 1


def _short_command(msg, index):
    if index == 2:
        msg.data = np.array([0.05])


def _metadata(key, value):
    def edit(messages, types, metadata):
        if value is None:
            del metadata[key]
        else:
            metadata[key] = value
    return edit


def _bad_event(messages, types, metadata):
    i = next(i for i, m in enumerate(messages) if _events('episode_start')(m))
    string = TYPESTORE.types[EPISODE_TYPE]('{"event": "episode_sta')
    messages[i] = (EPISODE_TOPIC, messages[i][1], bytes(TYPESTORE.serialize_cdr(string,
                                                                                EPISODE_TYPE)))


def _state_outside(messages, types, metadata):
    state = next(m for m in messages if m[0] == JOINT_STATES_TOPIC)
    messages.append((JOINT_STATES_TOPIC, messages[-1][1] + 10**9, state[2]))


def _extra_command(messages, types, metadata):
    i = next(i for i, m in enumerate(messages) if m[0] == COMMANDS_TOPIC)
    messages.insert(i, messages[i])


def _truncate(bag):
    mcap = next(bag.glob('*.mcap'))
    mcap.write_bytes(mcap.read_bytes()[:len(mcap.read_bytes()) // 2])


def _garbage(bag):
    mcap = next(bag.glob('*.mcap'))
    data = bytearray(mcap.read_bytes())
    data[200:260] = np.random.default_rng(0).integers(0, 256, 60, np.uint8).tobytes()
    mcap.write_bytes(bytes(data))


REWRITES = {  # name: (edit, text the error must hold, topic it must name or None)
    'missing topic': (_drop_reward_topic, 'is missing', REWARD_TOPIC),
    'topic without messages': (_drop(lambda m: m[0] == REWARD_TOPIC), 'no messages',
                               REWARD_TOPIC),
    'wrong type': (_wrong_reward_type, 'expected std_msgs/msg/Float64', REWARD_TOPIC),
    'NaN reward': (_edit_messages(REWARD_TOPIC, _set('data', float('nan'))),
                   'NaN, infinite or beyond-float32', REWARD_TOPIC),
    'inf state': (_edit_messages(JOINT_STATES_TOPIC, _set('position', np.inf)),
                  'NaN, infinite or beyond-float32', JOINT_STATES_TOPIC),
    'wrong joint names': (_edit_messages(JOINT_STATES_TOPIC, _names(['a', 'b'])),
                          "lack the task's joints", JOINT_STATES_TOPIC),
    'a joint repeated': (_edit_messages(JOINT_STATES_TOPIC, _names(['x', 'x'])),
                         "repeat ['x']", JOINT_STATES_TOPIC),
    'joint names change': (_edit_messages(JOINT_STATES_TOPIC,
                                          lambda msg, i: i == 7 and _names(['y', 'x'])(msg, i)),
                           'joint names change', JOINT_STATES_TOPIC),
    'missing episode_end': (_drop_nth(_events('episode_end'), 1), 'no episode_end', EPISODE_TOPIC),
    'missing episode_start': (_drop(_events('episode_start')), 'without its episode_start',
                              EPISODE_TOPIC),
    'unstamped states': (_edit_messages(JOINT_STATES_TOPIC, _unstamped),
                         'header.stamp is zero in', JOINT_STATES_TOPIC),
    'stamps backwards': (_edit_messages(JOINT_STATES_TOPIC, _stamps_back), 'does not increase',
                         JOINT_STATES_TOPIC),
    'short command': (_edit_messages(COMMANDS_TOPIC, _short_command), 'wrong length',
                      COMMANDS_TOPIC),
    'missing task metadata': (_metadata(META_TASK, None), 'missing', None),
    'unknown task': (_metadata(META_TASK, json.dumps({'name': 'walk', 'dynamics': 'walker'})),
                     'unknown task', None),
    'malformed task metadata': (_metadata(META_TASK, '{not json'), 'malformed', None),
    'wrong metadata joint names': (_metadata(META_JOINT_NAMES, '["y", "x"]'), 'wrong order',
                                   None),
    'bad event': (_bad_event, 'bad episode event', EPISODE_TOPIC),
    'message outside episodes': (_state_outside, 'outside any episode', JOINT_STATES_TOPIC),
    'H+1 not matched': (_extra_command, 'expected 6 states', EPISODE_TOPIC),
    'no deployment_start': (_drop(_events('deployment_start')), 'not deployment_start',
                            EPISODE_TOPIC),
}
FILE_DAMAGE = {
    'truncated mcap': (_truncate, 'cut off', '--salvage'),
    'deleted metadata.yaml': (lambda bag: (bag / 'metadata.yaml').unlink(),
                              'metadata.yaml is missing', '--salvage'),
    'garbage bytes': (_garbage, 'corrupt', ''),
    'garbage metadata.yaml': (lambda bag: (bag / 'metadata.yaml').write_text(': : [\n'),
                              'metadata.yaml is not YAML', '--salvage'),
    'empty metadata.yaml': (lambda bag: (bag / 'metadata.yaml').write_text(''),
                            'metadata.yaml is empty', '--salvage'),
    'metadata.yaml of something else': (lambda bag: (bag / 'metadata.yaml').write_text(
        'name: notes\n'), 'no rosbag2_bagfile_information', '--salvage'),
    'not a bag': (lambda bag: (shutil.rmtree(bag), bag.mkdir(), (bag / 'notes.txt')
                               .write_text('hi')), 'not a bag directory', ''),
}


def _broken_archive(good, tmp_path, name):
    """A copy of the good archive whose second bag is broken by `name`."""
    src, _ = good
    archive = tmp_path / 'bad'
    shutil.copytree(src, archive)
    bag = archive / BAG
    if name in REWRITES:
        shutil.rmtree(bag)
        rewrite_bag(src / BAG, bag, REWRITES[name][0])
    else:
        FILE_DAMAGE[name][0](bag)
    return archive


@pytest.mark.parametrize('name', sorted(REWRITES))
def test_bad_messages_and_metadata(good, tmp_path, name):
    _, text, topic = REWRITES[name]
    archive = _broken_archive(good, tmp_path, name)
    with pytest.raises(BagError) as info:
        read_archive(archive, cache=False, progress=False)
    problems = [p for p in info.value.problems if text in p.message]
    assert problems, str(info.value)
    assert all(p.bag == archive / BAG for p in info.value.problems)
    assert str(archive / BAG) in str(info.value)
    if topic is not None:
        assert any(p.topic == topic for p in problems), str(info.value)
        assert any(p.time_ns is not None for p in problems) or name in (
            'missing topic', 'wrong type', 'topic without messages')
    assert validate_archive(archive) == info.value.problems      # the same checks


@pytest.mark.parametrize('bulk', [True, False])
def test_a_drivers_joint_order_and_extra_joints_read_as_the_tasks(good, tmp_path, bulk):
    """JointStates as ros2_control's joint_state_broadcaster publishes them, every joint of
    the robot in its own order: the task's joints are picked by name, and the deployment reads
    exactly as the bag in the task's order."""
    archive = tmp_path / 'a'
    shutil.copytree(good[0], archive)
    shutil.rmtree(archive / BAG)
    rewrite_bag(good[0] / BAG, archive / BAG,
                _edit_messages(JOINT_STATES_TOPIC, _as_a_driver_publishes))
    data = read_archive(archive, cache=False, progress=False, bulk=bulk)
    assert masked_equal(data.deployments, good[1])


@pytest.mark.parametrize('name', sorted(FILE_DAMAGE))
def test_damaged_files(good, tmp_path, name):
    _, text, hint = FILE_DAMAGE[name]
    archive = _broken_archive(good, tmp_path, name)
    with pytest.raises(BagError, match=text) as info:
        read_archive(archive, cache=False, progress=False)
    assert str(archive / BAG) in str(info.value)
    assert hint in info.value.problems[0].hint


def test_archive_level_problems(good, tmp_path):
    (tmp_path / 'empty').mkdir()
    with pytest.raises(BagError, match='no bags found'):
        read_archive(tmp_path / 'empty', progress=False)
    with pytest.raises(BagError, match='does not exist'):
        read_archive(tmp_path / 'nowhere', progress=False)
    with pytest.raises(BagError, match=r"recorded for task 'goal2d'.*requested task 'goal1d'"):
        read_archive(good[0], task=small_task(TASKS['goal1d']), cache=False, progress=False)


def test_mixed_tasks(good, tmp_path):
    archive = tmp_path / 'mixed'
    shutil.copytree(good[0], archive)
    make_archive(tmp_path / 'other', small_task(TASKS['goal1d']), n=1)
    shutil.copytree(tmp_path / 'other' / 'deployment_00000', archive / 'deployment_00009')
    with pytest.raises(BagError, match="task 'goal1d' differs from the task 'goal2d'") as info:
        read_archive(archive, cache=False, progress=False)
    assert info.value.problems[0].bag == archive / 'deployment_00009'
    assert task_json(TASK) != task_json(small_task(TASKS['goal1d']))


def test_skip_bad_keeps_good_deployments(good, tmp_path):
    archive = _broken_archive(good, tmp_path, 'NaN reward')
    data = read_archive(archive, skip_bad=True, cache=False, progress=False)
    assert data.deployment_ids == [0, 2] and [b.name for b in data.bags] == [
        'deployment_00000', 'deployment_00002']
    assert {p.bag for p in data.skipped} == {archive / BAG}
    assert masked_equal(data.deployments, good[1].select(np.array([0, 2])))
    read_archive(archive, skip_bad=True, progress=False)            # fills the cache ...
    assert len(list(cache_dir().glob('*.npz'))) == 1
    cached = read_archive(archive, skip_bad=True, progress=False)   # ... with its skips
    assert cached.skipped == data.skipped
    with pytest.raises(BagError):
        read_archive(archive, progress=False)                       # cache hit, still an error


def _long_archive(path):
    task = small_task(TASKS['goal1d'], horizon=50, episodes=200)    # > 2 MiB: several chunks
    return task, make_archive(path, task, n=1)


def test_salvage_truncated_bag_keeps_complete_episodes(tmp_path, capsys):
    """Salvage keeps the complete episodes before the cut, and says what it left out: where
    the read stops, the open episode it drops and that episode's messages."""
    task, d = _long_archive(tmp_path / 'a')
    bag = tmp_path / 'a' / 'deployment_00000'
    mcap = next(bag.glob('*.mcap'))
    mcap.write_bytes(mcap.read_bytes()[:int(mcap.stat().st_size * 0.7)])
    with pytest.raises(BagError, match='cut off') as refused:
        read_archive(tmp_path / 'a', cache=False, progress=False)
    # The error's time is where the cut chunk begins: after every message salvage keeps.
    from cospa_ros.bag_format.storage import read_storage
    kept_times = read_storage(bag, salvage=True).times.values()
    assert refused.value.problems[0].time_ns > max(int(max(t)) for t in kept_times if len(t))
    data = read_archive(tmp_path / 'a', salvage=True, cache=False, progress=False)
    kept = int(data.deployments.mask.any(-1).sum())
    assert 0 < kept < 200 and list(data.salvaged) == [bag]
    assert masked_equal(type(d)(*(x[:, :kept] for x in data.deployments)),
                        type(d)(*(x[:, :kept] for x in d)))
    assert np.isnan(data.deployments.hidden[0, kept:]).all()
    raw = read_storage(bag, salvage=True)
    states = raw.times[JOINT_STATES_TOPIC]
    in_kept = int(data.deployments.mask[0].sum() + kept)  # an episode of k steps has k+1 states
    note = data.salvaged[bag]
    last = max(int(max(t)) for t in kept_times if len(t))
    assert f'read up to bag time {format_time(last)}' in note
    assert (f'kept episodes 0-{kept - 1}; dropped episode {kept}, open from bag time '
            f'{format_time(int(states[in_kept]))}, with its messages') in note
    assert f"'{JOINT_STATES_TOPIC}': {len(states) - in_kept}" in note
    capsys.readouterr()
    assert bags_cli.main(['validate', '--salvage', str(tmp_path / 'a')]) == 0
    out = capsys.readouterr()
    assert f'salvaged: {bag}: {note}' in out.err and '1 bag(s) salvaged' in out.out


def test_salvage_bag_without_metadata_after_kill(tmp_path):
    task, d = _long_archive(tmp_path / 'a')
    bag = tmp_path / 'a' / 'deployment_00000'
    (bag / 'metadata.yaml').unlink()
    mcap = next(bag.glob('*.mcap'))
    mcap.write_bytes(mcap.read_bytes()[:-2000])                     # no summary, no footer
    data = read_archive(tmp_path / 'a', salvage=True, cache=False, progress=False)
    assert data.task == task and data.deployment_ids == [0]
    kept = int(data.deployments.mask.any(-1).sum())
    assert kept > 100
    assert masked_equal(type(d)(*(x[:, :kept] for x in data.deployments)),
                        type(d)(*(x[:, :kept] for x in d)))


@pytest.mark.parametrize('cut', [10, 100])
def test_a_cut_after_the_last_chunk_is_timed_at_the_end_of_its_data(good, tmp_path, cut):
    """A bag whose footer or index is cut holds every message: the error's time is its last
    one, not the start of the chunk before the damage."""
    from cospa_ros.bag_format.storage import read_storage
    archive = shutil.copytree(good[0], tmp_path / 'a')
    mcap = next((archive / BAG).glob('*.mcap'))
    mcap.write_bytes(mcap.read_bytes()[:-cut])
    with pytest.raises(BagError, match='cut off|without its footer') as refused:
        read_archive(archive, cache=False, progress=False)
    kept = read_storage(archive / BAG, salvage=True).times.values()
    whole = read_storage(good[0] / BAG, salvage=False).times.values()
    assert sum(map(len, kept)) == sum(map(len, whole))
    assert refused.value.problems[0].time_ns == max(int(max(t)) for t in whole if len(t))


def test_the_trainer_records_the_bags_it_skipped_and_salvaged(good, tmp_path, capsys):
    """`cospa train --skip-bad --salvage` prints each bag it left out or salvaged, and hands
    the same lines to the run's metrics.json."""
    import argparse

    from cospa_ros.cli.train import read_archives
    archive = _broken_archive(good, tmp_path / 'a', 'deleted metadata.yaml')
    broken = _broken_archive(good, tmp_path / 'b', 'NaN reward')
    args = argparse.Namespace(task=None, skip_bad=True, salvage=True, quiet=True)
    _, parts, left_out = read_archives([archive, broken], args)
    assert [p.shape[0] for p in parts] == [3, 2]
    assert left_out['bags_salvaged'] == {
        str(archive / BAG): 'no metadata.yaml: the identity is read from the episode events'}
    assert len(left_out['bags_skipped']) == 1 and str(broken / BAG) in left_out['bags_skipped'][0]
    err = capsys.readouterr().err
    assert f'salvaged: {archive / BAG}: no metadata.yaml' in err
    assert f'skipped: {left_out["bags_skipped"][0]}' in err


def test_cli_reports_without_traceback(good, tmp_path, capsys):
    """A few runs in a real process (each imports jax: about 2 s), the rest in this one."""
    assert run_bags_cli('validate', good[0]).returncode == 0
    archive = _broken_archive(good, tmp_path / 'cut', 'truncated mcap')
    result = run_bags_cli('validate', archive, '--task', 'goal2d')
    assert result.returncode == 2 and str(archive / BAG) in result.stderr
    assert 'Traceback' not in result.stderr + result.stdout
    result = run_bags_cli('validate', good[0], '--task', 'no_such_task')
    assert result.returncode == 2 and 'unknown task' in result.stderr
    assert 'Traceback' not in result.stderr + result.stdout

    assert bags_cli.main(['inspect', str(good[0])]) == 0
    for i, name in enumerate(['wrong joint names', 'NaN reward', 'deleted metadata.yaml']):
        archive = _broken_archive(good, tmp_path / str(i), name)
        capsys.readouterr()
        assert bags_cli.main(['validate', str(archive)]) == 2
        assert str(archive / BAG) in capsys.readouterr().err
    assert bags_cli.main(['validate', str(archive), '--salvage']) == 0
    assert bags_cli.main(['validate', str(tmp_path / 'nowhere')]) == 2
    assert 'does not exist' in capsys.readouterr().err
    assert bags_cli.main(['inspect', str(tmp_path / 'nowhere')]) == 2


def test_bags_generate_writes_through_the_bags_group(good, tmp_path, monkeypatch, capsys):
    """`cospa bags generate` with the simulation stubbed out: --without-z, --behaviour-out,
    --force, --noise-levels, and its refusal printed as every bags command prints one."""
    import cospa_core.policy.deployed
    import cospa_core.training.generate
    saved, configs = [], []

    def generated(task, config, key, progress):
        configs.append(config)
        return good[1], 'actor', None
    monkeypatch.setattr(bags_cli, 'task_named', lambda name: TASK)
    monkeypatch.setattr(cospa_core.training.generate, 'generate_deployments', generated)
    monkeypatch.setattr(cospa_core.policy.deployed, 'save_behaviour_checkpoint',
                        lambda path, task, config, actor: saved.append((path, task, actor)))
    out, policy = tmp_path / 'generated', tmp_path / 'policy'
    generate = ['bags', 'generate', '--out', str(out), '--quiet']
    assert cli.main([*generate, '--without-z', '--behaviour-out', str(policy)]) == 0
    assert np.isnan(read_archive(out, cache=False, progress=False).deployments.hidden).all()
    assert saved == [(policy, TASK, 'actor')]

    capsys.readouterr()
    assert cli.main(generate) == 2
    assert capsys.readouterr().err == f'cospa: error: {out} exists; pass --force to replace it\n'
    assert cli.main([*generate, '--force']) == 0
    hidden = read_archive(out, cache=False, progress=False).deployments.hidden
    assert np.array_equal(hidden, good[1].hidden)
    assert cli.main([*generate, '--force', '--noise-levels', '0.1']) == 0
    assert [c.behaviour_noise_levels for c in configs] == [(0.1, 0.5, 1.0)] * 2 + [(0.1,)]
    with pytest.raises(SystemExit):
        cli.main([*generate, '--force', '--noise-levels', '0.1,-1'])
    assert 'finite std >= 0' in capsys.readouterr().err


def test_bags_generate_refuses_noise_levels_for_a_legged_robot(tmp_path, capsys):
    out = tmp_path / 'ant'
    assert cli.main(['bags', 'generate', '--task', 'ant_weight', '--noise-levels', '0.1,1',
                     '--out', str(out), '--quiet']) == 2
    assert '--noise-levels' in capsys.readouterr().err and not out.exists()


def test_bags_commands_print_errors_once_as_cospa_does(good, tmp_path, capsys):
    archive = _broken_archive(good, tmp_path / 'nan', 'NaN reward')
    for argv in (['validate', str(archive)], ['validate', str(good[0]), '--task', 'nope'],
                 ['inspect', str(tmp_path / 'nowhere')]):
        capsys.readouterr()
        assert bags_cli.main(argv) == 2
        err = capsys.readouterr().err
        assert err.startswith('cospa: error: ') and err.count('cospa: error: ') == 1, err
        assert cli.main(['bags', *argv]) == 2 and capsys.readouterr().err == err


def test_write_then_validate_with_salvage_flag_is_clean(good, tmp_path):
    write_deployments(good[1], TASK, tmp_path / 'w', progress=False)
    assert validate_archive(tmp_path / 'w', TASK, salvage=True) == []
