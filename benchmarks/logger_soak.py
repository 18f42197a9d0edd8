"""Soak the logger node: state, command and reward at a fixed rate each, for a long time.

    .venv/bin/python benchmarks/logger_soak.py --seconds 600 --rates 500,700

For each rate (Hz per topic; 700 Hz x 3 topics is the >= 2 kHz case) it runs, inside its own
network namespace (loopback only), a logger node and a publisher process whose one timer sends
a JointState (12 joints, position/velocity/effort), a Float64MultiArray (12) and a Float64 per
tick inside one deployment (a late tick also sends the messages of the ticks rcl skipped).
Both sides wait for their matches (the publisher counts its subscriptions; the logger logs its
matched publishers) before the timed phase. It reports sent,
received, written and bag message counts per topic, the loss (sent - in bag) and the CPU time
of the logger and the publisher over the timed phase, as a fraction of one core, from
/proc/<pid>/stat. Results go to results/logger_soak.json.
"""
from __future__ import annotations

import argparse
import ast
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from netns import rerun_in_own_netns

REPO = Path(__file__).resolve().parents[1]
JOINTS = 12
TOPICS = ('/joint_states', '/commands', '/reward')
MATCH_TIMEOUT_S = 30.0


def publisher(rate: float, seconds: float) -> None:
    """The publisher process: match, wait for 'go' on stdin, publish, report JSON on stdout."""
    import rclpy
    from rclpy.clock import Clock, ClockType
    from rclpy.duration import Duration
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64, Float64MultiArray, String

    from cospa_ros.contract import DEPLOYMENT_END, DEPLOYMENT_START, EpisodeEvent

    rclpy.init()
    node = rclpy.create_node('soak_publisher')
    data_qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
    pubs = {'/joint_states': node.create_publisher(JointState, '/joint_states', data_qos),
            '/commands': node.create_publisher(Float64MultiArray, '/commands', data_qos),
            '/reward': node.create_publisher(Float64, '/reward', data_qos)}
    events = node.create_publisher(String, '/cospa/episode', QoSProfile(
        depth=100, reliability=ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.TRANSIENT_LOCAL))
    steady = Clock(clock_type=ClockType.STEADY_TIME)
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    deadline = time.monotonic() + MATCH_TIMEOUT_S
    while any(p.get_subscription_count() < 1 for p in [*pubs.values(), events]):
        if time.monotonic() > deadline:
            raise SystemExit('publisher: the logger never matched')
        executor.spin_once(timeout_sec=0.05)
    print('matched', flush=True)
    sys.stdin.readline()  # 'go': the logger has matched every publisher too
    names = [f'joint_{i}' for i in range(JOINTS)]
    events.publish(String(data=EpisodeEvent(DEPLOYMENT_START, 0, fields=(
        ('joint_names', names), ('task', {'name': 'soak'}))).to_json()))
    sent = dict.fromkeys(pubs, 0)
    state = JointState(name=names, position=[0.0] * JOINTS, velocity=[0.0] * JOINTS,
                       effort=[0.0] * JOINTS)
    command = Float64MultiArray(data=[0.0] * JOINTS)

    def send_one() -> None:
        k = sent['/joint_states']
        state.header.stamp = node.get_clock().now().to_msg()
        state.position = [k * 1e-3 + i for i in range(JOINTS)]
        state.effort = [-k * 1e-3 - i for i in range(JOINTS)]
        pubs['/joint_states'].publish(state)
        command.data = [k * 1e-4] * JOINTS
        pubs['/commands'].publish(command)
        pubs['/reward'].publish(Float64(data=float(k)))
        for topic in sent:
            sent[topic] += 1

    def tick() -> None:
        # rcl skips the ticks a late timer missed; send their messages too, so that the rate
        # offered is the one asked for (in bursts when the CPU is contended).
        due = min(int((time.monotonic() - t0) * rate) + 1, int(seconds * rate))
        for _ in range(due - sent['/joint_states']):
            send_one()

    print('started', flush=True)
    t0 = time.monotonic()
    timer = node.create_timer(1.0 / rate, tick, clock=steady)
    while time.monotonic() - t0 < seconds:
        executor.spin_once(timeout_sec=0.1)
    timer.cancel()
    elapsed = time.monotonic() - t0
    print('stopped', flush=True)
    events.publish(String(data=EpisodeEvent(DEPLOYMENT_END, 0,
                                            fields=(('episodes', 0),)).to_json()))
    for pub in [*pubs.values(), events]:  # a lost sample is resent only at a heartbeat
        pub.wait_for_all_acked(Duration(seconds=10))
    print(json.dumps({'sent': sent, 'seconds': elapsed}), flush=True)
    node.destroy_node()
    rclpy.try_shutdown()


def cpu_seconds(pid: int) -> float:
    """utime + stime of a process, from /proc/<pid>/stat."""
    fields = Path(f'/proc/{pid}/stat').read_text().rsplit(')', 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf('SC_CLK_TCK')


def _wait_for(predicate, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            raise RuntimeError(f'timed out waiting for {what}')
        time.sleep(0.05)


def bag_counts(bag: Path) -> dict[str, int]:
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    with AnyReader([bag], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        return {c.topic: c.msgcount for c in reader.connections}


def run_case(rate: float, seconds: float, work: Path) -> dict:
    """One soak at `rate` Hz per topic; the logger and the publisher are children of this one."""
    out_dir = work / f'rate_{rate:g}'
    log_path = work / f'logger_{rate:g}.log'
    with open(log_path, 'w') as log:
        logger = subprocess.Popen(
            [sys.executable, '-m', 'cospa_ros.logger_node', '--ros-args',
             '-p', f'output_dir:={out_dir}'], stdout=log, stderr=subprocess.STDOUT)
    pub = subprocess.Popen([sys.executable, __file__, '--role', 'publisher', '--rate', str(rate),
                            '--seconds', str(seconds)], stdin=subprocess.PIPE,
                           stdout=subprocess.PIPE, text=True)
    try:
        assert pub.stdout.readline().strip() == 'matched', 'publisher did not match'
        _wait_for(lambda: all(f'{t}: 1 publisher(s) matched' in log_path.read_text()
                              for t in (*TOPICS, '/cospa/episode')),
                  MATCH_TIMEOUT_S, 'the logger to match the publisher')
        pub.stdin.write('go\n')
        pub.stdin.flush()
        assert pub.stdout.readline().strip() == 'started'
        cpu0 = {'logger': cpu_seconds(logger.pid), 'publisher': cpu_seconds(pub.pid)}
        wall0 = time.monotonic()
        assert pub.stdout.readline().strip() == 'stopped'
        cpu1 = {'logger': cpu_seconds(logger.pid), 'publisher': cpu_seconds(pub.pid)}
        wall = time.monotonic() - wall0
        report = json.loads(pub.stdout.readline())
        pub.wait(timeout=30)
        bag = out_dir / 'deployment_00000'
        _wait_for(lambda: (bag / 'metadata.yaml').exists(), 30, 'the bag to close')
    finally:
        logger.send_signal(signal.SIGINT)
        logger_rc = logger.wait(timeout=30)
        if pub.poll() is None:
            pub.kill()
    summary = re.search(r'received (\{.*?\}), written (\{.*?\}), not recorded \(outside a '
                        r'deployment\) (\{.*?\})', log_path.read_text())
    received, written, unrecorded = (ast.literal_eval(g) for g in summary.groups())
    in_bag = bag_counts(bag)
    sent = report['sent']
    return {
        'rate_hz_per_topic': rate,
        'total_rate_hz_requested': rate * len(TOPICS),
        'seconds': report['seconds'],
        'achieved_hz_per_topic': sent['/joint_states'] / report['seconds'],
        'total_achieved_hz': sum(sent.values()) / report['seconds'],
        'sent': sent,
        'received': {t: received[t] for t in TOPICS},
        'written': {t: written[t] for t in TOPICS},
        'in_bag': {t: in_bag.get(t, 0) for t in TOPICS},
        'unrecorded': {t: unrecorded[t] for t in TOPICS},
        'lost': {t: sent[t] - in_bag.get(t, 0) for t in TOPICS},
        'bag_bytes': sum(f.stat().st_size for f in bag.iterdir()),
        'logger_cpu_fraction_of_one_core': (cpu1['logger'] - cpu0['logger']) / wall,
        'publisher_cpu_fraction_of_one_core': (cpu1['publisher'] - cpu0['publisher']) / wall,
        'logger_rc': logger_rc,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--seconds', type=float, default=600.0, help='timed phase per rate')
    parser.add_argument('--rates', default='500,700',
                        help='comma-separated rates, Hz per topic (3 topics each)')
    parser.add_argument('--out', type=Path, default=REPO / 'results' / 'logger_soak.json')
    parser.add_argument('--work', type=Path, help='keep the bags and logs here (default: temp)')
    parser.add_argument('--domain', type=int, default=61, help='ROS_DOMAIN_ID of the soak')
    parser.add_argument('--role', choices=('main', 'publisher'), default='main',
                        help=argparse.SUPPRESS)
    parser.add_argument('--rate', type=float, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.role == 'publisher':
        publisher(args.rate, args.seconds)
        return
    rerun_in_own_netns(args.domain)
    work = args.work or Path(tempfile.mkdtemp(prefix='logger_soak_'))
    work.mkdir(parents=True, exist_ok=True)
    try:
        cases = []
        for rate in (float(r) for r in args.rates.split(',')):
            case = run_case(rate, args.seconds, work)
            print(json.dumps(case), flush=True)
            cases.append(case)
    finally:
        if args.work is None:
            shutil.rmtree(work, ignore_errors=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    result = {'benchmark': 'logger_soak', 'cpus': os.cpu_count(), 'cases': cases,
              'command': ' '.join(sys.argv)}
    args.out.write_text(json.dumps(result, indent=2) + '\n')
    print(f'wrote {args.out}')


if __name__ == '__main__':
    main()
