"""Plain helpers of the bag and ROS tests: `from helpers import ...` (tests/ is on sys.path).

Fixtures live in conftest.py; everything here is an ordinary function or constant, so that no
test module imports another.
"""
from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import pytest
import yaml

from cospa_core.deployments import Deployments
from cospa_core.tasks import PointMassTask, task_to_dict
from cospa_ros.bag_format import write_deployments
from cospa_ros.bag_writer import DeploymentBagWriter

REPO = Path(__file__).resolve().parents[1]

Message = tuple[str, int, bytes]  # topic, receive time, CDR bytes


# -- ROS graphs in a network namespace -----------------------------------------------------------

def _can_unshare() -> bool:
    return subprocess.run(['unshare', '-n', 'true'], capture_output=True).returncode == 0


needs_netns = pytest.mark.skipif(not _can_unshare(), reason='needs `unshare -n` (root)')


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
    return subprocess.run(['unshare', '-n', 'sh', '-c', 'ip link set lo up && exec "$0" "$@"',
                           *argv], env=env, cwd=cwd, capture_output=True, text=True,
                          timeout=timeout)


def run_bags_cli(*args: object) -> subprocess.CompletedProcess:
    """`cospa_ros.bags_cli` in a real process: exit code and output as a user sees them."""
    return subprocess.run([sys.executable, '-m', 'cospa_ros.bags_cli', *map(str, args)],
                          cwd=REPO, capture_output=True, text=True, timeout=120)


# -- small archives ------------------------------------------------------------------------------

def small_task(task: PointMassTask, horizon: int = 5, episodes: int = 3) -> PointMassTask:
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
