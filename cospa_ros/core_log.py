"""The logger the ROS-free cores write to, so that they run under a node or in a plain script."""
from __future__ import annotations

from typing import Protocol


class Log(Protocol):
    """The part of a logger the cores use: rclpy's node logger or a `logging.Logger`."""

    def info(self, message: str) -> object: ...
    def warning(self, message: str) -> object: ...
    def error(self, message: str) -> object: ...
