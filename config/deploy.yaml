# `cospa launch deploy` / `ros2 launch cospa_ros deploy.launch.py`: a trained COSPA policy drives
# the lockstep simulator from its own context while the logger records its deployments (the
# archive for the next round of `cospa train --bags A --bags B`).
# Pass the checkpoint (<run>/checkpoints/cospa) and the archive directory on the command line.
sim_node:
  ros__parameters:
    task: goal1d
    deployments: 5
    seed: 0
    hidden_in_events: false
    wait_for_subscribers: 2
    start_delay: 2.0
policy_node:
  ros__parameters:
    checkpoint: runs/latest/checkpoints/cospa
    mode: cospa
    state_timeout: 2.0
    command_subscribers: 2       # the simulator and the logger, before the first command
logger_node:
  ros__parameters:
    output_dir: bags/deployed
