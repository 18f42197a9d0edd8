"""Plain helpers of the bag and ROS tests: `from helpers import ...` (tests/ is on sys.path).

Fixtures live in conftest.py; everything here is an ordinary function or constant, so that no
test module imports another.
"""
from __future__ import annotations

import dataclasses
import json
import os
import signal
import struct
import subprocess
import sys
import textwrap
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import pytest
import yaml

from cospa_core.deployments import Deployments
from cospa_core.tasks.interface import Task
from cospa_core.tasks.point_mass import PointMassTask
from cospa_core.tasks.registry import task_to_dict
from cospa_ros.bag_format import write_deployments
from cospa_ros.bag_format.cdr import TYPESTORE, event_message, serialize
from cospa_ros.bag_format.writer import DeploymentBagWriter
from cospa_ros.contract import (
    COMMAND_STAMP_TYPE,
    COMMANDS_TYPE,
    DEPLOYMENT_START,
    EPISODE_TOPIC,
    JOINT_STATE_TYPE,
    META_DEPLOYMENT_ID,
    META_HIDDEN_RECORDED,
    META_JOINT_NAMES,
    META_TASK,
    REWARD_TYPE,
    TIMING_REALTIME,
    EpisodeEvent,
    recorded_topics,
)

REPO = Path(__file__).resolve().parents[1]

Message = tuple[str, int, bytes]  # topic, receive time, CDR bytes


# -- ROS graphs in a network namespace -----------------------------------------------------------

def _can_unshare() -> bool:
    """Whether run_in_netns's own command works here: a namespace, and loopback brought up."""
    try:
        return subprocess.run(['unshare', '-n', 'ip', 'link', 'set', 'lo', 'up'],
                              capture_output=True).returncode == 0
    except FileNotFoundError:
        return False


needs_netns = pytest.mark.skipif(not _can_unshare(), reason='needs `unshare -n` (root) and `ip` '
                                 '(Debian: apt-get install util-linux iproute2)')


def product_env() -> dict[str, str]:
    """The environment with the user's own XLA flags, not the suite's (tests/conftest.py): for
    a process that must train as the product trains."""
    return {**os.environ, 'XLA_FLAGS': os.environ.get('COSPA_PRODUCT_XLA_FLAGS',
                                                      os.environ.get('XLA_FLAGS', ''))}


def run_in_netns(argv: Sequence[str], domain: int, timeout: float,
                 env: dict[str, str] | None = None,
                 cwd: Path | None = None) -> subprocess.CompletedProcess:
    """Run `argv` in its own network namespace with only loopback up, on ROS domain `domain`.

    DDS discovery then reaches this test's processes alone, whatever else runs on the machine
    (another test, a benchmark, a robot on the LAN); the unique domain keeps even the shared
    memory transport apart.
    """
    env = {**(os.environ if env is None else env), 'ROS_DOMAIN_ID': str(domain),
           'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST'}
    env.pop('ROS_LOCALHOST_ONLY', None)
    # Its own process group: whatever it leaves running (a node that ignored its signal in a
    # failing test) is killed here, instead of spinning on the CI machine's cores.
    with subprocess.Popen(['unshare', '-n', 'sh', '-c', 'ip link set lo up && exec "$0" "$@"',
                           *argv], env=env, cwd=cwd, stdout=subprocess.PIPE,
                          stderr=subprocess.PIPE, text=True, start_new_session=True) as process:
        try:
            stdout, stderr = process.communicate(timeout=timeout)
        except subprocess.TimeoutExpired:
            _kill_group(process.pid)
            process.communicate()
            raise
        finally:
            _kill_group(process.pid)
    return subprocess.CompletedProcess(process.args, process.returncode, stdout, stderr)


# What every graph script of run_graph starts with: its output folder and arguments, and ways to
# start a node (its log in OUT/<name>.log) and to spin until something happens.
GRAPH_PRELUDE = '''
import json, os, signal, subprocess, sys, time
from pathlib import Path
import rclpy
from rclpy.executors import SingleThreadedExecutor
OUT, ARGS = Path(sys.argv[1]), sys.argv[2:]

def start(name, module, *params):
    args = [sys.executable, '-m', module, '--ros-args']
    for p in params:  # a parameter, or a remapping of the node's name (__node:=NAME)
        args += ['-r' if p.startswith('__') else '-p', p]
    return subprocess.Popen(args, stdout=open(OUT / f'{name}.log', 'w'),
                            stderr=subprocess.STDOUT)

def log_has(name, text):
    return text in (OUT / f'{name}.log').read_text()

def wait_for(predicate, timeout, what):
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            raise SystemExit(f'timed out waiting for {what}')
        time.sleep(0.05)

def spin_until(executor, predicate, timeout, what):
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            raise SystemExit(f'timed out waiting for {what}')
        executor.spin_once(timeout_sec=0.01)

def spin_for(executor, seconds):
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        executor.spin_once(timeout_sec=0.01)
'''


def run_graph(script: str, out: Path, domain: int, timeout: float,
              args: Sequence[str] = ()) -> None:
    """Run `script` (after GRAPH_PRELUDE) in its own netns; fail with every log on a non-zero
    exit."""
    out.mkdir(parents=True, exist_ok=True)
    path = out / 'scenario.py'
    path.write_text(GRAPH_PRELUDE + textwrap.dedent(script))
    result = run_in_netns([sys.executable, str(path), str(out), *args], domain, timeout,
                          env={**os.environ, 'PYTHONUNBUFFERED': '1'}, cwd=REPO)
    logs = '\n'.join(f'--- {p.name}\n{p.read_text()[-4000:]}' for p in sorted(out.glob('*.log')))
    assert result.returncode == 0, f'{result.stdout}\n{result.stderr}\n{logs}'


def _kill_group(pgid: int) -> None:
    try:
        os.killpg(pgid, signal.SIGKILL)
    except ProcessLookupError:  # nothing of it is left
        pass


def run_bags_cli(*args: object) -> subprocess.CompletedProcess:
    """`cospa_ros.cli.bags` in a real process: exit code and output as a user sees them."""
    return subprocess.run([sys.executable, '-m', 'cospa_ros.cli.bags', *map(str, args)],
                          cwd=REPO, capture_output=True, text=True, timeout=120)


# -- small archives ------------------------------------------------------------------------------

def small_task(task: Task, horizon: int = 5, episodes: int = 3) -> Task:
    return dataclasses.replace(task, horizon=horizon, episodes_per_deployment=episodes)


def make_deployments(task: PointMassTask, n: int, seed: int = 0) -> Deployments:
    """Random float32 trajectories of the task's shape (no JAX: fast), next_obs[k] = obs[k+1]."""
    rng = np.random.default_rng(seed)
    m, h = task.episodes_per_deployment, task.horizon
    states = rng.uniform(-2, 2, (n, m, h + 1, task.obs_dim)).astype(np.float32)
    action = rng.uniform(-0.1, 0.1, (n, m, h, task.act_dim)).astype(np.float32)
    mask = np.ones((n, m, h), bool)
    return Deployments(states[:, :, :-1], action, rng.normal(size=(n, m, h)).astype(np.float32),
                       states[:, :, 1:], mask, ~mask,
                       rng.uniform(0, 6, (n, m)).astype(np.float32))


def make_archive(path: Path, task: PointMassTask, n: int = 2, seed: int = 0) -> Deployments:
    d = make_deployments(task, n, seed)
    write_deployments(d, task, path, progress=False)
    return d


def bag_metadata(bag: Path) -> dict[str, str]:
    """The custom metadata of a closed bag, from its metadata.yaml."""
    info = yaml.safe_load((bag / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    return dict(info['custom_data'])


def read_bag(bag: Path) -> tuple[list[Message], dict[str, str], dict[str, str]]:
    """(messages in bag order, topic types, custom metadata) of a bag, via rosbags."""
    from rosbags.rosbag2 import Reader

    with Reader(bag) as reader:
        types = {c.topic: c.msgtype for c in reader.connections}
        messages = [(c.topic, t, bytes(raw)) for c, t, raw in reader.messages()]
    return messages, types, bag_metadata(bag)


def rewrite_bag(src: Path, dst: Path,
                edit: Callable[[list[Message], dict, dict], None]) -> Path:
    """Copy bag `src` to `dst`, letting `edit` change its messages, types and metadata in place."""
    messages, types, metadata = read_bag(src)
    edit(messages, types, metadata)
    with DeploymentBagWriter(dst, topics=types) as bag:
        for key, value in metadata.items():
            bag.set_metadata(key, value)
        for topic, t, raw in messages:
            if topic in types:
                bag.write(topic, t, raw)
    return dst


def task_json(task: PointMassTask) -> str:
    return json.dumps(task_to_dict(task), sort_keys=True)


def masked_equal(a: Deployments, b: Deployments) -> bool:
    """Equal bit for bit on valid steps, with equal masks and hidden (NaN == NaN)."""
    a, b = Deployments(*map(np.asarray, a)), Deployments(*map(np.asarray, b))
    if not (np.array_equal(a.mask, b.mask) and np.array_equal(a.hidden, b.hidden, equal_nan=True)):
        return False
    m = a.mask
    return all(np.array_equal(getattr(a, k)[m], getattr(b, k)[m])
               for k in ('obs', 'action', 'reward', 'next_obs'))


def event_bytes(name: str, deployment: int, episode: int = -1, **fields: object) -> bytes:
    """The CDR bytes of an episode event, as the simulator publishes it."""
    return event_message(EpisodeEvent(name, deployment, episode, tuple(sorted(fields.items()))))


def _time(stamp_ns: int) -> object:
    return TYPESTORE.types['builtin_interfaces/msg/Time'](*divmod(int(stamp_ns), 10**9))


def joint_state_bytes(names: Sequence[str], position: Sequence[float], stamp_ns: int,
                      velocity: Sequence[float] = ()) -> bytes:
    """The CDR bytes of a JointState stamped `stamp_ns`."""
    types = TYPESTORE.types
    return serialize(types[JOINT_STATE_TYPE](
        types['std_msgs/msg/Header'](_time(stamp_ns), ''), list(names),
        np.asarray(position, float), np.asarray(velocity, float), np.zeros(0)),
        JOINT_STATE_TYPE)


def command_bytes(values: Sequence[float]) -> bytes:
    types = TYPESTORE.types
    return serialize(types[COMMANDS_TYPE](types['std_msgs/msg/MultiArrayLayout']([], 0),
                                          np.asarray(values, float)), COMMANDS_TYPE)


def command_stamp_bytes(stamp_ns: int) -> bytes:
    """The CDR bytes of a command stamp (std_msgs/Header) naming the state stamped `stamp_ns`."""
    return serialize(TYPESTORE.types[COMMAND_STAMP_TYPE](_time(stamp_ns), ''), COMMAND_STAMP_TYPE)


def reward_bytes(value: float) -> bytes:
    return serialize(TYPESTORE.types[REWARD_TYPE](float(value)), REWARD_TYPE)


def write_realtime_bag(bag: Path, task: Task, messages: Sequence[Message],
                       deployment: int = 0) -> Path:
    """A bag of a realtime deployment as the logger records one: its deployment_start (at the
    first message's time, `timing: realtime`), then `messages` in time order."""
    start = EpisodeEvent(DEPLOYMENT_START, deployment, fields=(
        ('joint_names', list(task.joint_names)), ('task', task_to_dict(task)),
        ('timing', TIMING_REALTIME)))
    first = min(t for _, t, _ in messages)
    with DeploymentBagWriter(bag, recorded_topics(task.needs_odometry,
                                                  command_stamps=True)) as writer:
        writer.set_metadata(META_TASK, json.dumps(task_to_dict(task), sort_keys=True))
        writer.set_metadata(META_JOINT_NAMES, json.dumps(list(task.joint_names)))
        writer.set_metadata(META_DEPLOYMENT_ID, str(deployment))
        writer.set_metadata(META_HIDDEN_RECORDED, 'false')
        writer.write(EPISODE_TOPIC, first - 1, event_message(start))
        for topic, t, data in sorted(messages, key=lambda m: m[1]):
            writer.write(topic, t, data)
    return bag


def mcap_chunks(mcap_file: Path) -> list[list[tuple[str, bytes]]]:
    """The (topic, CDR bytes) of every message of every complete chunk of an MCAP file, by the
    `mcap` library's StreamReader: an independent reader that stops at a cut."""
    from mcap.exceptions import McapError
    from mcap.records import Channel, Chunk, Message
    from mcap.stream_reader import StreamReader, breakup_chunk

    chunks, topics = [], {}
    try:
        with mcap_file.open('rb') as f:
            for record in StreamReader(f, emit_chunks=True).records:
                if not isinstance(record, Chunk):
                    continue
                chunk = []
                for inner in breakup_chunk(record):
                    if isinstance(inner, Channel):
                        topics[inner.id] = inner.topic
                    elif isinstance(inner, Message):
                        chunk.append((topics[inner.channel_id], inner.data))
                chunks.append(chunk)
    except (McapError, OSError, ValueError, struct.error):  # the cut
        pass
    return chunks


# -- damaged copies of a bag (the fuzz test and benchmarks/bag_fuzz.py) -------------------------

FUZZ_KINDS = ('flip', 'truncate', 'insert', 'delete', 'record', 'yaml')


def fuzz_clean_archive(path: Path, task: PointMassTask) -> Deployments:
    """A one-bag archive of several small chunks, so that record mutations can hit each."""
    d = make_deployments(task, 1, seed=3)
    write_deployments(d, task, path / 'src', progress=False)
    messages, types, metadata = read_bag(path / 'src' / 'deployment_00000')
    with DeploymentBagWriter(path / 'clean' / 'deployment_00000', types,
                             chunk_bytes=1500) as bag:
        for key, value in metadata.items():
            bag.set_metadata(key, value)
        for topic, t, raw in messages:
            bag.write(topic, t, raw)
    return d


def _mcap_records(data: bytes) -> list[tuple[int, int]]:
    """(start, end) of each top-level record, up to the first that does not parse."""
    pos, out = 8, []
    while pos + 9 <= len(data):
        (length,) = struct.unpack_from('<Q', data, pos + 1)
        if pos + 9 + length > len(data):
            break
        out.append((pos, pos + 9 + length))
        pos += 9 + length
    return out


def _mutate_records(data: bytes, draw: Callable[[int], int]) -> bytes:
    records = _mcap_records(data)
    (a, b), (c, e) = records[draw(len(records))], records[draw(len(records))]
    op = draw(5)
    if op == 0:                                      # delete a record
        return data[:a] + data[b:]
    if op == 1:                                      # repeat a record
        return data[:b] + data[a:b] + data[b:]
    if op == 2 and b <= c:                           # swap two records
        return data[:a] + data[c:e] + data[b:c] + data[a:b] + data[e:]
    if op == 3:                                      # another opcode
        return data[:a] + bytes([draw(256)]) + data[a + 1:]
    length = max(0, b - a - 9 + draw(17) - 8)        # a length off by -8 .. +8
    return data[:a + 1] + struct.pack('<Q', length) + data[a + 9:]


def _mutate_yaml(text: str, draw: Callable[[int], int]) -> str:
    info = yaml.safe_load(text)
    body = info['rosbag2_bagfile_information']
    paths = [(body, k) for k in body]
    for k in ('custom_data',):
        paths += [(body[k], j) for j in body[k]]
    for entry in body['topics_with_message_count']:
        paths += [(entry, 'message_count'), (entry['topic_metadata'], 'name'),
                  (entry['topic_metadata'], 'type')]
    parent, key = paths[draw(len(paths))]
    values = [None, 0, -1, 10, 99, '', 'x', [], {}, [''], '.', 'deployment_00000',
              '{"name": "goal2d"}', True, 2**70, 'zstd', 'file']
    if draw(4) == 0:
        del parent[key]
    else:
        parent[key] = values[draw(len(values))]
    return yaml.safe_dump(info)


def mutate_bag(bag: Path, kind: str, draw: Callable[[int], int]) -> None:
    """Damage `bag` in place; `draw(n)` picks an integer in [0, n) (hypothesis or numpy)."""
    if kind == 'yaml':
        meta = bag / 'metadata.yaml'
        meta.write_text(_mutate_yaml(meta.read_text(), draw))
        return
    mcap = next(bag.glob('*.mcap'))
    target = bag / 'metadata.yaml' if kind != 'record' and draw(8) == 0 else mcap
    data = target.read_bytes()
    at = draw(len(data))
    if kind == 'flip':
        data = data[:at] + bytes([data[at] ^ (1 << draw(8))]) + data[at + 1:]
    elif kind == 'truncate':
        data = data[:at]
    elif kind == 'insert':
        data = data[:at] + bytes(draw(256) for _ in range(1 + draw(16))) + data[at:]
    elif kind == 'delete':
        data = data[:at] + data[at + 1 + draw(16):]
    else:
        data = _mutate_records(data, draw)
    target.write_bytes(data)


def fuzz_outcome(archive: Path, clean: Deployments) -> tuple[str, str]:
    """('identical' | 'refused' | 'wrong' | 'crashed', detail) of reading a damaged archive.

    Refused means a BagError naming the bag, which the CLI turns into exit code 2.
    """
    from cospa_ros.bag_format import BagError, read_archive

    bag = archive / 'deployment_00000'
    try:
        data = read_archive(archive, cache=False, progress=False)
    except BagError as error:
        named = all(p.bag == bag for p in error.problems) and str(bag) in str(error)
        return ('refused' if named else 'wrong'), str(error)
    except Exception as error:  # noqa: BLE001 - what the fuzz test exists to find
        return 'crashed', f'{type(error).__name__}: {error}'
    same = data.deployment_ids == [0] and not data.salvaged and all(
        a.shape == b.shape and np.array_equal(a, b, equal_nan=True)
        for a, b in zip(data.deployments, clean, strict=True))
    return ('identical' if same else 'wrong'), 'read'
