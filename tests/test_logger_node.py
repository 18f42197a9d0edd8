"""The logger node: its ROS-free recorder, and real graphs on loopback in their own netns."""
from __future__ import annotations

import ast
import json
import logging
import os
import re
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import yaml
from rosbags.highlevel import AnyReader

from cospa_ros.bag_writer import TYPESTORE
from cospa_ros.contract import (
    COMMANDS_TOPIC,
    DEPLOYMENT_END,
    DEPLOYMENT_START,
    EPISODE_END,
    EPISODE_START,
    EPISODE_TOPIC,
    JOINT_STATES_TOPIC,
    META_DEPLOYMENT_ID,
    META_HIDDEN_RECORDED,
    META_JOINT_NAMES,
    META_TASK,
    REWARD_TOPIC,
    EpisodeEvent,
)
from cospa_ros.logger_node import DeploymentRecorder, bag_path

REPO = Path(__file__).resolve().parents[1]
MS = 1_000_000


def _can_unshare() -> bool:
    return subprocess.run(['unshare', '-n', 'true'], capture_output=True).returncode == 0


needs_netns = pytest.mark.skipif(not _can_unshare(), reason='needs `unshare -n` (root)')


# -- (a) the recorder without a graph -----------------------------------------------------------

def _event(name: str, deployment: int, episode: int = -1, **fields: object) -> bytes:
    text = EpisodeEvent(name, deployment, episode, tuple(sorted(fields.items()))).to_json()
    return bytes(TYPESTORE.serialize_cdr(TYPESTORE.types['std_msgs/msg/String'](text),
                                         'std_msgs/msg/String'))


def _reward(value: float) -> bytes:
    return bytes(TYPESTORE.serialize_cdr(TYPESTORE.types['std_msgs/msg/Float64'](value),
                                         'std_msgs/msg/Float64'))


def _custom_data(bag: Path) -> dict:
    return yaml.safe_load((bag / 'metadata.yaml').read_text())[
        'rosbag2_bagfile_information']['custom_data']


def _read(bag: Path) -> list[tuple[str, int, object]]:
    with AnyReader([bag], default_typestore=TYPESTORE) as reader:
        return [(c.topic, t, reader.deserialize(raw, c.msgtype))
                for c, t, raw in reader.messages()]


def test_recorder_orders_by_publication_and_rotates_bags(tmp_path: Path) -> None:
    rec = DeploymentRecorder(tmp_path, logging.getLogger('test'), window_ns=100 * MS)
    task = {'name': 'goal1d', 'horizon': 1}
    # (topic, data, source time); arrival order below is shuffled against the source order.
    published = [
        (REWARD_TOPIC, _reward(-1.0), 1),                       # before any deployment
        (EPISODE_TOPIC, _event(DEPLOYMENT_START, 7, task=task, joint_names=['x']), 10),
        (EPISODE_TOPIC, _event(EPISODE_START, 7, 0, hidden=0.5), 11),
        (REWARD_TOPIC, _reward(1.0), 12),
        (EPISODE_TOPIC, _event(EPISODE_END, 7, 0, steps=1), 13),
        (EPISODE_TOPIC, _event(DEPLOYMENT_END, 7, episodes=1), 14),
        (REWARD_TOPIC, _reward(2.0), 15),                       # between deployments
        (EPISODE_TOPIC, _event(DEPLOYMENT_START, 8, task=task, joint_names=['x']), 16),
        (REWARD_TOPIC, _reward(3.0), 17),
    ]
    for i in (0, 3, 1, 2, 6, 5, 4, 8, 7):  # the executor's order across topics
        topic, data, source = published[i]
        rec.push(topic, data, time_ns=1000 + i, source_ns=source, arrival_ns=0)
    assert rec.release(now_ns=50 * MS) == 0  # still inside the reorder window
    assert rec.release(now_ns=100 * MS) == len(published)
    assert rec.active
    rec.close()
    assert not rec.active

    first, second = bag_path(tmp_path, 7), bag_path(tmp_path, 8)
    assert rec.bags == [first, second]
    messages = _read(first)
    assert [m.data for topic, _, m in messages if topic == REWARD_TOPIC] == [1.0]
    assert [json.loads(m.data)['event'] for topic, _, m in messages if topic == EPISODE_TOPIC] \
        == [DEPLOYMENT_START, EPISODE_START, EPISODE_END, DEPLOYMENT_END]
    times = [t for _, t, _ in messages]
    assert times == sorted(times) and len(set(times)) == len(times)  # publication order
    meta = _custom_data(first)
    assert json.loads(meta[META_TASK]) == task
    assert json.loads(meta[META_JOINT_NAMES]) == ['x']
    assert meta[META_DEPLOYMENT_ID] == '7' and meta[META_HIDDEN_RECORDED] == 'true'
    assert _custom_data(second)[META_HIDDEN_RECORDED] == 'false'  # closed at shutdown
    assert [m.data for topic, _, m in _read(second) if topic == REWARD_TOPIC] == [3.0]
    assert rec.received[REWARD_TOPIC] == 4
    assert rec.written[REWARD_TOPIC] == 2 and rec.unrecorded[REWARD_TOPIC] == 2


def test_recorder_refuses_to_overwrite_and_skips_data_less_deployments(tmp_path: Path) -> None:
    bag_path(tmp_path, 1).mkdir()
    rec = DeploymentRecorder(tmp_path, logging.getLogger('test'), compress=False)
    start = {'task': {'name': 't'}, 'joint_names': ['x']}
    # Deployment 0: events only (the latched history a late logger gets): no bag.
    rec.record(EPISODE_TOPIC, 1, _event(DEPLOYMENT_START, 0, **start))
    rec.record(EPISODE_TOPIC, 2, _event(DEPLOYMENT_END, 0, episodes=0))
    # Deployment 1: its directory exists, so nothing of it is written and all is counted.
    rec.record(EPISODE_TOPIC, 3, _event(DEPLOYMENT_START, 1, **start))
    rec.record(REWARD_TOPIC, 4, _reward(0.0))
    rec.record(EPISODE_TOPIC, 5, _event(DEPLOYMENT_END, 1, episodes=0))
    rec.close()
    assert rec.bags == [] and not bag_path(tmp_path, 0).exists()
    assert list(bag_path(tmp_path, 1).iterdir()) == []
    assert rec.unrecorded == {JOINT_STATES_TOPIC: 0, COMMANDS_TOPIC: 0, REWARD_TOPIC: 1,
                              EPISODE_TOPIC: 4}
    assert sum(rec.written.values()) == 0


# -- graphs in a network namespace --------------------------------------------------------------

PRELUDE = '''
import os, signal, subprocess, sys, time
from pathlib import Path
OUT = Path(sys.argv[1])

def start(name, module, *params):
    args = [sys.executable, '-m', module, '--ros-args']
    for p in params:
        args += ['-p', p]
    log = open(OUT / f'{name}.log', 'w')
    return subprocess.Popen(args, stdout=log, stderr=subprocess.STDOUT)

def wait_for(predicate, timeout, what):
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            raise SystemExit(f'timed out waiting for {what}')
        time.sleep(0.05)

def log_has(name, text):
    return text in (OUT / f'{name}.log').read_text()
'''


def run_graph(script: str, out: Path, domain: int, timeout: float) -> None:
    """Run `script` (after PRELUDE) in its own netns with loopback up; its processes too."""
    out.mkdir(parents=True, exist_ok=True)
    path = out / 'scenario.py'
    path.write_text(PRELUDE + textwrap.dedent(script))
    env = {**os.environ, 'ROS_DOMAIN_ID': str(domain),
           'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST', 'PYTHONUNBUFFERED': '1'}
    env.pop('ROS_LOCALHOST_ONLY', None)
    result = subprocess.run(
        ['unshare', '-n', 'sh', '-c', 'ip link set lo up && exec "$0" "$@"', sys.executable,
         str(path), str(out)], env=env, cwd=REPO, capture_output=True, text=True,
        timeout=timeout)
    logs = '\n'.join(f'--- {p.name}\n{p.read_text()[-3000:]}' for p in sorted(out.glob('*.log')))
    assert result.returncode == 0, f'{result.stdout}\n{result.stderr}\n{logs}'


def _logger_summary(log: Path) -> tuple[dict, dict, dict]:
    found = re.search(r'received (\{.*?\}), written (\{.*?\}), not recorded \(outside a '
                      r'deployment\) (\{.*?\})', log.read_text())
    assert found, log.read_text()[-3000:]
    return tuple(ast.literal_eval(g) for g in found.groups())


def _episodes(bag: Path) -> list[dict[str, int]]:
    """Per episode window [episode_start, episode_end]: how many messages of each step topic."""
    windows, counts, t_start = [], [], None
    messages = _read(bag)
    for topic, t, msg in messages:
        if topic == EPISODE_TOPIC:
            event = EpisodeEvent.from_json(msg.data)
            if event.event == EPISODE_START:
                t_start = t
            elif event.event == EPISODE_END:
                windows.append((t_start, t))
    for lo, hi in windows:
        counts.append({topic: sum(1 for tp, t, _ in messages if tp == topic and lo <= t <= hi)
                       for topic in (JOINT_STATES_TOPIC, COMMANDS_TOPIC, REWARD_TOPIC)})
    return counts


@needs_netns
def test_sim_commander_logger_record_two_deployments(tmp_path: Path) -> None:
    horizon, episodes = 6, 3
    run_graph(f'''
        logger = start('logger', 'cospa_ros.logger_node', f'output_dir:={{OUT}}/bags',
                       'use_sim_time:=true')
        commander = start('commander', 'sim_nodes.random_commander')
        sim = start('sim', 'sim_nodes.point_mass_node', 'task:=goal2d', 'deployments:=2',
                    'episodes:={episodes}', 'horizon:={horizon}', 'wait_for_subscribers:=2',
                    'first_deployment:=3')
        assert sim.wait(timeout=90) == 0, 'sim failed'
        wait_for(lambda: (OUT / 'bags/deployment_00004/metadata.yaml').exists(), 20, 'bag 4')
        for p in (logger, commander):
            p.send_signal(signal.SIGINT)
        assert logger.wait(timeout=20) == 0 and commander.wait(timeout=20) == 0
    ''', tmp_path, domain=31, timeout=150)

    bags = sorted((tmp_path / 'bags').iterdir())
    assert [b.name for b in bags] == ['deployment_00003', 'deployment_00004']
    for deployment, bag in enumerate(bags, start=3):
        meta = _custom_data(bag)
        assert meta[META_DEPLOYMENT_ID] == str(deployment)
        assert json.loads(meta[META_JOINT_NAMES]) == ['x', 'y']
        assert json.loads(meta[META_TASK])['horizon'] == horizon
        assert meta[META_HIDDEN_RECORDED] == 'true'
        assert _episodes(bag) == [{JOINT_STATES_TOPIC: horizon + 1, COMMANDS_TOPIC: horizon,
                                   REWARD_TOPIC: horizon}] * episodes
    received, written, unrecorded = _logger_summary(tmp_path / 'logger.log')
    assert received == written and not any(unrecorded.values())

    from cospa_ros.bag_format import validate_archive  # the trainer's reader accepts them
    assert validate_archive(tmp_path / 'bags') == []


@needs_netns
@pytest.mark.parametrize('sig', ['SIGINT', 'SIGTERM'])
def test_signal_mid_deployment_leaves_a_valid_bag(tmp_path: Path, sig: str) -> None:
    run_graph(f'''
        logger = start('logger', 'cospa_ros.logger_node', f'output_dir:={{OUT}}/bags')
        commander = start('commander', 'sim_nodes.random_commander')
        sim = start('sim', 'sim_nodes.point_mass_node', 'task:=goal1d', 'episodes:=100000',
                    'wait_for_subscribers:=2')
        wait_for(lambda: log_has('logger', 'recording deployment 0'), 60, 'the recording')
        time.sleep(1.0)
        logger.send_signal(signal.{sig})
        assert logger.wait(timeout=20) == 0, 'logger rc'
        for p in (sim, commander):
            p.send_signal(signal.SIGINT)
            p.wait(timeout=20)
    ''', tmp_path, domain=32 if sig == 'SIGINT' else 33, timeout=150)

    bag = bag_path(tmp_path / 'bags', 0)
    assert (bag / 'metadata.yaml').exists()
    meta = _custom_data(bag)
    assert meta[META_DEPLOYMENT_ID] == '0' and json.loads(meta[META_JOINT_NAMES]) == ['x']
    with AnyReader([bag], default_typestore=TYPESTORE) as reader:
        in_bag = {c.topic: c.msgcount for c in reader.connections}
        assert sum(1 for _ in reader.messages()) == reader.message_count
    assert in_bag[JOINT_STATES_TOPIC] > 50
    _, written, _ = _logger_summary(tmp_path / 'logger.log')
    assert in_bag == written  # all it received in the deployment is in the bag


@needs_netns
def test_soak_500_hz_loses_nothing(tmp_path: Path) -> None:
    """30 s of JointState (12 joints), command and reward at 500 Hz each: 0 lost."""
    out = tmp_path / 'soak.json'
    env = {k: v for k, v in os.environ.items() if k != 'COSPA_SOAK_NETNS'}
    subprocess.run([sys.executable, str(REPO / 'benchmarks' / 'logger_soak.py'), '--seconds',
                    '30', '--rates', '500', '--out', str(out), '--work', str(tmp_path),
                    '--domain', '34'], check=True, timeout=150, env=env)
    case = json.loads(out.read_text())['cases'][0]
    with AnyReader([tmp_path / 'rate_500' / 'deployment_00000'],
                   default_typestore=TYPESTORE) as reader:
        in_bag = {c.topic: c.msgcount for c in reader.connections}
    for topic in (JOINT_STATES_TOPIC, COMMANDS_TOPIC, REWARD_TOPIC):
        assert case['sent'][topic] == in_bag[topic] >= 0.95 * 500 * 30
    assert case['logger_rc'] == 0
