# `cospa launch record` / `ros2 launch cospa_ros record.launch.py`: the behaviour policy drives
# the lockstep simulator and the logger records a dataset, with no z (as on a robot).
# Pass the behaviour checkpoint (`cospa behaviour --out DIR`) and the archive directory on the
# command line (--checkpoint, --output-dir; launch: checkpoint:=DIR output_dir:=DIR).
sim_node:
  ros__parameters:
    task: goal1d
    deployments: 20
    seed: 0
    hidden_in_events: false      # record no z, as a robot would
    wait_for_subscribers: 2      # the policy node and the logger
    start_delay: 2.0             # seconds after matching, for both far sides to match
policy_node:
  ros__parameters:
    checkpoint: runs/behaviour
    mode: behaviour              # refuses any other checkpoint
    state_timeout: 2.0           # must exceed the simulator's longest step (lockstep)
    command_subscribers: 2       # the simulator and the logger, before the first command
logger_node:
  ros__parameters:
    output_dir: bags/recorded
