"""The paper's point-mass tasks as a lockstep simulator node.

`ros2 run cospa_ros point_mass_sim --ros-args -p task:=goal2d -p deployments:=3`

Lockstep: the node publishes a state and steps only when the command for it has arrived, so a
run is deterministic and as fast as the graph allows. Per step it publishes /clock first, then
/reward r_t and the state s_{t+1} (sensor_msgs/JointState, header.stamp = sim time, names =
the task's joint names, position = observation), so that a node on sim time receives r_t and
s_{t+1} at the time of s_{t+1}. Episodes and deployments are announced on the episode topic as
the contract says; z follows the task's schedule and goes out with each episode_start
(simulation records the hidden parameter), unless `hidden_in_events` is false: then the
events carry no z, and a recorded archive holds none, as on a real robot. The simulation itself
is sim_nodes.lockstep.LockstepRun (ROS-free), compiled before the node spins.
"""
from __future__ import annotations

import dataclasses
import functools
from collections.abc import Iterable, Sequence

import numpy as np
import rclpy
from builtin_interfaces.msg import Time
from rclpy.clock import Clock, ClockType
from rclpy.duration import Duration
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rosgraph_msgs.msg import Clock as ClockMsg
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64, Float64MultiArray, String

from cospa_core.tasks import get_task
from cospa_ros.contract import (
    CLOCK_TOPIC,
    COMMANDS_TOPIC,
    EPISODE_TOPIC,
    JOINT_STATES_TOPIC,
    REWARD_TOPIC,
    EpisodeEvent,
)
from cospa_ros.node_runtime import DATA_QOS, EPISODE_QOS, declare_read_only, run_node
from sim_nodes.lockstep import LockstepRun, Output, Reward, SimTime, State

ACK_TIMEOUT = Duration(seconds=10)  # for the last messages to be acknowledged before exiting


def _stamp(time_ns: int) -> Time:
    return Time(sec=time_ns // 10**9, nanosec=time_ns % 10**9)


class SimPublishers:
    """The simulator's publishers on `node`; `publish` sends each output to its topic."""

    def __init__(self, node: Node, joint_names: Sequence[str]) -> None:
        # /clock is not a contract topic: only the latest time matters (rclpy's time source
        # subscribes best effort, depth 1).
        self.clock = node.create_publisher(ClockMsg, CLOCK_TOPIC, 10)
        self.reward = node.create_publisher(Float64, REWARD_TOPIC, DATA_QOS)
        self.state = node.create_publisher(JointState, JOINT_STATES_TOPIC, DATA_QOS)
        self.episode = node.create_publisher(String, EPISODE_TOPIC, EPISODE_QOS)
        self.joint_names = list(joint_names)

    def publish(self, outputs: Iterable[Output]) -> None:
        """Publish a LockstepRun's outputs in the order it returned them."""
        for output in outputs:
            match output:
                case SimTime(stamp_ns):
                    self.clock.publish(ClockMsg(clock=_stamp(stamp_ns)))
                case Reward(value):
                    self.reward.publish(Float64(data=value))
                case State(obs, stamp_ns):
                    msg = JointState(name=self.joint_names, position=obs.astype(float).tolist())
                    msg.header.stamp = _stamp(stamp_ns)
                    self.state.publish(msg)
                case EpisodeEvent():
                    self.episode.publish(String(data=output.to_json()))


class PointMassSimNode(Node):
    """Publishes the contract topics of a LockstepRun and feeds it the commands."""

    def __init__(self) -> None:
        super().__init__('point_mass_sim')
        param = functools.partial(declare_read_only, self)
        task = get_task(param('task', 'goal2d', 'goal1d, goal2d, wind2d or a task YAML path'))
        episodes = param('episodes', 0, 'episodes per deployment (0: the task\'s M)')
        horizon = param('horizon', 0, 'steps per episode (0: the task\'s H)')
        task = dataclasses.replace(task, episodes_per_deployment=episodes or
                                   task.episodes_per_deployment, horizon=horizon or task.horizon)
        self.run = LockstepRun(
            task, param('deployments', 1, 'deployments to run'),
            param('first_deployment', 0, 'id of the first deployment'),
            param('seed', 0, 'seed of the schedule phase and the initial states'),
            param('random_phase', False, 'draw the schedule phase per deployment'),
            round(param('step_period', 0.02, 'sim time per step, seconds') * 1e9),
            param('hidden_in_events', True, 'send z with each episode_start (false: record '
                  'no z, as on a real robot)'))
        self.wait_for = param('wait_for_subscribers', 1,
                              f'subscriptions {JOINT_STATES_TOPIC} must have (and a '
                              f'{COMMANDS_TOPIC} publisher) before the first deployment')
        self.start_delay = param('start_delay', 1.0,
                                 'seconds to wait after matching, for the far sides to match')
        self.exit_when_done = param('exit_when_done', True,
                                    'exit after the last deployment (else idle)')

        self.pubs = SimPublishers(self, task.joint_names)
        self.create_subscription(Float64MultiArray, COMMANDS_TOPIC, self._on_command, DATA_QOS)
        self.steady = Clock(clock_type=ClockType.STEADY_TIME)
        self.run.warm_up()
        self.matched_at = None
        self.start_timer = self.create_timer(0.1, self._try_start, clock=self.steady)
        self.get_logger().info(f'task {task.name}: {len(self.run.hidden)} deployment(s) of '
                               f'{task.episodes_per_deployment} x {task.horizon} steps; waiting '
                               f'for {self.wait_for} state subscriber(s) and a commander')

    def finished(self) -> bool:
        """True once the last deployment has ended and the node should exit."""
        return self.exit_when_done and self.run.done

    def wait_for_delivery(self) -> None:
        """Block until every subscriber acknowledged everything: a sample lost on the way is
        only resent at the next heartbeat, seconds later, and exiting first would lose it."""
        for pub in (self.pubs.episode, self.pubs.state, self.pubs.reward):
            pub.wait_for_all_acked(ACK_TIMEOUT)

    def _try_start(self) -> None:
        now = self.steady.now()
        if self.matched_at is None:
            if (self.pubs.state.get_subscription_count() >= self.wait_for and
                    self.count_publishers(COMMANDS_TOPIC) >= 1):
                self.matched_at = now
            return
        if (now - self.matched_at).nanoseconds >= self.start_delay * 1e9:
            self.start_timer.cancel()
            self.pubs.publish(self.run.begin())

    def _on_command(self, msg: Float64MultiArray) -> None:
        if not self.run.waiting:
            self.get_logger().warning('command while no state awaits one; ignored',
                                      throttle_duration_sec=1.0)
            return
        if len(msg.data) != self.run.task.act_dim:
            self.get_logger().warning(
                f'command of length {len(msg.data)}; expected {self.run.task.act_dim} '
                f'({", ".join(self.run.task.joint_names)}): ignored', throttle_duration_sec=1.0)
            return
        self.pubs.publish(self.run.command(np.asarray(msg.data)))
        if self.run.done:
            self.get_logger().info('last deployment done' +
                                   ('' if self.exit_when_done else '; idling'))


def spin_until_done(node: PointMassSimNode) -> None:
    """Spin until the last deployment has ended and every subscriber has all of it."""
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    while rclpy.ok() and not node.finished():
        executor.spin_once(timeout_sec=0.1)
    node.wait_for_delivery()


def main(args: list[str] | None = None) -> None:
    run_node(PointMassSimNode, args, spin=spin_until_done)


if __name__ == '__main__':
    main()
