"""Deploy: the simulator, the policy node in cospa mode and the logger.

`ros2 launch cospa_ros deploy.launch.py checkpoint:=DIR output_dir:=DIR`, with the parameters
of config/deploy.yaml; `cospa launch deploy` starts the same nodes without ROS launch.
"""
from cospa_ros.launcher import launch_description


def generate_launch_description():
    """Return the deploy bring-up."""
    return launch_description('deploy')
