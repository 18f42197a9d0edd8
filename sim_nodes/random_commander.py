"""A commander for tests and demos: a uniformly random command for every state it receives.

`ros2 run cospa_ros random_commander --ros-args -p max_action:=0.1`

It answers /joint_states messages with one std_msgs/Float64MultiArray each on /commands, one
value per joint in the state's order (the forward_command_controller contract), which is what a
lockstep simulator waits for. An episode of H steps has H+1 states but only H commands, so it
leaves every (H+1)-th state unanswered, counting states from its start: it must be running
before the first state, and H comes from the `horizon` parameter or else from the latest
deployment_start event. Its parameters are read once, at start, and so are read-only.
"""
from __future__ import annotations

import numpy as np
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from cospa_ros.contract import (
    COMMANDS_TOPIC,
    DEPLOYMENT_START,
    JOINT_STATES_TOPIC,
    EpisodeEvent,
)
from cospa_ros.node_runtime import (
    DATA_QOS,
    MAX_INT,
    declare_read_only,
    run_node,
    subscribe_episode_events,
)


class RandomCommander(Node):
    """Publishes U(-max_action, max_action) per joint in answer to each state."""

    def __init__(self) -> None:
        super().__init__('random_commander')
        self.max_action = declare_read_only(
            self, 'max_action', 0.1, 'commands are uniform in [-max_action, max_action]',
            value_range=(0.0, 1e6))
        self.rng = np.random.default_rng(
            declare_read_only(self, 'seed', 0, 'seed of the command stream',
                              value_range=(0, MAX_INT)))
        self.horizon = declare_read_only(
            self, 'horizon', 0, 'steps per episode (0: from the deployment_start events)',
            value_range=(0, MAX_INT))
        self.horizon_from_events = not self.horizon
        self.command_subscribers = declare_read_only(
            self, 'command_subscribers', 1, f'subscriptions {COMMANDS_TOPIC} must have matched '
            'before a command goes out: the simulator, and 2 with a logger, whose bag would '
            'miss the commands sent before it matched', value_range=(1, 1000))
        self.states = 0
        self.pub = self.create_publisher(Float64MultiArray, COMMANDS_TOPIC, DATA_QOS)
        self.create_subscription(JointState, JOINT_STATES_TOPIC, self._on_state, DATA_QOS)
        subscribe_episode_events(self, self._on_event)
        # A command sent before this side has matched the simulator would be lost, and a
        # lockstep simulator would wait for it forever: hold it until the matches.
        self.pending: Float64MultiArray | None = None
        self.create_timer(0.05, self._flush, clock=Clock(clock_type=ClockType.STEADY_TIME))

    def _on_event(self, event: EpisodeEvent) -> None:
        if event.event == DEPLOYMENT_START and self.horizon_from_events:
            horizon = (event.get('task') or {}).get('horizon')
            self.horizon = horizon if isinstance(horizon, int) and horizon > 0 else 0

    def _on_state(self, msg: JointState) -> None:
        self.states += 1
        if self.horizon and self.states % (self.horizon + 1) == 0:
            return  # s_H: the episode is over, no command is due
        self.pending = Float64MultiArray(
            data=self.rng.uniform(-self.max_action, self.max_action, len(msg.name)).tolist())
        self._flush()

    def _flush(self) -> None:
        if (self.pending is not None and
                self.pub.get_subscription_count() >= self.command_subscribers):
            self.pub.publish(self.pending)
            self.pending = None


def main(args: list[str] | None = None) -> None:
    run_node(RandomCommander, args)


if __name__ == '__main__':
    main()
