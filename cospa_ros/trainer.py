"""`ros2 run cospa_ros trainer`: the offline trainer, as a ROS executable.

Training is offline work with no graph, so this is the `cospa train` command behind a ROS
entry point: ROS arguments (`--ros-args ...`) are accepted and ignored.
"""
from __future__ import annotations

import sys

from cospa_ros.cli.parser import main as cospa


def strip_ros_args(argv: list[str]) -> list[str]:
    """Drop a `--ros-args ... [--]` section, as rclpy.utilities.remove_ros_args would."""
    out, inside = [], False
    for arg in argv:
        if arg == '--ros-args':
            inside = True
        elif inside and arg == '--':
            inside = False
        elif not inside:
            out.append(arg)
    return out


def main(args: list[str] | None = None) -> int:
    argv = strip_ros_args(sys.argv[1:] if args is None else list(args))
    return cospa(['train', *argv])


if __name__ == '__main__':
    sys.exit(main())
