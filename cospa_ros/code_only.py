"""The policy node's code-only mode, ROS-free: each episode's code, once, at its start.

With `code_only` the node commands nothing. An external controller does: ros2_control's ONNX
policy controller running the graph `cospa export` writes (docs/ros2_control.md), which holds
the whole step but for one input, COSPA's code of the episode, computed from the episodes
before it. The node gives it that code on /cospa/predicted_code.

The controller underneath runs as at a control rate: it takes the states and the episode
events, computes at each tick the command the policy would send (not published: ros2_control
puts its commands on no topic, so this is the same policy, with the same code, on the same
states), pairs them into the episode's transitions by the pairing rule, and its context worker
encodes each finished episode and predicts the next code, as when the node commands itself.

`EpisodeCodes` says when a code is due: at each `episode_start`, once the worker has returned
every episode handed to it. The episode that just ended is handed over at that very event, so
its successor's code comes a few milliseconds (the encoding) after the start; an external
controller holds the previous code meanwhile, as the node's own commands do. One code per
episode, whatever the worker's timing: a start whose code was not out yet when the next start
came gives way to it.
"""
from __future__ import annotations

import numpy as np

from cospa_ros.contract import EPISODE_START, EpisodeEvent
from cospa_ros.policy_controller import PolicyController


class EpisodeCodes:
    """The episode events into the controller, and each episode's code out, once."""

    def __init__(self, controller: PolicyController) -> None:
        self.controller = controller
        self._due = False    # an episode started whose code is not out yet

    def on_event(self, event: EpisodeEvent) -> None:
        """What the controller takes from the events; an episode_start makes a code due."""
        self.controller.on_event(event)
        if event.event == EPISODE_START:
            self._due = True

    def take(self) -> np.ndarray | None:
        """The code of the episode underway when it is due and the worker is done, else None.
        Call it after the controller adopted the worker's results (`take_reports`)."""
        if not self._due or self.controller.encoding:
            return None
        self._due = False
        return np.asarray(self.controller.episode_input(), np.float64)
