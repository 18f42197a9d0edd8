"""The policy node: drives a robot (or a simulator) with a trained checkpoint.

`ros2 run cospa_ros policy_node --ros-args -p checkpoint:=runs/mine/checkpoints/cospa`

A managed (lifecycle) node, as ros2_control's controllers are, and thin glue over its ROS-free
core, `cospa_ros.policy_core`: the parameters are its `PARAMETERS`, and `configure_controller`
returns the controller of the mode (`cospa_ros.policy_modes`), which holds every rule
(lockstep counting, odometry pairing, context, watchdog, drift alarm):

* configure: load and check the checkpoint (a refusal is one error line; with `autostart`
  the process then exits with code 2), compile the policy, prime the context from
  `context_bag`, create the topics;
* activate: command (in lockstep, a state already waiting is answered at once);
* deactivate: publish the safe command once, then publish no commands (the robot holds);
  states are still counted, so that lockstep stays in step;
* cleanup / shutdown: stop the context worker and remove the topics;
* SIGINT or SIGTERM while commanding: the safe command once, as a deactivate, then exit 0.

With `autostart` (default true) the node configures and activates itself, so a plain
`ros2 run` drives at once; otherwise (under a lifecycle manager) drive it through its
`change_state` service, which refuses a transition its state does not offer (success false).

Topics: subscribes to the contract's /joint_states, /reward and /cospa/episode (and, for a
floating base, /odom: each JointState is paired with the Odometry stamped nearest to it, within
`odom_tolerance`, and waits for it if it comes later): reliable in lockstep (a lost state would
stall the simulator), at a control rate best effort, which matches any driver. It publishes
/commands (std_msgs/Float64MultiArray in the checkpoint's joint order; remap it onto a
ros2_control command topic: `-r /commands:=/forward_position_controller/commands`), right after
each command /cospa/command_stamp (std_msgs/Header: the header.stamp of the JointState it was
computed from, zero for the safe command), so that a bag pairs each command with its state,
/cospa/predicted_code and /cospa/episode_return for monitoring, and /diagnostics: one
DiagnosticStatus whose message is "ok", or the conditions that hold ("inactive", "stale
state", "drift alarm", "no context yet"). With `control_rate` 0 it answers each state
(lockstep); otherwise a timer on the node clock (sim time under `use_sim_time`) commands from
the latest state, and the watchdog runs on the steady clock.

Safety (rules and the why of each default: `cospa_ros.policy_safety`): `state_timeout` (0: 0.5 s
in lockstep, at a control rate 3 periods but at least 20 ms; a dropped state is no state);
`blend_periods` (0: no blend-in at activation, nor after a stale spell); `rate_limit` (0: none);
`max_tilt` (0: off; a floating base's roll or pitch past it latches the safe command); an
e-stop, std_msgs/Bool True on /cospa/estop (best effort: any publisher matches) or a
std_srvs/Trigger call of the /cospa/estop service, latches it too (until deactivate and
activate, or cleanup and configure); `period_tolerance` (4 ms: a warning when states come at
another period than the task's). /diagnostics adds "e-stop: ..." and "tilt cutoff: ..."
(ERROR), "invalid state: <reason>" and "bad stamps: <unstamped | not increasing>" (WARN), and
the forward pass's p50 and p99.

`backend` picks the per-step forward pass: 'jax' (default; the checkpoint's arrays in NumPy) or
'onnx' (ONNX Runtime on the graph `cospa export` writes, built at configure:
cospa_core.policy.onnx_backend; the checkpoint, and COSPA's encoder and predictor on the context
worker, still load JAX). With `code_only` (and a `control_rate`) the node commands nothing: it
has no /commands, /cospa/command_stamp or /cospa/estop (its latch would stop nothing), refuses
`blend_periods`, `rate_limit` and `max_tilt`, and publishes each episode's code on
/cospa/predicted_code at the episode's start (`cospa_ros.code_only`), for an external controller
that runs the exported graph (docs/ros2_control.md).
"""
from __future__ import annotations

import gc
import sys
import time

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from nav_msgs.msg import Odometry
from rclpy.clock import Clock, ClockType
from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn
from sensor_msgs.msg import JointState
from std_msgs.msg import Bool, Float64, Float64MultiArray, Header
from std_srvs.srv import Trigger

from cospa_ros.code_only import EpisodeCodes
from cospa_ros.contract import (
    COMMAND_STAMP_TOPIC,
    COMMANDS_TOPIC,
    DIAGNOSTICS_TOPIC,
    EPISODE_RETURN_TOPIC,
    ESTOP_TOPIC,
    JOINT_STATES_TOPIC,
    ODOMETRY_TOPIC,
    PREDICTED_CODE_TOPIC,
    REWARD_TOPIC,
    EpisodeEvent,
)
from cospa_ros.node_runtime import (
    ACK_TIMEOUT,
    BEST_EFFORT_QOS,
    DATA_QOS,
    declare_read_only,
    logged_matches,
    logged_transition,
    run_node,
    spin_until_stopped,
    stop_requested,
    subscribe_episode_events,
)
from cospa_ros.observations import odometry_values
from cospa_ros.policy_controller import PolicyController
from cospa_ros.policy_core import PARAMETERS, ConfigureError, PolicySettings, configure_controller
from cospa_ros.user_cache import use_compilation_cache

DIAGNOSTICS_PERIOD = 1.0   # seconds between diagnostics (and at once on a change)
FLUSH_PERIOD = 0.05        # commands held until /commands has a subscriber are retried
LEVELS = {'e-stop': DiagnosticStatus.ERROR, 'tilt cutoff': DiagnosticStatus.ERROR,
          'invalid state': DiagnosticStatus.WARN, 'bad stamps': DiagnosticStatus.WARN,
          'stale state': DiagnosticStatus.ERROR,
          'drift alarm': DiagnosticStatus.WARN, 'no context yet': DiagnosticStatus.WARN,
          'inactive': DiagnosticStatus.OK}


def _stamp_ns(msg: JointState | Odometry) -> int:
    return msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec


class PolicyNode(LifecycleNode):
    """Callbacks over a PolicyController; the parameters are read once, at configure."""

    def __init__(self) -> None:
        super().__init__('policy_node')
        for name, default, description, value_range in PARAMETERS:
            declare_read_only(self, name, default, description, value_range)
        declare_read_only(self, 'autostart', True, 'configure and activate at start')
        self.controller: PolicyController | None = None
        self._unsent: list[tuple[Float64MultiArray, Header]] = []  # a command and its stamp
        self._awaited_subscribers = 1  # matches of /commands the next command waits for
        self._last_conditions: list[str] | None = None
        self._steady = Clock(clock_type=ClockType.STEADY_TIME)

    # -- transitions -----------------------------------------------------------------------

    @logged_transition
    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        try:
            self._configure()
        except ConfigureError as error:
            self.get_logger().error(str(error))
            return TransitionCallbackReturn.FAILURE
        # What exists now (the checkpoint, the compiled programs) stays out of the garbage
        # collector's reach, so that its pauses stay short while the node commands.
        gc.collect()
        gc.freeze()
        return TransitionCallbackReturn.SUCCESS

    @logged_transition
    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        result = super().on_activate(state)  # enables the command publisher
        self._publish(self.controller.activate(time.monotonic_ns()))
        doing = (f'publishing its codes on {PREDICTED_CODE_TOPIC} (code only)' if self.codes
                 else f'commanding {COMMANDS_TOPIC}')
        self.get_logger().info(f'active: {self.controller.policy.method} policy {doing}')
        self._diagnose()
        return result

    @logged_transition
    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._publish(command := self.controller.deactivate())
        self._unsent.clear()  # not sent by now: never replayed after the next activate
        self.get_logger().info('inactive: ' + ('published the safe command; holding' if command
                                               is not None else 'the deployment has ended'))
        self._diagnose()
        return super().on_deactivate(state)

    @logged_transition
    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._teardown()
        return TransitionCallbackReturn.SUCCESS

    @logged_transition
    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._send_safe_command()
        self._teardown()
        return TransitionCallbackReturn.SUCCESS

    def on_error(self, state: LifecycleState) -> TransitionCallbackReturn:
        """A transition raised: stop commanding and release everything (back to
        unconfigured), where rclpy's default would leave the command publisher enabled."""
        self._send_safe_command()
        self._teardown()
        return TransitionCallbackReturn.SUCCESS

    def _configure(self) -> None:
        settings = PolicySettings.from_values(
            {name: self.get_parameter(name).value for name, *_ in PARAMETERS})
        self.controller = configure_controller(settings, self.get_logger())
        self.codes = EpisodeCodes(self.controller) if settings.code_only else None
        self.command_pub = self.stamp_pub = None
        if self.codes is None:  # code only: no command topics; events go through EpisodeCodes
            self.command_pub = self.create_lifecycle_publisher(
                Float64MultiArray, COMMANDS_TOPIC, DATA_QOS,
                event_callbacks=logged_matches(self, COMMANDS_TOPIC))
            self.stamp_pub = self.create_lifecycle_publisher(Header, COMMAND_STAMP_TOPIC, DATA_QOS)
        self._awaited_subscribers = settings.command_subscribers  # until the first command
        self.code_pub = self.create_publisher(
            Float64MultiArray, PREDICTED_CODE_TOPIC, 10,
            event_callbacks=logged_matches(self, PREDICTED_CODE_TOPIC))
        self.return_pub = self.create_publisher(Float64, EPISODE_RETURN_TOPIC, 10)
        self.diagnostics_pub = self.create_publisher(DiagnosticArray, DIAGNOSTICS_TOPIC, 10)
        state_qos = DATA_QOS if self.controller.lockstep else BEST_EFFORT_QOS
        self._policy_subscriptions = [
            subscribe_episode_events(self, self.controller.on_event if self.codes is None
                                     else self._on_code_event),
            self.create_subscription(Float64, REWARD_TOPIC, self._on_reward, DATA_QOS),
            self.create_subscription(JointState, JOINT_STATES_TOPIC, self._on_state, state_qos)]
        if self.controller.task.needs_odometry:
            self._policy_subscriptions.append(self.create_subscription(
                Odometry, ODOMETRY_TOPIC, self._on_odometry, state_qos))
        self._estop_service = None
        if self.codes is None:  # code only: the external controller is the one to stop
            self._policy_subscriptions.append(self.create_subscription(
                Bool, ESTOP_TOPIC, self._on_estop, BEST_EFFORT_QOS))
            self._estop_service = self.create_service(Trigger, ESTOP_TOPIC, self._on_estop_call)
        self._deadline = self.create_timer(settings.timeout, self._on_deadline, clock=self._steady,
                                           autostart=False)  # armed by each valid state
        self._policy_timers = [self._deadline, self.create_timer(
            settings.watchdog_period, self._on_watchdog, clock=self._steady),
            self.create_timer(DIAGNOSTICS_PERIOD, self._diagnose, clock=self._steady),
            self.create_timer(FLUSH_PERIOD, self._flush, clock=self._steady)]
        if settings.control_rate:
            self._policy_timers.append(self.create_timer(1.0 / settings.control_rate,
                                                         self._on_tick))

    def _teardown(self) -> None:
        self._unsent.clear()
        if self.controller is None:
            return
        for timer in self._policy_timers:
            self.destroy_timer(timer)
        for subscription in self._policy_subscriptions:
            self.destroy_subscription(subscription)
        if self._estop_service is not None:
            self.destroy_service(self._estop_service)
        for publisher in filter(None, (self.command_pub, self.stamp_pub)):  # none: code only
            self.destroy_lifecycle_publisher(publisher)
        for publisher in (self.code_pub, self.return_pub, self.diagnostics_pub):
            self.destroy_publisher(publisher)
        self.controller.close()
        self.controller = None
        gc.unfreeze()  # the released checkpoint is collectable again

    def close_at_exit(self) -> None:
        """At exit (SIGINT, SIGTERM): a commanding node sends the safe command once and waits
        for its delivery, as a deactivate would; then the context worker finishes."""
        if self.controller is None:
            return
        self._send_safe_command()
        self.controller.close()

    def _send_safe_command(self) -> None:
        """An active node's last command, waited for until delivered (or ACK_TIMEOUT: Fast
        DDS acknowledges a lone sample at its writer's next heartbeat, 1.3 to 1.6 s measured)."""
        if self.controller is None or not self.controller.active or self.command_pub is None:
            return
        command = self.controller.deactivate()
        if command is None:  # nothing awaits one: a lockstep deployment has ended
            return
        self._publish(command)
        if self._unsent or not self.command_pub.wait_for_all_acked(ACK_TIMEOUT):
            self.get_logger().warning(f'the safe command may not have reached {COMMANDS_TOPIC}: '
                                      f'no subscriber acknowledged it within '
                                      f'{ACK_TIMEOUT.nanoseconds / 1e9:g} s')

    # -- callbacks -------------------------------------------------------------------------

    def _on_state(self, msg: JointState) -> None:
        taken = self.controller.valid_states
        self._publish(self.controller.on_joint_state(msg.name, msg.position, msg.velocity,
                                                     time.monotonic_ns(), _stamp_ns(msg)))
        self._rearm(taken)

    def _on_odometry(self, msg: Odometry) -> None:
        taken = self.controller.valid_states
        self._publish(self.controller.on_odometry(_stamp_ns(msg), odometry_values(msg),
                                                  time.monotonic_ns()))
        self._rearm(taken)

    def _rearm(self, taken: int) -> None:
        """A valid state taken (`taken` counted them before) re-arms the one-shot deadline."""
        if self.controller.valid_states != taken:
            self._deadline.reset()
        self._report()

    def _on_deadline(self) -> None:
        self._deadline.cancel()  # one-shot: the next valid state re-arms it
        self._on_watchdog()

    def _on_code_event(self, event: EpisodeEvent) -> None:
        """Code only: an episode_start's code goes out at once where it is ready."""
        self.codes.on_event(event)
        self._report()

    def _on_estop(self, msg: Bool) -> None:
        if msg.data:
            self._publish(self.controller.estop(ESTOP_TOPIC))
            self._diagnose()

    def _on_estop_call(self, request: Trigger.Request, response: Trigger.Response
                       ) -> Trigger.Response:
        self._publish(self.controller.estop(f'the {ESTOP_TOPIC} service'))
        self._diagnose()
        response.success, response.message = True, self.controller.latch.reason
        return response

    def _on_reward(self, msg: Float64) -> None:
        self.controller.on_reward(msg.data)

    def _on_tick(self) -> None:
        self._publish(self.controller.tick(time.monotonic_ns()))

    def _on_watchdog(self) -> None:
        now = time.monotonic_ns()
        self._publish(self.controller.watchdog(now))
        self._report()
        if self.controller.status(now, timing=False).conditions != self._last_conditions:
            self._diagnose()

    # -- outputs ---------------------------------------------------------------------------

    def _publish(self, command: np.ndarray | None) -> None:
        """Publish a command, or hold it until /commands has a subscriber (at first,
        `command_subscribers`): a command sent before the match is lost, and a lockstep
        simulator would wait for it forever."""
        if command is None or self.command_pub is None:  # code only: nothing is sent
            return
        stamp = Header()
        stamp.stamp.sec, stamp.stamp.nanosec = divmod(self.controller.command_stamp_ns, 10**9)
        sent = (Float64MultiArray(data=command.tolist()), stamp)
        # In lockstep each command answers one state, in order; at a control rate only the
        # latest one holds, and a backlog would reach the robot as a burst of stale commands.
        self._unsent = [*self._unsent, sent] if self.controller.lockstep else [sent]
        self._flush()

    def _flush(self) -> None:
        if not self._unsent:
            return
        matched = self.command_pub.get_subscription_count()
        if matched < self._awaited_subscribers:
            self.get_logger().warning(
                f'holding commands: {COMMANDS_TOPIC} has {matched} of the '
                f'{self._awaited_subscribers} subscription(s) command_subscribers asks for',
                throttle_duration_sec=5.0, skip_first=True)
            return
        self._awaited_subscribers = 1  # then any subscriber will do: a logger may stop
        for msg, stamp in self._unsent:
            self.command_pub.publish(msg)
            self.stamp_pub.publish(stamp)
        self._unsent.clear()

    def _report(self) -> None:
        for report in self.controller.take_reports():
            self.return_pub.publish(Float64(data=report.episode_return))
            if report.next_input is not None and self.codes is None:
                self.code_pub.publish(Float64MultiArray(
                    data=np.asarray(report.next_input, float).tolist()))
        if self.codes is not None and (code := self.codes.take()) is not None:
            self.code_pub.publish(Float64MultiArray(data=code.tolist()))

    def _diagnose(self) -> None:
        status = self.controller.status(time.monotonic_ns())
        conditions = status.conditions
        self._last_conditions = conditions
        policy = self.controller.policy
        values = status.values(policy.method, policy.task.needs_odometry,
                               policy.drift_threshold if status.needs_context else None)
        diagnostic = DiagnosticStatus(
            level=max((LEVELS[c.split(':')[0]] for c in conditions),
                      default=DiagnosticStatus.OK),
            name=f'{self.get_name()}: policy', message=', '.join(conditions) or 'ok',
            hardware_id=self.get_parameter('checkpoint').value,
            values=[KeyValue(key=k, value=str(v)) for k, v in values.items()])
        array = DiagnosticArray(status=[diagnostic])
        array.header.stamp = self.get_clock().now().to_msg()
        self.diagnostics_pub.publish(array)


# While the context worker encodes in Python, the executor's thread waits for the GIL up to the
# switch interval (5 ms by default, 2.5 periods at 500 Hz): a shorter one bounds a command's wait.
GIL_SWITCH_INTERVAL_S = 0.0005


def spin(node: PolicyNode) -> None:
    """With autostart, configure (exit 2 if refused) and, unless a stop came meanwhile, activate;
    then spin until a signal stops it, the context still up."""
    if node.get_parameter('autostart').value:
        if node.trigger_configure() != TransitionCallbackReturn.SUCCESS:
            raise SystemExit(2)
        if not stop_requested() and node.trigger_activate() != TransitionCallbackReturn.SUCCESS:
            raise SystemExit(2)
    sys.setswitchinterval(GIL_SWITCH_INTERVAL_S)
    # Not rclpy.experimental.EventsExecutor: in the Jazzy 7.1.6 wheel it holds the GIL while
    # it waits, so the context worker never runs and SIGTERM goes unhandled.
    spin_until_stopped(node)


def main(args: list[str] | None = None) -> None:
    use_compilation_cache()  # the encoder and predictor compile once per machine, not per start
    run_node(PolicyNode, args, spin=spin, close=PolicyNode.close_at_exit, publish_at_close=True)


if __name__ == '__main__':
    main()
