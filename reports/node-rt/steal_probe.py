"""Do the 1 kHz timer's remaining missed periods come from the host? The timer run of
`reports/node-cost/timer_gaps.py` (a timer-mode node at 1 kHz, the shipped one-step model, 8000
periods, node and driver at SCHED_FIFO 50 when this script runs under `chrt -f 50`), beside a sampler
process on the default scheduler that reads each vCPU's steal time (/proc/stat: time the hypervisor
gave the vCPU's physical CPU to someone else while the guest wanted it) every 20 ms. For each missed
period it says whether steal time grew on either vCPU within 50 ms of it, and how often that happens
at a random instant of the run (the base rate the coincidences compare with).

    chrt -f 50 .venv/bin/python reports/node-rt/steal_probe.py        (training paused)
"""

import os
import subprocess
import sys
import time

import numpy as np
import rclpy

from dmgdp_runtime.node_params import ros_args
from dmgdp_runtime.processes import loopback_ros_env, stop_process
from dmgdp_runtime.runtime import PolicyRuntime
from dmgdp_tools.bench_ros import _Driver

MODEL = "models/halfcheetah-medium-dmgdp-onestep.onnx"
RATE_HZ, PERIODS, SAMPLE_S, WINDOW_S = 1000.0, 8000, 0.02, 0.05


def sampler(path: str) -> None:
    """Lines of `perf_counter steal_cpu0 steal_cpu1 ...` (steal in USER_HZ ticks) until killed."""
    os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    with open(path, "w") as out:
        while True:
            steal = [line.split()[8] for line in open("/proc/stat") if line.startswith("cpu") and line[3] != " "]
            out.write(f"{time.perf_counter():.6f} {' '.join(steal)}\n")
            out.flush()
            time.sleep(SAMPLE_S)


def main() -> None:
    env = loopback_ros_env()
    os.environ.update({k: env[k] for k in ("ROS_AUTOMATIC_DISCOVERY_RANGE", "ROS_DOMAIN_ID")})
    samples_path = f"/tmp/steal-{os.getpid()}.txt"
    probe = subprocess.Popen([sys.executable, __file__, "sample", samples_path], env=env)
    observation = PolicyRuntime(MODEL).reference_observation().astype(np.float64)
    node = subprocess.Popen([".venv/bin/policy_node", *ros_args(model_path=MODEL, mode="timer", rate_hz=RATE_HZ,
                                                                observation_timeout_s=3600.0)],
                            env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    rclpy.init()
    driver = _Driver()
    driver.watch_diagnostics(False)
    try:
        driver.wait_for_peer()
        arrivals = np.asarray(driver.listen(observation, PERIODS))
    finally:
        stop_process(node)
        probe.kill()
        probe.wait()
        driver.node.destroy_node()
        rclpy.try_shutdown()
    samples = np.loadtxt(samples_path)
    os.unlink(samples_path)
    t, steal = samples[:, 0], samples[:, 1:].sum(axis=1)

    def steal_near(at: float) -> float:
        """Steal ticks (both vCPUs) that grew between the samples around [at - WINDOW_S, at + WINDOW_S]."""
        lo = max(np.searchsorted(t, at - WINDOW_S) - 1, 0)
        hi = min(np.searchsorted(t, at + WINDOW_S), len(t) - 1)
        return float(steal[hi] - steal[lo])

    periods_ms = np.diff(arrivals) * 1e3
    late = np.flatnonzero(periods_ms > 1.5e3 / RATE_HZ)
    inside = (t >= arrivals[0]) & (t <= arrivals[-1])
    print(f"{len(late)} of {len(periods_ms)} periods over 1.5 nominal ones, longest {periods_ms.max():.1f} ms; "
          f"steal over the run: {steal[inside][-1] - steal[inside][0]:.0f} ticks of 10 ms "
          f"({len(samples)} samples, every {SAMPLE_S * 1e3:g} ms)")
    near = [steal_near(arrivals[i + 1]) for i in late]
    print("missed periods (s from the first action, ms long, steal ticks within 50 ms):",
          [(round(float(arrivals[i + 1] - arrivals[0]), 3), round(float(periods_ms[i]), 1), n) for i, n in zip(late, near)])
    rng = np.random.default_rng(0)
    base = np.mean([steal_near(x) > 0 for x in rng.uniform(arrivals[0], arrivals[-1], 2000)])
    print(f"missed periods with steal within 50 ms: {sum(n > 0 for n in near)} of {len(late)}; "
          f"a random instant of the run has it {100 * base:.1f} % of the time")


if __name__ == "__main__":
    sampler(sys.argv[2]) if sys.argv[1:2] == ["sample"] else main()
