"""The episode node: a real robot's episode events, which a simulator would publish itself.

`ros2 run cospa_ros episode_node --ros-args -p task:=ant_weight -p output_dir:=bags/field`

A robot's driver publishes its states and takes its commands, but no /cospa/episode events,
and without them the logger records nothing (docs/bag-format.md). This node publishes them for
one deployment, on the episode topic with the simulator's QoS (reliable, transient_local, so a
logger started late still gets the deployment_start), and exits when the deployment ends:

* once `wait_for_subscribers` (default 1: the logger) subscribe to the episode topic, and
  `start_delay` seconds later (default 2, for their state and command subscriptions to match
  too, so that the bag holds the states the first commands answer), `deployment_start`: the
  task (`task`: a built-in name or a task YAML path, with
  `horizon` and `episodes` replacing its H and M where given), its joint names,
  `timing: realtime`, and the deployment id: `deployment`, or else the next free id of the
  archive in `output_dir` (the logger's folder: one past its highest `deployment_NNNNN`); an id
  already taken there is refused at start;
* the episodes 0, 1, 2, ...: `episode_start`, then `episode_end` with `steps`, the commands
  counted on /commands while it was open (std_msgs/Float64MultiArray, by publication time, as
  the logger's bag orders them). The H-th command ends an episode in every mode, at the first
  /joint_states message published after it (the state it led to, which the reader's pairing
  rule needs to make it a transition; at once where no state has come, and after 1 s without
  one); a command that comes in between is counted in the episode too (the reader keeps the
  first H transitions). What else starts and ends one is the `mode`:
  - `count` (default): episode 0 starts at the first state after the deployment_start (so
    the bag holds the state its first command answers), each ends at its H-th command and the
    next starts at once, or at the first state `reset_seconds` later, while the robot resets
    (commands in the gap belong to no episode). Boundaries follow the commands, not a clock:
    without a commander the open episode waits, and a warning says so every 10 s;
  - `service`: std_srvs/Trigger services `~/start_episode` and `~/end_episode` (an operator,
    or a script that resets the robot); a call out of order (an end with no episode open, a
    start while one is, anything after the deployment's end) answers success=false with the
    reason, and changes nothing;
  - `reset_topic`: a std_msgs/Bool on `reset_topic` (default /reset; reliable): True, the
    robot is resetting, ends the open episode; False, it is ready, starts the next. Only a
    change of the value acts (the first value is one), so a driver may publish its state at
    any rate; after an episode ended at the horizon, the next starts at the next False that
    follows a True;
* `deployment_end` with `episodes`: after M episodes, on `~/end_deployment` (std_srvs/Trigger,
  in every mode), or on SIGINT / SIGTERM, each first ending an open episode.

Before it exits the node waits until every subscriber (the logger) has acknowledged its last
events, and exits 1, naming the topic, where one did not within 10 s. The first /joint_states
message is checked against the task's joints: a robot of other joints is warned of at once,
not when its bags are refused. The state machine and the id scan are
cospa_ros.episode_core (ROS-free). `cospa launch field` starts this node with the logger (and a
policy node); a robot whose driver publishes the events itself needs none of it.
"""
from __future__ import annotations

import functools
import time
from collections.abc import Callable

from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rclpy.serialization import deserialize_message
from sensor_msgs.msg import JointState
from std_msgs.msg import Bool, Float64MultiArray, String
from std_srvs.srv import Trigger

from cospa_core.tasks.registry import get_task, sized_task
from cospa_ros.contract import (
    COMMANDS_TOPIC,
    EPISODE_END,
    EPISODE_TOPIC,
    JOINT_STATES_TOPIC,
    MAX_DEPLOYMENT_ID,
    EpisodeEvent,
)
from cospa_ros.episode_core import (
    MODES,
    Answer,
    EpisodeRun,
    deployment_id,
    joint_names_problem,
)
from cospa_ros.node_runtime import (
    DATA_QOS,
    EPISODE_QOS,
    MAX_INT,
    ParameterError,
    declare_read_only,
    run_node,
    spin_until_stopped,
    wait_for_acks,
)

LINGER_S = 0.5        # spun after the deployment's end, so a service's answer goes out
IDLE_WARNING_S = 10.0  # count mode: an open episode without commands this long is warned of
RESET_QOS = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)


class EpisodeNode(Node):
    """Thin glue: commands, the reset signal, services and a timer drive an EpisodeRun, whose
    events go out on the episode topic."""

    def __init__(self) -> None:
        super().__init__('episode_node')
        param = functools.partial(declare_read_only, self)
        spec = param('task', '', 'the task the robot runs: goal1d, goal2d, wind2d, ant_weight, '
                     'ant_leg, ant_wear, barkour_weight, barkour_wear, or a task YAML path')
        if not spec:
            raise ParameterError('task: none given; pass -p task:=NAME, the task the robot '
                                 'runs (a built-in name or a task YAML path)')
        try:
            task = get_task(spec)
        except ValueError as error:
            raise ParameterError(f'task: {error}') from None
        task = sized_task(
            task, param('horizon', 0, 'steps (commands) per episode, H (0: the task\'s)',
                        value_range=(0, MAX_INT)),
            param('episodes', 0, 'episodes per deployment, M (0: the task\'s)',
                  value_range=(0, MAX_INT)))
        mode = param('mode', 'count', 'what starts and ends an episode: count (H commands), '
                     'service (~/start_episode, ~/end_episode) or reset_topic (a Bool)')
        if mode not in MODES:
            raise ParameterError(f'mode {mode!r} is not one of {", ".join(MODES)}')
        output_dir = param('output_dir', 'recorded_bags', 'the logger\'s archive folder, whose '
                           'bags give the next free deployment id')
        requested = param('deployment', -1, 'the deployment id (-1: the next free id in '
                          'output_dir)', value_range=(-1, MAX_DEPLOYMENT_ID))
        reset_seconds = param('reset_seconds', 0.0, 'count mode: seconds between an episode\'s '
                              'end and the next one\'s start, while the robot resets',
                              value_range=(0.0, 3600.0))
        reset_topic = param('reset_topic', '/reset', 'reset_topic mode: the std_msgs/Bool '
                            'topic, true while the robot resets')
        self.wait_for = param('wait_for_subscribers', 1, 'subscribers of the episode topic (the '
                              'logger) to wait for before the deployment starts',
                              value_range=(0, 100))
        self.start_delay = param('start_delay', 2.0, 'seconds after they matched before the '
                                 'deployment starts, for their state and command subscriptions '
                                 'to match too', value_range=(0.0, 60.0))
        try:
            deployment = deployment_id(output_dir, requested)
            self.run = EpisodeRun(task, deployment, mode, self.get_logger(),
                                  round(reset_seconds * 1e9))
        except ValueError as error:
            raise ParameterError(str(error)) from None
        self.delivered = True  # every subscriber acknowledged all (wait_for_delivery)
        self.pub = self.create_publisher(String, EPISODE_TOPIC, EPISODE_QOS)
        # Raw: a command is counted, never read.
        self.commands = self.create_subscription(Float64MultiArray, COMMANDS_TOPIC,
                                                 self._on_command, DATA_QOS, raw=True)
        self.create_subscription(JointState, JOINT_STATES_TOPIC, self._on_state, DATA_QOS,
                                 raw=True)
        self._joints_checked = False
        self.create_service(Trigger, '~/end_deployment', self._service(self.run.end_deployment))
        if mode == 'service':
            self.create_service(Trigger, '~/start_episode',
                                self._service(self.run.start_episode))
            self.create_service(Trigger, '~/end_episode', self._service(self.run.end_episode))
        if mode == 'reset_topic':
            self.create_subscription(Bool, reset_topic, self._on_reset, RESET_QOS)
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self.create_timer(0.02, lambda: self._publish(self.run.tick(time.time_ns())),
                          clock=steady)
        self._publishers_seen = -1
        self.create_timer(1.0, self._watch, clock=steady)
        how = {'count': f'each ends after {task.horizon} commands' + (
                   f', the next {reset_seconds:g} s later' if reset_seconds else ''),
               'service': f'~/start_episode and ~/end_episode (at most {task.horizon} steps)',
               'reset_topic': f'{reset_topic}: true ends an episode, false starts the next (at '
                              f'most {task.horizon} steps)'}[mode]
        self.get_logger().info(f'deployment {deployment} of task {task.name} '
                               f'({task.episodes_per_deployment} episodes; {how}), for the '
                               f'archive {output_dir}')
        self._matched_at: float | None = None
        self._start_timer = self.create_timer(0.05, self._try_begin, clock=steady)

    def _try_begin(self) -> None:
        """The deployment starts once `wait_for_subscribers` receive its events, and
        `start_delay` later: a logger that matched the episode topic but not yet the robot's
        states would lose the first states, and the first commands would have none."""
        now = time.monotonic()
        if self._matched_at is None:
            if self.pub.get_subscription_count() >= self.wait_for:
                self._matched_at = now
            return
        if now - self._matched_at >= self.start_delay:
            self._start_timer.cancel()
            self._publish(self.run.begin(time.time_ns()))

    def _publish(self, events: list[EpisodeEvent]) -> None:
        for event in events:
            self.pub.publish(String(data=event.to_json()))
            detail = (f': {event.get("steps")} steps' if event.event == EPISODE_END else
                      f' {event.episode}' if event.episode >= 0 else
                      f' {event.deployment}')
            self.get_logger().info(f'{event.event}{detail}')

    def _service(self, request: Callable[[int], tuple[Answer, list[EpisodeEvent]]]
                 ) -> Callable[[Trigger.Request, Trigger.Response], Trigger.Response]:
        """A Trigger callback of one of the run's requests: its events go out, then the
        answer."""
        def answer(_: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
            self._take_commands()
            result, events = request(time.time_ns())
            self._publish(events)
            response.success, response.message = result.success, result.message
            if not result.success:
                self.get_logger().warning(f'refused: {result.message}')
            return response
        return answer

    def _on_command(self, _: bytes, info: dict) -> None:
        self._publish(self.run.command(info['source_timestamp'], time.time_ns()))
        self._take_commands()

    def _take_commands(self) -> None:
        """Count every command waiting in the reader, before a request or a reset signal is
        acted on: the executor would take one, then the request, then the rest, and a command
        that came before an episode's end would be counted in the next."""
        sub = self.commands
        with sub.handle:
            while (taken := sub.handle.take_message(sub.msg_type, sub.raw)) is not None:
                self._publish(self.run.command(taken[1]['source_timestamp'], time.time_ns()))

    def _on_reset(self, msg: Bool) -> None:
        self._take_commands()
        self._publish(self.run.reset_signal(msg.data, time.time_ns()))

    def _on_state(self, data: bytes, info: dict) -> None:
        """A state: it may end an episode at its H-th command; the first one's joints are
        checked against the task's."""
        if not self._joints_checked:
            self._joints_checked = True
            names = deserialize_message(data, JointState).name
            if (problem := joint_names_problem(self.run.task, names)) is not None:
                self.get_logger().error(f'{JOINT_STATES_TOPIC}: {problem}')
        self._take_commands()  # a command published before the state counts first
        self._publish(self.run.state(info['source_timestamp'], time.time_ns()))

    def _watch(self) -> None:
        count = self.commands.get_publisher_count()
        if count != self._publishers_seen:
            self._publishers_seen = count
            self.get_logger().info(f'{COMMANDS_TOPIC}: {count} publisher(s) matched')
        run = self.run
        if run.mode == 'count' and run.idle_ns(time.time_ns()) > IDLE_WARNING_S * 1e9:
            self.get_logger().warning(
                f'episode {run.episodes - 1}: no command on {COMMANDS_TOPIC} for '
                f'{IDLE_WARNING_S:g} s ({run.steps} of {run.horizon} steps): the count mode '
                'cuts episodes at the commands; is the commander running?',
                throttle_duration_sec=IDLE_WARNING_S)

    def wait_for_delivery(self) -> None:
        """Block until every subscriber acknowledged every event (node_runtime.wait_for_acks)."""
        if not wait_for_acks(self, [self.pub], f'the end of deployment {self.run.deployment}'):
            self.delivered = False

    def close(self) -> int:
        """At exit: end the deployment where it is still running (SIGINT, SIGTERM), wait for
        the events' delivery; the exit status, 1 where a subscriber may lack them."""
        if not self.run.done:
            self.get_logger().info('stopping: ending the deployment')
            self._publish(self.run.end_deployment(time.time_ns())[1])
        self.wait_for_delivery()
        self.get_logger().info(self.run.summary())
        return 0 if self.delivered else 1


def spin_until_done(node: EpisodeNode) -> None:
    """Spin until the deployment has ended and LINGER_S after, so that the last messages go
    out; a signal stops it with the context up (close then publishes the end)."""
    spin_until_stopped(node, done=lambda: node.run.done)
    deadline = time.monotonic() + LINGER_S
    spin_until_stopped(node, done=lambda: time.monotonic() >= deadline, poll_s=0.05)


def main(args: list[str] | None = None) -> None:
    run_node(EpisodeNode, args, spin=spin_until_done, close=EpisodeNode.close,
             publish_at_close=True)


if __name__ == '__main__':
    main()
