# Example parameters: ros2 run dmgdp_ros policy_node --ros-args --params-file policy_node.yaml
policy_node:
  ros__parameters:
    model_path: models/halfcheetah-medium-dmgdp.onnx
    model_sha256: ""                # when set, any other file is refused (start-up and reloads)
    observation_topic: observation
    action_topic: action            # e.g. /forward_effort_controller/commands for ros2_control
    observation_type: float64_multi_array   # or joint_state
    joint_names: []                 # joint_state only: the order the model expects
    joint_state_fields: [position, velocity]
    mode: event                     # event: one action per observation; timer: rate_hz on the latest
    rate_hz: 50.0
    qos_reliability: reliable       # or best_effort
    qos_depth: 1
    observation_timeout_s: 0.5
    on_timeout: zero                # zero or hold
    out_of_bounds: reject           # reject (drop, count, safe action after the timeout), clip or allow
    candidates: 0                   # 0: the model's K; any other value must equal it
    seed: 0
    threads: 1                      # 1..the CPU count
    diagnostics_period_s: 1.0
