"""The policy node's state timeout at a control rate, measured from outside over ROS.

    nice .venv/bin/python benchmarks/state_timeout.py [--checkpoint DIR] [--seconds 60]

Inside its own network namespace (loopback only) it starts `policy_node` at 50 Hz and then at
500 Hz with its default state timeout (3 control periods but at least 20 ms: 60 ms and 20 ms),
and plays a robot in this process: JointStates at the control rate from the main thread, the
commands taken by an executor on a thread of their own, each stamped on arrival (the client's
monotonic clock); the safe command is the task's.

Per rate:
* trip: `--trials` times for each way a stream fails - no states at all ("none"), states
  holding NaN ("nan"), states of other joint names ("names") - the valid stream stops, and
  the time from the last valid state's publication to the first safe command's arrival is
  measured (p50, max), with the last policy command's arrival after that state
  ("policy_after_last_valid_ms", max: how long the node kept commanding from it). Target:
  trip within max(3 periods, 20 ms) plus one period;
* clean: `--seconds` of a valid stream, and the safe commands that arrived during it
  ("false_trips", target 0), beside the longest gap between two of the client's own state
  publications (a gap longer than the timeout is a real one, and a trip then is right).

Without --checkpoint it trains a tiny COSPA checkpoint on random-command goal1d data first
(benchmarks/policy_latency.py's; the timeout does not depend on the policy). Results go to
results/state_timeout.json as {"hz50": {...}, "hz500": {...}, "task": ..., "conditions": ...}.
"""
from __future__ import annotations

import argparse
import gc
import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from netns import rerun_in_own_netns

REPO = Path(__file__).resolve().parents[1]
MATCH_TIMEOUT_S = 60.0
WARM_S = 2.0           # a valid stream before each trial (the node commands again)
FAILED_S = 0.4         # each trial's failed stream
KINDS = ('none', 'nan', 'names')


class Robot:
    """The client: publishes states, stamps the commands as they arrive."""

    def __init__(self, task: object) -> None:
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        from sensor_msgs.msg import JointState
        from std_msgs.msg import Float64MultiArray

        from cospa_ros.node_runtime import DATA_QOS

        self.JointState = JointState
        self.names = list(task.joint_names)
        self.safe = [float(v) for v in task.safe_command]
        rclpy.init()
        self.node = rclpy.create_node('state_timeout_robot')
        self.state_pub = self.node.create_publisher(JointState, '/joint_states', DATA_QOS)
        self.received: list[tuple[int, bool]] = []   # (arrival ns, is the safe command)
        self.command_sub = self.node.create_subscription(
            Float64MultiArray, '/commands',
            lambda m: self.received.append((time.monotonic_ns(), list(m.data) == self.safe)),
            DATA_QOS)
        self.executor = SingleThreadedExecutor()
        self.executor.add_node(self.node)
        self.spinner = threading.Thread(target=self.executor.spin, daemon=True)
        self.spinner.start()

    def wait_matched(self, matched: bool) -> None:
        """Until a policy node has matched both topics (or, `matched` false, none has)."""
        deadline = time.monotonic() + MATCH_TIMEOUT_S
        while ((self.state_pub.get_subscription_count() >= 1
                and self.command_sub.get_publisher_count() >= 1) != matched):
            if time.monotonic() > deadline:
                raise SystemExit(f'the policy node never {"" if matched else "un"}matched')
            time.sleep(0.05)

    def play(self, rate: float, seconds: float, kind: str = 'valid') -> list[int]:
        """States at `rate` for `seconds`: valid, or the failed stream `kind`; the publication
        times (ns) of those published."""
        period_ns, published = round(1e9 / rate), []
        t_next = time.monotonic_ns()
        end = t_next + round(seconds * 1e9)
        names = [f'q{i}' for i in range(len(self.names))] if kind == 'names' else self.names
        value = float('nan') if kind == 'nan' else 0.5
        while t_next < end:
            while (wait := t_next - time.monotonic_ns()) > 0:   # sleep, then spin briefly
                time.sleep((wait - 300_000) / 1e9 if wait > 400_000 else 0)
            if kind != 'none':
                self.state_pub.publish(self.JointState(name=names,
                                                       position=[value] * len(names)))
                published.append(time.monotonic_ns())
            t_next += period_ns
        return published

    def close(self) -> None:
        import rclpy
        self.executor.shutdown(timeout_sec=1.0)
        self.spinner.join(timeout=5.0)   # a thread still in rclpy at exit aborts the process
        self.node.destroy_node()
        rclpy.try_shutdown()


def measure(robot: Robot, rate: float, seconds: float, trials: int) -> dict:
    period_ms = 1e3 / rate
    from cospa_ros.policy_core import PolicySettings
    timeout_ms = 1e3 * PolicySettings(control_rate=rate).timeout   # the node's default
    robot.play(rate, WARM_S)                        # discovery settled, commanding
    gc.collect()
    gc.freeze()
    gc.disable()   # the instrument's own collections must not stop its stream
    try:
        robot.received.clear()
        clean = robot.play(rate, seconds)
        time.sleep(0.2)
        false_trips = sum(safe for t, safe in robot.received if t <= clean[-1])
        gaps_ms = [(b - a) / 1e6 for a, b in zip(clean, clean[1:], strict=False)]
        trips: dict[str, list[float]] = {k: [] for k in KINDS}
        kept: list[float] = []
        for _ in range(trials):
            for kind in KINDS:
                valid = robot.play(rate, WARM_S)
                robot.received.clear()
                robot.play(rate, FAILED_S, kind)
                last = valid[-1]
                safe = [t for t, s in robot.received if s and t > last]
                policy = [t for t, s in robot.received if not s and t > last]
                trips[kind].append((safe[0] - last) / 1e6 if safe else float('inf'))
                if policy:
                    kept.append((max(policy) - last) / 1e6)
    finally:
        gc.enable()

    def summary(values: list[float]) -> dict:
        ordered = sorted(values)
        return {'p50_ms': ordered[len(ordered) // 2], 'max_ms': ordered[-1], 'n': len(ordered)}
    return {'timeout_ms': timeout_ms, 'target_ms': timeout_ms + period_ms,
            'trip': {kind: summary(v) for kind, v in trips.items()},
            'policy_after_last_valid_ms': max(kept) if kept else 0.0,
            'clean_seconds': seconds, 'clean_states': len(clean), 'false_trips': false_trips,
            'longest_state_gap_ms': max(gaps_ms)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--checkpoint', type=Path, help='policy checkpoint (default: train a '
                        'tiny COSPA one on random-command goal1d data first)')
    parser.add_argument('--seconds', type=float, default=60.0, help='clean stream, per rate')
    parser.add_argument('--trials', type=int, default=5, help='trips per way to fail, per rate')
    parser.add_argument('--out', type=Path, default=REPO / 'results' / 'state_timeout.json')
    parser.add_argument('--domain', type=int, default=21, help='ROS_DOMAIN_ID of the run')
    args = parser.parse_args()
    rerun_in_own_netns(args.domain)
    conditions = (f'{" ".join(sys.argv)}, {time.strftime("%Y-%m-%d %H:%M")}, load average '
                  f'{os.getloadavg()[0]:.2f} at the start')
    work = Path(tempfile.mkdtemp(prefix='state_timeout_'))
    if args.checkpoint is None:
        from policy_latency import train_checkpoint
        args.checkpoint = train_checkpoint(work / 'cospa')
    from cospa_core.policy.deployed import load_policy
    task = load_policy(args.checkpoint).task
    robot = Robot(task)
    results = {'task': task.name}
    try:
        for rate in (50.0, 500.0):
            log = work / f'policy_{rate:g}.log'
            node = subprocess.Popen(
                [sys.executable, '-m', 'cospa_ros.policy_node', '--ros-args', '-p',
                 f'checkpoint:={args.checkpoint}', '-p', f'control_rate:={rate}'],
                stdout=open(log, 'w'), stderr=subprocess.STDOUT)
            try:
                robot.wait_matched(True)
                figures = measure(robot, rate, args.seconds, args.trials)
            finally:
                node.send_signal(signal.SIGINT)
                rc = node.wait(timeout=30)
            robot.wait_matched(False)
            results[f'hz{rate:g}'] = {**figures, 'policy_node_rc': rc}
            print(json.dumps({f'hz{rate:g}': results[f'hz{rate:g}']}), flush=True)
    finally:
        robot.close()
    results['conditions'] = conditions
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=2) + '\n')
    for rate in ('hz50', 'hz500'):
        r = results[rate]
        trips = ', '.join(f'{k} p50 {v["p50_ms"]:.1f} max {v["max_ms"]:.1f} ms'
                          for k, v in r['trip'].items())
        print(f'{rate}: timeout {r["timeout_ms"]:g} ms, target {r["target_ms"]:g} ms; trip '
              f'{trips}; policy commands up to {r["policy_after_last_valid_ms"]:.1f} ms after '
              f'the last valid state; {r["false_trips"]} false trip(s) in {r["clean_seconds"]:g}'
              f' s ({r["clean_states"]} states, longest gap {r["longest_state_gap_ms"]:.1f} ms)')
    print(f'wrote {args.out}')


if __name__ == '__main__':
    main()
