"""The policy node's own Python work per observation, without DDS: a fleet node (8 robots, the shipped
one-step model) built in this process, its robots' observation callback called directly, round robin,
and timed in thread CPU time; beside it the parts of that callback. What the fleet node spends per
action beyond this (`dmgdp bench ros --robots 8`'s CPU per action) is rclpy's and Fast DDS's: the
take, the message conversions, the write, the executor.

    ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST ROS_DOMAIN_ID=78 .venv/bin/python reports/node-rt/node_python_cost.py
"""

import os
import time

import numpy as np
import rclpy
from std_msgs.msg import Float64MultiArray

from dmgdp_ros.policy_node import PolicyNode

MODEL = "models/halfcheetah-medium-dmgdp-onestep.onnx"
CALLS, ROUNDS = 8000, 3


def cpu_us(f, n: int = CALLS) -> float:
    f(0)
    start = time.thread_time()
    for i in range(n):
        f(i)
    return (time.thread_time() - start) / n * 1e6


def main() -> None:
    rclpy.init(args=["--ros-args", "-p", f"model_path:={MODEL}", "-p", "robots:=[r0,r1,r2,r3,r4,r5,r6,r7]",
                     "-p", "autostart:=false", "-p", "observation_timeout_s:=3600.0"])
    node = PolicyNode()
    node.trigger_configure()
    node.trigger_activate()
    runtime, robots = node.runtime, node.robots
    rng = np.random.default_rng(0)
    reference = runtime.reference_observation().astype(np.float64)
    msgs = [Float64MultiArray(data=(reference + 0.01 * rng.standard_normal(reference.size)).tolist())
            for _ in range(64)]
    observations = [runtime.validate_observation(np.asarray(m.data))[0][None] for m in msgs]
    action = runtime.act_streams([robots[0].stream], observations[0]).action[0]
    parts = {
        "the observation callback (8 robots, round robin)": lambda i: robots[i % 8].on_observation(msgs[i % 64]),
        "  of it: validate_observation": lambda i: runtime.validate_observation(np.asarray(msgs[i % 64].data)),
        "  of it: act_streams (the native plan, one row)": lambda i: runtime.act_streams([robots[i % 8].stream],
                                                                                       observations[i % 64]),
        "  of it: deliver (checks, limits, publish)": lambda i: robots[i % 8].deliver(action, 0.0, 1.0, 50.0, runtime,
                                                                                      None, i),
        "  of it: the action's publish (no subscriber)": lambda i: robots[i % 8].publish(action, safe=False),
    }
    print(f"us of thread CPU per call, {CALLS} calls, {ROUNDS} rounds in turn:")
    figures = {name: [] for name in parts}
    for _ in range(ROUNDS):
        for name, f in parts.items():
            figures[name].append(cpu_us(f))
    for name, values in figures.items():
        print(f"  {name:52s} " + "  ".join(f"{v:6.1f}" for v in values))
    os._exit(0)  # as the node does: no interpreter finalization over rclpy's threads


if __name__ == "__main__":
    main()
