# A robot of your own, with no Python: a 12-joint quadruped with a floating base (Go1-style
# joint names). Copy this file for your robot and change what differs.
#
#   cospa bags task config/quadruped.yaml          # the JSON a bag names the task by
#   cospa bags validate my_archive/ --task config/quadruped.yaml
#   cospa train --bags my_archive/ --out runs/mine # an archive recorded on the robot
#   ros2 run cospa_ros policy_node --ros-args -p checkpoint:=runs/mine/checkpoints/cospa \
#       -p control_rate:=50.0     # 1 / control_dt: a robot is commanded at its trained rate
#
# Every field is checked when the file is read; a wrong one is named in the error.
# The robot publishes sensor_msgs/JointState on /joint_states (the joints below, in this order,
# with velocities where observed), nav_msgs/Odometry on /odom (floating_base: true), and takes
# std_msgs/Float64MultiArray on /commands, one value per joint in this order
# (docs/bag-format.md).
kind: robot                  # a robot of your own (not a variant of a built-in task)
name: quadruped              # what bags, checkpoints and runs call it
defaults: barkour_weight     # whose training settings it takes (training/configs.py): any
                             # built-in task; the legged ones (ant_weight, ant_leg,
                             # ant_wear, barkour_weight, barkour_wear) share theirs.
                             # Default: barkour_weight
floating_base: true          # true: /odom beside /joint_states. Default: false (a fixed base)

# What /commands means to the robot's driver: position (rad or m), velocity or effort. It is
# metadata for the driver and you; learning is the same for all three. The policy acts in
# [-1, 1] per joint, mapped linearly onto [lower, upper]: -1 commands `lower`, 1 `upper`.
command_mode: position

# The joints, in the order of JointState and of /commands. lower and upper bound the commands
# (here a range around the standing pose, narrower than the hardware's limits, so that the
# policy's commands stay gentle). safe is the command that holds the robot still: the watchdog
# sends it when the states stop. Default: mid-range for position control, 0 for velocity or
# effort control; it must lie inside [lower, upper]. `observe: [position]` on a joint
# overrides observation.joints for that joint (a wheel: [velocity]).
joints:
  - {name: FL_hip_joint,   lower: -0.5, upper: 0.5,  safe: 0.0}
  - {name: FL_thigh_joint, lower: 0.2,  upper: 1.6,  safe: 0.9}
  - {name: FL_calf_joint,  lower: -2.4, upper: -1.2, safe: -1.8}
  - {name: FR_hip_joint,   lower: -0.5, upper: 0.5,  safe: 0.0}
  - {name: FR_thigh_joint, lower: 0.2,  upper: 1.6,  safe: 0.9}
  - {name: FR_calf_joint,  lower: -2.4, upper: -1.2, safe: -1.8}
  - {name: RL_hip_joint,   lower: -0.5, upper: 0.5,  safe: 0.0}
  - {name: RL_thigh_joint, lower: 0.2,  upper: 1.6,  safe: 0.9}
  - {name: RL_calf_joint,  lower: -2.4, upper: -1.2, safe: -1.8}
  - {name: RR_hip_joint,   lower: -0.5, upper: 0.5,  safe: 0.0}
  - {name: RR_thigh_joint, lower: 0.2,  upper: 1.6,  safe: 0.9}
  - {name: RR_calf_joint,  lower: -2.4, upper: -1.2, safe: -1.8}

# The policy's input: one frame per state, the latest `stacked_frames` frames side by side
# (oldest first; before the episode's start its first frame repeats). A frame is, in order:
observation:
  joints: [position, velocity]   # of every joint, from JointState. Default: both.
                                 # (effort is not supported yet)
  odometry:                      # from /odom, in this order (floating base only). Default: none
    - projected_gravity          # gravity in the base frame (3): the base's tilt
    - base_linear_velocity       # base frame (3)
    - base_angular_velocity      # base frame (3)
    # also: base_height (1), orientation_quaternion (4: x, y, z, w in the odom frame)
  previous_command: true         # the action of the command before the state (12). Default: false
  stacked_frames: 3              # Default: 1 (no history)

# The episodes: H control steps each, M per deployment (z, the drift, is constant within an
# episode; docs/bag-format.md), one control step every control_dt seconds.
horizon: 1000                # H: 20 s
episodes_per_deployment: 10  # M
control_dt: 0.02             # s

# The reward: `reward: topic` takes it from /reward, which every bag must then record; or named
# terms, summed, which compute it from the recorded states and commands (a bag may then leave
# /reward out). Terms: forward_velocity (weight, target m/s, sigma:
# weight * exp(-|v_xy - (target, 0)|^2 / sigma), v in the base frame), upright (weight:
# weight * the z of the base's up axis, 1 when level), alive (weight per step), action_rate
# (weight: - weight * |a_t - a_{t-1}|^2, actions in [-1, 1]). Weights are at least 0.
reward:
  forward_velocity: {weight: 1.5, target: 0.5, sigma: 0.25}
  upright: {weight: 0.5}
  action_rate: {weight: 0.01}

# The falls that end an episode (the step into one is terminal, the rest of the episode
# masked); leave a bound, or the whole block, out for none. Floating base only.
termination:
  max_tilt: 0.8              # rad between the base's up axis and the vertical
  min_height: 0.15           # m, the base's height in the odom frame

# Optional: the schedule of z, where you know it (simulation). A robot's z is unknown, and an
# archive without z trains COSPA and Blind; the Oracle and evaluation need it.
# schedule: {shape: cycle, values: [1.0, 1.5, 2.0]}
