"""The two ends of benchmarks/policy_latency.py's graph besides the policy node: the client
(the robot, `--role client`) and the floor (a bare echo node, `--role echo`).
"""
from __future__ import annotations

import dataclasses
import gc
import json
import sys
import threading
import time

MATCH_TIMEOUT_S = 60.0
WARM_UP_EPISODES = 3
MAX_HORIZON = 100               # the client's episodes: min(H, this) steps


def states(task, rng):
    """An endless random walk of (position, velocity, odometry) within the task's reach; the
    velocity and odometry None where the task takes none, the base upright."""
    import numpy as np
    n = len(task.joint_names)
    x = rng.uniform(-2, 2, n)
    while True:
        velocity = rng.uniform(-1, 1, n) if task.needs_velocity else None
        odometry = (np.concatenate([[0, 0, 0.55, 0, 0, 0, 1], rng.uniform(-0.5, 0.5, 6)])
                    if task.needs_odometry else None)
        yield x, velocity, odometry
        x = np.clip(x + rng.uniform(-0.1, 0.1, n), -2, 2)


def client(task_name: str, rates: list[float], seconds: float) -> None:
    """The robot side: match, then whole episodes at each rate; on stdout, per rate, each
    command's latency and its hops (JSON), which the parent pools over rounds."""
    import numpy as np
    import rclpy
    from nav_msgs.msg import Odometry
    from rclpy.executors import SingleThreadedExecutor
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64, Float64MultiArray, Header, String

    from cospa_core.tasks.registry import get_task, task_to_dict
    from cospa_ros.contract import (
        COMMAND_STAMP_TOPIC,
        DEPLOYMENT_START,
        EPISODE_END,
        EPISODE_START,
        EpisodeEvent,
    )
    from cospa_ros.node_runtime import DATA_QOS, EPISODE_QOS
    from cospa_ros.observations import fill_odometry

    task = get_task(task_name)
    h = min(task.horizon, MAX_HORIZON)
    task = dataclasses.replace(task, horizon=h)
    rclpy.init()
    node = rclpy.create_node('latency_client')
    state_pub = node.create_publisher(JointState, '/joint_states', DATA_QOS)
    odom_pub = node.create_publisher(Odometry, '/odom', DATA_QOS)
    reward_pub = node.create_publisher(Float64, '/reward', DATA_QOS)
    event_pub = node.create_publisher(String, '/cospa/episode', EPISODE_QOS)
    # Per command: the callback's monotonic time, rmw's source (the node's publish) and
    # reception (the client's DDS reader) timestamps on the system clock, and its publication
    # sequence number. The command stamp the responder publishes after each command (with the
    # next number on its own writer) names the state it answers, so that a lost or extra
    # command cannot shift the pairing of the ones after it.
    received: list[tuple[int, int, int, int]] = []
    named: dict[int, int] = {}  # a command's publication sequence number -> its state's stamp
    node.create_subscription(
        Float64MultiArray, '/commands',
        lambda _, info: received.append((time.monotonic_ns(), info['source_timestamp'],
                                         info['received_timestamp'],
                                         info['publication_sequence_number'])), DATA_QOS)
    node.create_subscription(
        Header, COMMAND_STAMP_TOPIC,
        lambda m, info: named.__setitem__(info['publication_sequence_number'],
                                          m.stamp.sec * 10**9 + m.stamp.nanosec), DATA_QOS)
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    deadline = time.monotonic() + MATCH_TIMEOUT_S
    while (state_pub.get_subscription_count() < 1 or event_pub.get_subscription_count() < 1
           or node.count_publishers('/commands') < 1
           or node.count_publishers(COMMAND_STAMP_TOPIC) < 1
           or (task.needs_odometry and odom_pub.get_subscription_count() < 1)):
        if time.monotonic() > deadline:
            raise SystemExit('client: the policy node never matched')
        executor.spin_once(timeout_sec=0.05)
    spinner = threading.Thread(target=executor.spin, daemon=True)
    spinner.start()
    event_pub.publish(String(data=EpisodeEvent(DEPLOYMENT_START, 0, fields=(
        ('joint_names', list(task.joint_names)), ('task', task_to_dict(task)))).to_json()))
    names = list(task.joint_names)
    rng = np.random.default_rng(0)
    walk = states(task, rng)
    episode = 0

    def play(rate: float, episodes: int) -> list[tuple[int, int, int]]:
        """Publish whole episodes at `rate`; (publication time, state slot, header stamp) of
        each commanded state."""
        nonlocal episode
        period_ns = round(1e9 / rate)
        commanded, slot, t_next = [], 0, time.monotonic_ns()
        for _ in range(episodes):
            z = float(rng.choice([-1.0, 1.0]))
            event_pub.publish(String(data=EpisodeEvent(
                EPISODE_START, 0, episode, (('hidden', z),)).to_json()))
            for k in range(h + 1):
                x, velocity, odometry = next(walk)
                while (wait := t_next - time.monotonic_ns()) > 0:  # sleep, then spin briefly
                    time.sleep((wait - 300_000) / 1e9 if wait > 400_000 else 0)
                if k:
                    reward_pub.publish(Float64(data=-float(np.abs(x[0] - z))))
                msg = JointState(name=names, position=x.tolist(),
                                 velocity=[] if velocity is None else velocity.tolist())
                t, t_system = time.monotonic_ns(), time.time_ns()
                msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(t_system, 10**9)
                if odometry is not None:
                    odom = fill_odometry(Odometry(), odometry)
                    odom.header.stamp = msg.header.stamp
                    odom_pub.publish(odom)
                state_pub.publish(msg)
                if k < h:
                    commanded.append((t, slot, t_system))
                slot += 1
                t_next += period_ns
            event_pub.publish(String(data=EpisodeEvent(EPISODE_END, 0, episode,
                                                       (('steps', h),)).to_json()))
            episode += 1
        return commanded

    def settle(expected: int) -> list[tuple[int, int, int, int]]:
        """The commands' receptions of a phase, once `expected` arrived or 2 s passed."""
        deadline = time.monotonic() + 2.0
        while len(received) < expected and time.monotonic() < deadline:
            time.sleep(0.01)
        time.sleep(0.2)  # a late command still lands in its own phase
        commands = list(received)
        received.clear()
        return commands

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
        commands = settle(len(commanded))
        gc.enable()
        by_stamp = {stamp: (t, slot) for t, slot, stamp in commanded}
        # (state publication, its slot, its stamp, command receipt, source, reception)
        pairs = np.array([(*by_stamp[named[seq]], named[seq], t, source, reception)
                          for t, source, reception, seq in commands
                          if named.get(seq) in by_stamp], np.int64).reshape(-1, 6)
        latency = (pairs[:, 3] - pairs[:, 0]) / 1e6
        # The same latency in three hops: state -> the node's command publication, the
        # command's DDS delivery, the client's executor handing it to the callback.
        results[f'hz{rate:g}'] = {
            'latency_ms': latency.tolist(),
            'node_ms': ((pairs[:, 4] - pairs[:, 2]) / 1e6).tolist(),
            'delivery_ms': ((pairs[:, 5] - pairs[:, 4]) / 1e6).tolist(),
            'slots': (pairs[:, 1] % (h + 1)).tolist(),   # state 0 .. H-1
            'dropped': len(commanded) - len(set(pairs[:, 2].tolist())),
            'unpaired': len(commands) - len(pairs)}
        print(f'hz{rate:g}: {len(pairs)} of {len(commanded)} commanded states answered, p99 '
              f'{np.percentile(latency, 99):.2f} ms', file=sys.stderr, flush=True)
    print(json.dumps(results), flush=True)
    executor.shutdown(timeout_sec=1.0)
    spinner.join(timeout=5.0)  # a thread still in rclpy at exit aborts the process
    node.destroy_node()
    rclpy.try_shutdown()


def echo(task_name: str) -> None:
    """The floor: a bare rclpy node on the policy node's topics and QoS that answers each
    commanded state with its positions and its stamp, so that what rclpy and DDS cost on this
    machine is measured beside what the policy node costs."""
    import rclpy
    from nav_msgs.msg import Odometry
    from rclpy.executors import SingleThreadedExecutor
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64MultiArray, Header

    from cospa_core.tasks.registry import get_task
    from cospa_ros.contract import (
        COMMAND_STAMP_TOPIC,
        COMMANDS_TOPIC,
        EPISODE_START,
        JOINT_STATES_TOPIC,
        ODOMETRY_TOPIC,
    )
    from cospa_ros.node_runtime import DATA_QOS, run_node, subscribe_episode_events
    task = get_task(task_name)
    h = min(task.horizon, MAX_HORIZON)

    def make_node() -> rclpy.node.Node:
        node = rclpy.create_node('latency_echo')
        commands = node.create_publisher(Float64MultiArray, COMMANDS_TOPIC, DATA_QOS)
        stamps = node.create_publisher(Header, COMMAND_STAMP_TOPIC, DATA_QOS)
        step = [h]  # states since the episode started: s_H gets no command, as in lockstep

        def on_event(event) -> None:
            if event.event == EPISODE_START:
                step[0] = 0

        def on_state(msg: JointState) -> None:
            if step[0] < h:
                commands.publish(Float64MultiArray(data=list(msg.position)))
                stamps.publish(msg.header)
            step[0] += 1
        subscribe_episode_events(node, on_event)
        node.create_subscription(JointState, JOINT_STATES_TOPIC, on_state, DATA_QOS)
        if task.needs_odometry:  # the same messages as the node takes, left unread
            node.create_subscription(Odometry, ODOMETRY_TOPIC, lambda _: None, DATA_QOS)
        return node
    run_node(make_node, spin=lambda node: rclpy.spin(node, SingleThreadedExecutor()))
