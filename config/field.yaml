# `cospa launch field` / `ros2 launch cospa_ros field.launch.py`: a real robot whose driver
# publishes /joint_states (and /odom for a floating base, /reward where it measures it) and
# takes /commands. The episode node publishes the episode events the robot does not, the
# logger records the deployment, and with --checkpoint the policy node drives at the task's
# control rate (otherwise the robot's own commander does).
# Pass the task and the archive directory on the command line (--task, --output-dir; launch:
# task:=NAME output_dir:=DIR checkpoint:=DIR); the task and the control rate are set there.
episode_node:
  ros__parameters:
    output_dir: bags/field         # the logger's: its bags give the next free deployment id
    mode: count                    # count: H commands an episode; or service, reset_topic
    reset_seconds: 0.0             # count: seconds between episodes, while the robot resets
    reset_topic: /reset            # reset_topic: std_msgs/Bool, true while the robot resets
policy_node:
  ros__parameters:
    mode: ''                       # the checkpoint's (behaviour records a dataset, cospa deploys)
    state_timeout: 0.0             # 0: 3 control periods (at least 20 ms) without a state,
                                   # then the safe command
    command_subscribers: 3         # the robot's driver, the logger and the episode node
logger_node:
  ros__parameters:
    output_dir: bags/field
