"""The benchmarks' ROS graphs in a network namespace of their own: no DDS traffic leaves it."""
from __future__ import annotations

import os
import subprocess
import sys

MARK = 'COSPA_BENCHMARK_NETNS'


def rerun_in_own_netns(domain: int) -> None:
    """Re-run this script inside a new network namespace with only loopback up, on ROS domain
    `domain`, and exit with its status; return at once when already inside one."""
    if os.environ.get(MARK) == '1':
        return
    env = {**os.environ, MARK: '1', 'ROS_DOMAIN_ID': str(domain),
           'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST'}
    env.pop('ROS_LOCALHOST_ONLY', None)
    raise SystemExit(subprocess.call(['unshare', '-n', 'sh', '-c',
                                      'ip link set lo up && exec "$0" "$@"',
                                      sys.executable, *sys.argv], env=env))
