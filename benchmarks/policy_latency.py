"""The policy node's state -> command latency at 50 Hz and 500 Hz, across episode boundaries.

    nice .venv/bin/python benchmarks/policy_latency.py [--checkpoint DIR] [--seconds 60]

Inside its own network namespace (loopback only) it starts `policy_node` (cospa mode,
lockstep: one command per state, none for s_H) and a client process, an rclpy node that plays
a robot: per episode an `episode_start` event, H+1 JointStates at a fixed rate from a
dedicated thread (r_k published just before s_{k+1}, as the simulator does), then
`episode_end`. So every episode boundary makes the node encode the episode and predict the
next code on its worker thread while it keeps commanding. The client's executor thread
stamps each command as it arrives; the k-th command answers the k-th commanded state (the
contract topics are reliable and ordered). The client freezes its heap and turns its garbage
collector off while a rate plays, so that its own collections (20-50 ms over JAX's modules)
do not count as the node's latency.

Per rate, over `--seconds` of whole episodes:
* latency: command receipt - state publication (the client's monotonic clock): p50, p99, max;
* dropped: commanded states (H per episode) that got no command by 2 s after the last state;
* longest_gap_periods (500 Hz): the longest gap in the node's command stream as it published
  it (rmw's source timestamps), in control periods, with the state stream's own spacing taken
  out: 1 + max over consecutive commands of the growth of the state -> publication latency,
  divided by the period. longest_gap_periods_received is the same on the client's receipt
  times, which adds the delivery and the client's own stalls. Either is 1 for a stream that
  keeps pace with the states and counts s_H's slot (no command due) as no gap; a command held
  back by encoding or prediction raises it.
Targets (issue 7): p99 <= 2 ms at 50 Hz; 0 dropped at 500 Hz; longest gap <= 2 periods.

Then the same client plays against the floor: a bare rclpy node on the same topics and QoS
that answers each commanded state with its positions (`--role echo`). "floor" holds its
figures, and "over_floor" the node's p99 and longest gap as ratios of the floor's, measured in
the same run: what rclpy and DDS cost on this machine, apart from what the node adds.

It also runs the node's controller (cospa_ros.policy_modes.LockstepController) in this process
on the same state stream at 500 Hz, with no ROS: "controller" in the results is what the
node's own work (observation, forward pass, context hand-off) costs per state.

Without --checkpoint it first trains a tiny COSPA checkpoint on random-command goal1d
deployments (latency does not depend on how good the policy is). Results go to
results/policy_latency.json as {"<task>": {"hz50": {...}, "hz500": {...}, "floor": {"hz50",
"hz500"}, "over_floor": {...}, "controller": {...}}, "conditions": "..."}; "conditions" says
when it ran and the load average at the start.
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
WARM_UP_EPISODES = 3


def train_checkpoint(out: Path) -> Path:
    """A one-seed COSPA checkpoint at the tiny budget, from random-command goal1d data."""
    import jax
    import numpy as np

    from cospa_core.policy.deployed import save_policy_checkpoint
    from cospa_core.sim.point_mass import rollout
    from cospa_core.tasks.registry import get_task
    from cospa_core.tasks.schedules import sample_hidden_parameters
    from cospa_core.training.configs import default_config
    from cospa_core.training.pipeline import fit

    task = get_task('goal1d')
    config = default_config(task, 'tiny', n_deployments=40, seeds=1)
    hidden = sample_hidden_parameters(jax.random.key(1), task.schedule, 40,
                                      task.episodes_per_deployment, False)
    d = rollout(task, lambda obs, _, key: jax.random.uniform(key, (1,), minval=-0.1,
                                                             maxval=0.1),
                jax.random.key(2), hidden).to_numpy()
    d = d._replace(hidden=np.full_like(d.hidden, np.nan))
    results, _ = fit(task, d, config, ('cospa',), jax.random.key(0), progress=False)
    return save_policy_checkpoint(out, task, config, results['cospa'], [0])


def controller_cost(checkpoint: Path, rate: float, seconds: float) -> dict:
    """The controller's time per state, in this process, with its context worker running."""
    import logging

    import numpy as np

    from cospa_core.policy.deployed import load_policy
    from cospa_ros.policy_modes import LockstepController

    policy = load_policy(checkpoint)
    policy.warm_up()
    task, h = policy.task, policy.task.horizon
    controller = LockstepController(policy, logging.getLogger('latency'), state_timeout=30.0)
    controller.activate(time.monotonic_ns())
    names, rng, cost = list(task.joint_names), np.random.default_rng(0), []
    t_next = time.perf_counter()
    for _ in range(max(1, round(seconds * rate / (h + 1)))):
        x = rng.uniform(-2, 2, task.obs_dim)
        for k in range(h + 1):
            while time.perf_counter() < t_next:
                pass
            t_next += 1 / rate
            start = time.perf_counter()
            if k:
                controller.on_reward(-1.0)
            controller.on_state(names, x.tolist(), None, time.monotonic_ns())
            controller.take_reports()
            cost.append(time.perf_counter() - start)
            x = np.clip(x + rng.uniform(-0.1, 0.1, task.obs_dim), -2, 2)
    controller.close()
    cost_ms = np.array(cost) * 1e3
    return {'p50_ms': float(np.percentile(cost_ms, 50)),
            'p99_ms': float(np.percentile(cost_ms, 99)), 'max_ms': float(cost_ms.max())}


def client(task_name: str, rates: list[float], seconds: float) -> None:
    """The robot side: match, then whole episodes at each rate; JSON figures on stdout."""
    import numpy as np
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64, Float64MultiArray, String

    from cospa_core.tasks.registry import get_task, task_to_dict
    from cospa_ros.contract import DEPLOYMENT_START, EPISODE_END, EPISODE_START, EpisodeEvent
    from cospa_ros.node_runtime import DATA_QOS, EPISODE_QOS

    task = get_task(task_name)
    h = task.horizon
    rclpy.init()
    node = rclpy.create_node('latency_client')
    state_pub = node.create_publisher(JointState, '/joint_states', DATA_QOS)
    reward_pub = node.create_publisher(Float64, '/reward', DATA_QOS)
    event_pub = node.create_publisher(String, '/cospa/episode', EPISODE_QOS)
    # Per command: the callback's monotonic time, and rmw's source (the node's publish) and
    # reception (the client's DDS reader) timestamps, on the system clock.
    received: list[tuple[int, int, int]] = []
    node.create_subscription(
        Float64MultiArray, '/commands',
        lambda _, info: received.append((time.monotonic_ns(), info['source_timestamp'],
                                         info['received_timestamp'])), DATA_QOS)
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    deadline = time.monotonic() + MATCH_TIMEOUT_S
    while (state_pub.get_subscription_count() < 1 or event_pub.get_subscription_count() < 1
           or node.count_publishers('/commands') < 1):
        if time.monotonic() > deadline:
            raise SystemExit('client: the policy node never matched')
        executor.spin_once(timeout_sec=0.05)
    spinner = threading.Thread(target=executor.spin, daemon=True)
    spinner.start()
    event_pub.publish(String(data=EpisodeEvent(DEPLOYMENT_START, 0, fields=(
        ('joint_names', list(task.joint_names)), ('task', task_to_dict(task)))).to_json()))
    names = list(task.joint_names)
    rng = np.random.default_rng(0)
    episode = 0

    def play(rate: float, episodes: int) -> list[tuple[int, int]]:
        """Publish whole episodes at `rate`; (publication time, state slot) of each commanded
        state."""
        nonlocal episode
        period_ns = round(1e9 / rate)
        commanded, slot, t_next = [], 0, time.monotonic_ns()
        for _ in range(episodes):
            z = float(rng.choice([-1.0, 1.0]))
            event_pub.publish(String(data=EpisodeEvent(
                EPISODE_START, 0, episode, (('hidden', z),)).to_json()))
            x = rng.uniform(-2, 2, task.obs_dim)
            for k in range(h + 1):
                while (wait := t_next - time.monotonic_ns()) > 0:  # sleep, then spin briefly
                    time.sleep((wait - 300_000) / 1e9 if wait > 400_000 else 0)
                if k:
                    reward_pub.publish(Float64(data=-float(np.abs(x[0] - z))))
                msg = JointState(name=names, position=x.tolist())
                t, t_system = time.monotonic_ns(), time.time_ns()
                state_pub.publish(msg)
                if k < h:
                    commanded.append((t, slot, t_system))
                x = np.clip(x + rng.uniform(-0.1, 0.1, task.obs_dim), -2, 2)
                slot += 1
                t_next += period_ns
            event_pub.publish(String(data=EpisodeEvent(EPISODE_END, 0, episode,
                                                       (('steps', h),)).to_json()))
            episode += 1
        return commanded

    def settle(expected: int) -> list[tuple[int, int, int]]:
        """The command stamps of a phase, once `expected` arrived or 2 s passed."""
        deadline = time.monotonic() + 2.0
        while len(received) < expected and time.monotonic() < deadline:
            time.sleep(0.01)
        time.sleep(0.2)  # a late command still lands in its own phase
        stamps = list(received)
        received.clear()
        return stamps

    settle(len(play(50.0, WARM_UP_EPISODES)))  # discovery, the first encodings, predictions
    # The instrument must not stall what it measures: a full collection over this process's
    # heap (JAX's modules and the stamps kept) takes 20-50 ms. So what exists now is frozen,
    # and the collector is off while a rate plays (its garbage is bounded by the phase).
    gc.collect()
    gc.freeze()
    results = {}
    for rate in rates:
        episodes = max(1, round(seconds * rate / (h + 1)))
        gc.disable()
        commanded = play(rate, episodes)
        stamps = settle(len(commanded))
        gc.enable()
        n = min(len(stamps), len(commanded))
        latency = np.array([stamps[i][0] - commanded[i][0] for i in range(n)]) / 1e6
        # The same latency in three hops: state -> the node's command publication, the
        # command's DDS delivery, the client's executor handing it to the callback.
        node_ms = np.array([stamps[i][1] - commanded[i][2] for i in range(n)]) / 1e6
        delivery_ms = np.array([stamps[i][2] - stamps[i][1] for i in range(n)]) / 1e6
        period_ms = 1e3 / rate
        figures = {'p50_ms': float(np.percentile(latency, 50)),
                   'p99_ms': float(np.percentile(latency, 99)),
                   'max_ms': float(latency.max()),
                   'dropped': len(commanded) - len(stamps),
                   'hops_ms': {name: {'p50': float(np.percentile(v, 50)),
                                      'p99': float(np.percentile(v, 99))}
                               for name, v in (('to_command_publication', node_ms),
                                               ('command_delivery', delivery_ms),
                                               ('client_dispatch',
                                                latency - node_ms - delivery_ms))}}
        worst = int(latency.argmax())  # which hop the slowest command lost its time in
        figures['worst_hops_ms'] = {'to_command_publication': float(node_ms[worst]),
                                    'command_delivery': float(delivery_ms[worst]),
                                    'client_dispatch': float(latency[worst] - node_ms[worst]
                                                             - delivery_ms[worst])}
        if rate >= 500:
            # The node's command stream, as it published it; and as this client received it,
            # which adds the delivery and this process's own stalls.
            figures['longest_gap_periods'] = float(1 + np.diff(node_ms).max() / period_ms)
            figures['longest_gap_periods_received'] = float(1 + np.diff(latency).max()
                                                            / period_ms)
            # Where in the episode (state 0 .. H) the 8 largest gaps ended: after the last
            # state is where the context worker encodes.
            slots = np.array([commanded[i][1] for i in range(n)]) % (h + 1)
            figures['largest_gaps_at_state'] = slots[np.argsort(np.diff(node_ms))[-8:] + 1].tolist()
        figures.update(states=episodes * (h + 1), commands=len(stamps),
                       achieved_hz=float(1e9 * (episodes * (h + 1) - 1) /
                                         (commanded[-1][0] - commanded[0][0])))
        results[f'hz{rate:g}'] = figures
        print(json.dumps({f'hz{rate:g}': figures}), file=sys.stderr, flush=True)
    print(json.dumps(results), flush=True)
    executor.shutdown(timeout_sec=1.0)
    spinner.join(timeout=5.0)  # a thread still in rclpy at exit aborts the process
    node.destroy_node()
    rclpy.try_shutdown()


def echo(task_name: str) -> None:
    """The floor: a bare rclpy node on the policy node's topics and QoS that answers each
    commanded state with its positions, so that what rclpy and DDS cost on this machine is
    measured beside what the policy node costs."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64MultiArray

    from cospa_core.tasks.registry import get_task
    from cospa_ros.contract import COMMANDS_TOPIC, EPISODE_START, JOINT_STATES_TOPIC
    from cospa_ros.node_runtime import DATA_QOS, run_node, subscribe_episode_events
    h = get_task(task_name).horizon

    def make_node() -> rclpy.node.Node:
        node = rclpy.create_node('latency_echo')
        commands = node.create_publisher(Float64MultiArray, COMMANDS_TOPIC, DATA_QOS)
        step = [h]  # states since the episode started: s_H gets no command, as in lockstep

        def on_event(event) -> None:
            if event.event == EPISODE_START:
                step[0] = 0

        def on_state(msg: JointState) -> None:
            if step[0] < h:
                commands.publish(Float64MultiArray(data=list(msg.position)))
            step[0] += 1
        subscribe_episode_events(node, on_event)
        node.create_subscription(JointState, JOINT_STATES_TOPIC, on_state, DATA_QOS)
        return node
    run_node(make_node, spin=lambda node: rclpy.spin(node, SingleThreadedExecutor()))


def measure(responder: list[str], task: str, seconds: float, log: Path) -> tuple[dict, int]:
    """Start `responder` (the policy node, or the echo), play the client against it, stop it
    with SIGINT: the client's figures per rate, and the responder's exit code."""
    process = subprocess.Popen(responder, stdout=open(log, 'w'), stderr=subprocess.STDOUT)
    try:
        out = subprocess.run([sys.executable, __file__, '--role', 'client', '--task', task,
                              '--seconds', str(seconds)], capture_output=True, text=True,
                             timeout=seconds * 4 + 300)
    finally:
        process.send_signal(signal.SIGINT)
        rc = process.wait(timeout=30)
    sys.stderr.write(out.stderr)
    if out.returncode != 0:
        raise SystemExit(f'client failed ({out.returncode}); responder log: {log}')
    figures = json.loads(out.stdout.strip().splitlines()[-1])
    return {k: {m: v for m, v in f.items() if m in (
        'p50_ms', 'p99_ms', 'max_ms', 'dropped', 'longest_gap_periods',
        'longest_gap_periods_received', 'largest_gaps_at_state', 'hops_ms', 'worst_hops_ms')}
        for k, f in figures.items()}, rc


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--checkpoint', type=Path, help='COSPA checkpoint (default: train a '
                        'tiny one on random-command goal1d data first)')
    parser.add_argument('--seconds', type=float, default=60.0, help='per rate')
    parser.add_argument('--out', type=Path, default=REPO / 'results' / 'policy_latency.json')
    parser.add_argument('--domain', type=int, default=62, help='ROS_DOMAIN_ID of the run')
    parser.add_argument('--role', choices=('main', 'client', 'echo'), default='main',
                        help=argparse.SUPPRESS)
    parser.add_argument('--task', default='goal1d', help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.role == 'client':
        client(args.task, [50.0, 500.0], args.seconds)
        return
    if args.role == 'echo':
        echo(args.task)
        return
    rerun_in_own_netns(args.domain)
    conditions = (f'{" ".join(sys.argv)}, {time.strftime("%Y-%m-%d %H:%M")}, load average '
                  f'{os.getloadavg()[0]:.2f} at the start')
    work = Path(tempfile.mkdtemp(prefix='policy_latency_'))
    checkpoint = args.checkpoint or train_checkpoint(work / 'cospa')
    from cospa_core.policy.deployed import load_policy
    task = load_policy(checkpoint).task.name
    shown, policy_rc = measure(
        [sys.executable, '-m', 'cospa_ros.policy_node', '--ros-args', '-p',
         f'checkpoint:={checkpoint}', '-p', 'state_timeout:=30.0'], task, args.seconds,
        work / 'policy.log')
    shown['floor'], _ = measure([sys.executable, __file__, '--role', 'echo', '--task', task],
                                task, args.seconds, work / 'echo.log')
    shown['over_floor'] = {
        'hz50_p99': shown['hz50']['p99_ms'] / shown['floor']['hz50']['p99_ms'],
        'hz500_p99': shown['hz500']['p99_ms'] / shown['floor']['hz500']['p99_ms'],
        'hz500_longest_gap': (shown['hz500']['longest_gap_periods']
                              / shown['floor']['hz500']['longest_gap_periods'])}
    print('the floor (a bare echo node): ' + json.dumps(
        {rate: {k: f[k] for k in ('p50_ms', 'p99_ms', 'max_ms', 'dropped')}
         for rate, f in shown['floor'].items()}))
    print(f'policy node over the floor: {json.dumps(shown["over_floor"])}')
    shown['controller'] = controller_cost(checkpoint, 500.0, min(args.seconds, 20.0))
    print(f'controller alone: {json.dumps(shown["controller"])}')
    results = json.loads(args.out.read_text()) if args.out.exists() else {}
    results[task] = shown
    results['conditions'] = conditions
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=2) + '\n')
    print(json.dumps({k: shown[k] for k in ('hz50', 'hz500')}, indent=1))
    print(f'policy node exit {policy_rc}; wrote {args.out}')


if __name__ == '__main__':
    main()
