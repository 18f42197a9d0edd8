"""The paper's point-mass tasks as a lockstep simulator node.

`ros2 run cospa_ros point_mass_sim --ros-args -p task:=goal2d -p deployments:=3`

Lockstep: the node publishes a state and steps only when the command for it has arrived, so a
run is deterministic and as fast as the graph allows. Per step it publishes /clock first, then
/reward r_t and the state s_{t+1} (sensor_msgs/JointState, header.stamp = sim time, names =
the task's joint names, position = observation), so that a node on sim time receives r_t and
s_{t+1} at the time of s_{t+1}. Episodes and deployments are announced on the episode topic as
the contract says; z follows the task's schedule and goes out with each episode_start
(simulation records the hidden parameter), unless `hidden_in_events` is false: then the
events carry no z, and a recorded archive holds none, as on a real robot. The stepping is
cospa_core's own PointMassTask.step/reset, jitted and compiled before the node spins.
"""
from __future__ import annotations

import dataclasses
from collections.abc import Iterator

import jax
import numpy as np
import rclpy
from builtin_interfaces.msg import Time
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.clock import Clock, ClockType
from rclpy.duration import Duration
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rosgraph_msgs.msg import Clock as ClockMsg
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64, Float64MultiArray, String

from cospa_core.schedules import sample_hidden_parameters
from cospa_core.tasks import PointMassTask, get_task, task_to_dict
from cospa_ros.contract import (
    CLOCK_TOPIC,
    COMMANDS_TOPIC,
    DEPLOYMENT_END,
    DEPLOYMENT_START,
    EPISODE_END,
    EPISODE_START,
    EPISODE_TOPIC,
    JOINT_STATES_TOPIC,
    REWARD_TOPIC,
    EpisodeEvent,
)
from cospa_ros.node_runtime import DATA_QOS, EPISODE_QOS, run_node

ACK_TIMEOUT = Duration(seconds=10)  # for the last messages to be acknowledged before exiting


class LockstepRun:
    """Deployments of episodes of steps, one command at a time; ROS-free.

    `begin()` and `command(action)` return what to publish, in order: ('event', EpisodeEvent),
    ('reward', float) and ('state', (obs, stamp_ns)); each reward is followed by the state of
    its step. Sim time advances by `step_ns` with each state. With `hidden_in_events` false,
    the events do not reveal z (`hidden` stays the schedule's truth, for tests).
    """

    def __init__(self, task: PointMassTask, deployments: int, first_deployment: int = 0,
                 seed: int = 0, random_phase: bool = False, step_ns: int = 20_000_000,
                 hidden_in_events: bool = True) -> None:
        self.task = task
        self.first_deployment = first_deployment
        self.step_ns = step_ns
        self.hidden_in_events = hidden_in_events
        hidden_key, self._reset_key = jax.random.split(jax.random.PRNGKey(seed))
        self.hidden = np.asarray(sample_hidden_parameters(
            hidden_key, task.schedule, deployments, task.episodes_per_deployment, random_phase))
        self._step = jax.jit(task.step)
        self._reset = jax.jit(task.reset)
        self.deployment = self.episode = self.t = 0
        self.obs = np.zeros(task.obs_dim, np.float32)
        self.time_ns = 0
        self.waiting = False  # a state is out and its command is awaited
        self.done = False

    def warm_up(self) -> None:
        """Compile step and reset now, not on the first command."""
        z = self.hidden[0, 0]
        obs = self._reset(self._reset_key, z)
        jax.block_until_ready(self._step(obs, np.zeros(self.task.act_dim, np.float32), z))

    def begin(self) -> list[tuple[str, object]]:
        """Start the first deployment."""
        return list(self._start_deployment())

    def command(self, action: np.ndarray) -> list[tuple[str, object]]:
        """Step with the awaited command; then the next state, episode or deployment."""
        return list(self._command(action))

    def _command(self, action: np.ndarray) -> Iterator[tuple[str, object]]:
        z = self.hidden[self.deployment, self.episode]
        obs, reward = self._step(self.obs, np.asarray(action, np.float32), z)
        self.obs, self.t, self.waiting = np.asarray(obs), self.t + 1, False
        yield 'reward', float(reward)
        yield self._state()
        if self.t < self.task.horizon:
            self.waiting = True
            return
        yield 'event', self._event(EPISODE_END, self.episode, steps=self.t)
        if self.episode + 1 < self.task.episodes_per_deployment:
            yield from self._start_episode(self.episode + 1)
            return
        yield 'event', self._event(DEPLOYMENT_END, episodes=self.episode + 1)
        if self.deployment + 1 < len(self.hidden):
            self.deployment += 1
            yield from self._start_deployment()
        else:
            self.done = True

    def _start_deployment(self) -> Iterator[tuple[str, object]]:
        yield 'event', self._event(DEPLOYMENT_START, task=task_to_dict(self.task),
                                   joint_names=list(self.task.joint_names),
                                   hidden_recorded=self.hidden_in_events)
        yield from self._start_episode(0)

    def _start_episode(self, episode: int) -> Iterator[tuple[str, object]]:
        self.episode, self.t = episode, 0
        z = self.hidden[self.deployment, episode]
        key = jax.random.fold_in(jax.random.fold_in(self._reset_key, self.deployment), episode)
        self.obs = np.asarray(self._reset(key, z))
        fields = {'hidden': float(z)} if self.hidden_in_events else {}
        yield 'event', self._event(EPISODE_START, episode, **fields)
        yield self._state()
        self.waiting = True

    def _state(self) -> tuple[str, object]:
        self.time_ns += self.step_ns
        return 'state', (self.obs, self.time_ns)

    def _event(self, name: str, episode: int = -1, **fields: object) -> EpisodeEvent:
        return EpisodeEvent(name, self.first_deployment + self.deployment, episode,
                            tuple(sorted(fields.items())))


class PointMassSimNode(Node):
    """Publishes the contract topics of a LockstepRun and feeds it the commands."""

    def __init__(self) -> None:
        super().__init__('point_mass_sim')

        def param(name: str, default: object, description: str) -> object:
            return self.declare_parameter(name, default, ParameterDescriptor(
                description=description, read_only=True)).value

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

        self.state_pub = self.create_publisher(JointState, JOINT_STATES_TOPIC, DATA_QOS)
        self.reward_pub = self.create_publisher(Float64, REWARD_TOPIC, DATA_QOS)
        # Not a contract topic: only the latest time matters (rclpy's time source subscribes
        # best effort, depth 1).
        self.clock_pub = self.create_publisher(ClockMsg, CLOCK_TOPIC, 10)
        self.episode_pub = self.create_publisher(String, EPISODE_TOPIC, EPISODE_QOS)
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
        for pub in (self.episode_pub, self.state_pub, self.reward_pub):
            pub.wait_for_all_acked(ACK_TIMEOUT)

    def _try_start(self) -> None:
        now = self.steady.now()
        if self.matched_at is None:
            if (self.state_pub.get_subscription_count() >= self.wait_for and
                    self.count_publishers(COMMANDS_TOPIC) >= 1):
                self.matched_at = now
            return
        if (now - self.matched_at).nanoseconds >= self.start_delay * 1e9:
            self.start_timer.cancel()
            self._publish(self.run.begin())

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
        self._publish(self.run.command(np.asarray(msg.data)))
        if self.run.done:
            self.get_logger().info('last deployment done' +
                                   ('' if self.exit_when_done else '; idling'))

    def _publish(self, outputs: list[tuple[str, object]]) -> None:
        """Publish in order, except that a reward waits for its state's /clock."""
        reward = None
        for kind, value in outputs:
            if kind == 'event':
                self.episode_pub.publish(String(data=value.to_json()))
            elif kind == 'reward':
                reward = value
            else:
                obs, stamp_ns = value
                stamp = Time(sec=stamp_ns // 10**9, nanosec=stamp_ns % 10**9)
                self.clock_pub.publish(ClockMsg(clock=stamp))
                if reward is not None:
                    self.reward_pub.publish(Float64(data=reward))
                    reward = None
                msg = JointState(name=list(self.run.task.joint_names),
                                 position=obs.astype(float).tolist())
                msg.header.stamp = stamp
                self.state_pub.publish(msg)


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
