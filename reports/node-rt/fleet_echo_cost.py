"""What rclpy and Fast DDS alone cost a fleet node per action: an echo process serving 8 robots'
topics (/r<i>/observation in, the same message out on /r<i>/action; no policy, no checks) against
the fleet policy node, each driven by `dmgdp bench ros --robots`'s simulated robots at 8 x 100 Hz,
in turns, twice; CPU time per action of the serving process (every thread, user and system).

    .venv/bin/python reports/node-rt/fleet_echo_cost.py          (training paused)
"""

import os
import subprocess
import sys

import numpy as np
import rclpy

from dmgdp_runtime.dds import make_executor
from dmgdp_runtime.node_params import ros_args
from dmgdp_runtime.processes import loopback_ros_env, stop_process
from dmgdp_runtime.runtime import PolicyRuntime
from dmgdp_tools.bench_fleet import QOS, _Fleet, run_costed

MODEL = "models/halfcheetah-medium-dmgdp-onestep.onnx"
NAMES = [f"r{i}" for i in range(8)]
RATE_HZ, SECONDS, ROUNDS = 100.0, 5.0, 2


def echo_fleet() -> None:
    from std_msgs.msg import Float64MultiArray

    rclpy.init()
    node = rclpy.create_node("echo_fleet")
    for name in NAMES:
        pub = node.create_publisher(Float64MultiArray, f"/{name}/action", QOS)
        node.create_subscription(Float64MultiArray, f"/{name}/observation", lambda msg, pub=pub: pub.publish(msg), QOS)
    executor = make_executor("events")  # the policy node's default
    executor.add_node(node)
    while rclpy.ok():
        executor.spin_once(timeout_sec=0.1)


def main() -> None:
    env = loopback_ros_env()
    os.environ.update({k: env[k] for k in ("ROS_AUTOMATIC_DISCOVERY_RANGE", "ROS_DOMAIN_ID")})
    observation = PolicyRuntime(MODEL).reference_observation().astype(np.float64)
    setups = {"echo (rclpy only)": [sys.executable, __file__, "echo"],
              "fleet policy node": [".venv/bin/policy_node", *ros_args(model_path=MODEL, observation_timeout_s=3600.0,
                                                                       robots=NAMES)]}
    rclpy.init()
    fleet = _Fleet(NAMES, observation)
    print(f"8 robots x {RATE_HZ:g} Hz, {SECONDS:g} s each; CPU time per action of the serving process:")
    try:
        for round_ in range(ROUNDS):
            for name, command in setups.items():
                proc = subprocess.Popen(command, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
                try:
                    fleet.wait_for_peers()
                    with fleet.measured(RATE_HZ):
                        figures = run_costed(fleet, [proc], RATE_HZ, SECONDS)
                finally:
                    stop_process(proc)
                print(f"  round {round_ + 1}, {name:18s} {figures['cpu_us_per_action']:5.0f} us/action  "
                      f"({figures['actions_per_s']:.0f} actions/s, round trip p50 {figures['rtt_p50_us']:.0f} us, "
                      f"late {100 * figures['late_fraction']:.2f} %)")
    finally:
        fleet.close()
        rclpy.try_shutdown()


if __name__ == "__main__":
    echo_fleet() if sys.argv[1:2] == ["echo"] else main()
