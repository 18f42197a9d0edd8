"""Record a dataset: the simulator, the policy node in behaviour mode and the logger.

`ros2 launch cospa_ros record.launch.py checkpoint:=DIR output_dir:=DIR`, with the parameters
of config/record.yaml; `cospa launch record` starts the same nodes without ROS launch.
"""
from cospa_ros.launcher import launch_description


def generate_launch_description():
    """Return the record bring-up."""
    return launch_description('record')
