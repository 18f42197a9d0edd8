"""A real robot with its own driver: the episode node, the logger and, with a checkpoint, the
policy node at the task's control rate.

`ros2 launch cospa_ros field.launch.py task:=NAME output_dir:=DIR [checkpoint:=DIR]`, with the
parameters of config/field.yaml; `cospa launch field` starts the same nodes without ROS launch.
"""
from cospa_ros.launcher import launch_description


def generate_launch_description():
    """Return the field bring-up."""
    return launch_description('field')
