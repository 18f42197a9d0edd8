"""The ROS side of cospa_ros: the bag format, message conversion, nodes and the CLI."""
