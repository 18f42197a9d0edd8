rosbag2_bagfile_information:
  version: 9
  storage_identifier: mcap
  ros_distro: jazzy
  relative_file_paths:
  - deployment_00137.mcap
  duration:
    nanoseconds: 20420000000
  starting_time:
    nanoseconds_since_epoch: 0
  message_count: 3062
  topics_with_message_count:
  - message_count: 1020
    topic_metadata:
      name: /joint_states
      type: sensor_msgs/msg/JointState
      serialization_format: cdr
      offered_qos_profiles: []
      type_description_hash: RIHS01_a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e
  - message_count: 1000
    topic_metadata:
      name: /commands
      type: std_msgs/msg/Float64MultiArray
      serialization_format: cdr
      offered_qos_profiles: []
      type_description_hash: RIHS01_1025ddc6b9552d191f89ef1a8d2f60f3d373e28b283d8891ddcc974e8c55397f
  - message_count: 1000
    topic_metadata:
      name: /reward
      type: std_msgs/msg/Float64
      serialization_format: cdr
      offered_qos_profiles: []
      type_description_hash: RIHS01_705ba9c3d1a09df43737eb67095534de36fd426c0587779bda2bc51fe790182a
  - message_count: 42
    topic_metadata:
      name: /cospa/episode
      type: std_msgs/msg/String
      serialization_format: cdr
      offered_qos_profiles: []
      type_description_hash: RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18
  compression_format: ''
  compression_mode: ''
  files:
  - path: deployment_00137.mcap
    starting_time:
      nanoseconds_since_epoch: 0
    duration:
      nanoseconds: 20420000000
    message_count: 3062
  custom_data:
    cospa.deployment_id: '137'
    cospa.format_version: '3'
    cospa.hidden_recorded: 'true'
    cospa.joint_names: '["x", "y"]'
    cospa.task: '{"dynamics": "goal2d", "episodes_per_deployment": 20, "horizon":
      50, "max_action": 0.1, "name": "goal2d", "schedule": {"high": 4.71238898038469,
      "low": 0.0, "period": 8, "shape": "triangle", "sigma": 0.0, "values": []}}'
