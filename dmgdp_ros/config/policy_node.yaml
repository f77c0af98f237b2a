# Example parameters: ros2 run dmgdp_ros policy_node --ros-args --params-file policy_node.yaml
# `/**:` applies to the node under any name and namespace (a bare `policy_node:` key would not reach
# /robot1/policy_node).
/**:
  ros__parameters:
    model_path: models/halfcheetah-medium-dmgdp-served-fp16.onnx
    model_sha256: ""                # when set, any other file is refused (start-up and reloads)
    robots: []                      # a fleet: one namespace per robot (relative topics go under it)
    batch_window_s: -1.0            # fleet, event mode: how long an observation waits to share a batch (-1: by the model)
    autostart: true                 # false: wait for a lifecycle manager to configure and activate
    observation_topic: observation
    goal_topic: ""                  # goal-reaching models: the goal (Float64MultiArray), appended last
    action_topic: action            # e.g. /forward_effort_controller/commands for ros2_control
    observation_type: float64_multi_array   # or joint_state
    joint_names: []                 # joint_state only: the order the model expects
    joint_state_fields: [position, velocity]
    # several topics assembled into one observation (replaces observation_topic / observation_type),
    # 'TOPIC TYPE FIELD [FIELD ...]' each; the first triggers. E.g.
    #   ["/joint_states sensor_msgs/JointState position[hip,knee] velocity[hip,knee]",
    #    "/odom nav_msgs/Odometry pose.pose.position.z twist.twist.linear.x"]
    observation_sources: []
    max_source_age_s: 0.1           # a non-trigger source's message older than this: no observation
    sync_slop_s: 0.02               # header stamps further than this from the trigger's: no observation
    action_type: float64_multi_array   # or joint_trajectory (joint_trajectory_controller)
    action_joint_names: []          # joint_trajectory: the commanded joints (empty: joint_names)
    publish_info: false             # ~/policy_info per action: observation stamp, Q, OOD score, timing
    mode: event                     # event: one action per observation; timer: rate_hz on new observations
    rate_hz: 50.0
    resample: false                 # timer mode: true infers again at every tick (new noise)
    observation_qos: reliable       # reliable, best_effort or sensor_data
    action_qos: reliable            # reliable (what ros2_control subscribes with) or best_effort
    qos_depth: 1
    observation_timeout_s: 0.5      # then disarmed, the safe action repeated at the command rate
    auto_resume: false              # true: serve again when observations return, without ~/enable
    on_timeout: zero                # zero (velocity, effort), hold_measured (position) or hold_last
    action_min: []                  # per-joint command limits inside the model's bounds; empty: the model's
    action_max: []
    max_action_rate: 0.0            # slew limit, action units per second; 0: none
    max_nonfinite_actions: 3        # non-finite model outputs in a row before the robot disarms
    max_observation_age_s: 1.0      # stamped inputs older than this (node clock) are dropped
    out_of_bounds: reject           # reject (drop, count, safe action after the timeout), clip or allow
    candidates: 0                   # 0: the model's K; any other value must equal it
    seed: 0
    threads: 1                      # 1..the CPU count
    backend: auto                   # auto | native | onnxruntime
    diagnostics_period_s: 1.0
    executor: events                # events (C++ dispatch) or single_threaded
    sched_priority: 0               # 1..99: SCHED_FIFO for the node's threads (needs CAP_SYS_NICE); 0: default
    cpu_affinity: []                # e.g. [3]: the node's threads on a core kept for it; empty: any
