"""`dmgdp bench ros --robots N --rate-hz R`: one fleet policy node against N single-robot nodes, in
one run under the same load.

Each simulated robot is a controller that wants one action per period: at each of its ticks it sends
a new observation if its previous one has been answered; a tick that finds it still waiting is late
(the robot then waits, so that every action answers exactly one observation and its round trip is
exact). The robots' ticks are staggered evenly over the period, as unsynchronised robots are. The
figures: per-robot round trip p50 / p99, the late fraction, actions per second, the serving
processes' resident memory and CPU time per action (all their threads, user and system), and the
highest total rate each set-up sustains (per-robot rates doubled from R while fewer than 0.1 % of the ticks are late, or halved from R until they are, then the
bracket between the last rate that held and its double bisected three times), each set-up measured
after WARM_UP_S at R.
"""

from __future__ import annotations

import contextlib
import gc
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import rclpy
from rclpy.experimental import EventsExecutor
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import Float64MultiArray

from dmgdp_runtime.runtime import PolicyRuntime

from dmgdp_runtime.dds import peer_connected, spin_until
from dmgdp_runtime.node_params import PolicyNodeParameters, ros_args
from dmgdp_runtime.processes import loopback_ros_env, stop_process
from dmgdp_runtime.scheduling import apply_scheduling

QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE)
LATE_LIMIT = 0.001  # "holds the load": fewer late ticks than this fraction
MAX_RATE_HZ = 1600.0  # per robot: the ramp stops here
MIN_RATE_HZ = 1.0  # per robot: below this, a set-up that holds nothing reports 0
WARM_UP_S = 2.0  # at the measured rate, before the figures
REFINE_STEPS = 3  # bisections of the doubling ladder's bracket: the highest rate to 1/8 of it, not 2x


class _Fleet:
    """N robots in this process: robot i publishes /r<i>/observation and reads /r<i>/action."""

    def __init__(self, names: list[str], observation: np.ndarray):
        self.node = rclpy.create_node(f"bench_fleet_{os.getpid()}")
        self.msg = Float64MultiArray(data=[float(v) for v in observation])
        self.pubs = [self.node.create_publisher(Float64MultiArray, f"/{n}/observation", QOS) for n in names]
        self.subs = [self.node.create_subscription(Float64MultiArray, f"/{n}/action",
                                                   lambda _, i=i: self._on_action(i), QOS)
                     for i, n in enumerate(names)]
        self.sent_at: list[float | None] = [None] * len(names)  # the unanswered observation's send time
        # the driver's own cost per message must stay far below the nodes' (800 messages a second and
        # more each way): rclpy's C++ EventsExecutor, which spends the least per message here
        self.executor = EventsExecutor()

    def _on_action(self, i: int) -> None:
        if self.sent_at[i] is not None:
            self.rtts[i].append(time.perf_counter() - self.sent_at[i])
            self.sent_at[i] = None

    def wait_for_peers(self, timeout: float = 60.0) -> None:
        if not spin_until(self.node, lambda: all(peer_connected(p, s) for p, s in zip(self.pubs, self.subs)), timeout):
            raise RuntimeError("the serving nodes did not appear on DDS")

    @contextlib.contextmanager
    def measured(self, rate_hz: float):
        """The node on the driver's executor while a set-up is measured (the waits spin it alone)."""
        self.executor.add_node(self.node)
        gc.collect()
        gc.freeze()  # the driver's own collector passes must not stall its ticks
        try:
            # warm-up: the first inferences and DDS paths, then WARM_UP_S at the measured rate, so that
            # what the serving processes still do after their start lands outside the figures
            self.run(20.0, 0.5)
            self.run(rate_hz, WARM_UP_S)
            yield self
        finally:
            self.executor.remove_node(self.node)

    def run(self, rate_hz: float, seconds: float) -> dict:
        n = len(self.pubs)
        self.rtts: list[list[float]] = [[] for _ in range(n)]
        self.sent_at = [None] * n
        ticks, late = 0, 0
        period = 1.0 / (rate_hz * n)  # one robot's tick after another: staggered over the period
        start = time.perf_counter()
        next_tick, k = start, 0
        while next_tick - start < seconds:
            while (wait := next_tick - time.perf_counter()) > 0:
                self.executor.spin_once(timeout_sec=wait)
            i = k % n
            ticks += 1
            if self.sent_at[i] is None:
                self.sent_at[i] = time.perf_counter()
                self.pubs[i].publish(self.msg)
            else:
                late += 1
            k += 1
            next_tick = start + k * period
        answered = sum(len(r) for r in self.rtts)
        rtts = np.concatenate([np.asarray(r) for r in self.rtts if r]) * 1e6 if answered else np.asarray([np.nan])
        return {"rtt_p50_us": float(np.percentile(rtts, 50)), "rtt_p99_us": float(np.percentile(rtts, 99)),
                "late_fraction": late / ticks, "actions_per_s": answered / seconds}

    def close(self) -> None:
        self.node.destroy_node()


def _rss_mb(procs: list[subprocess.Popen]) -> float:
    total_kb = 0
    for proc in procs:
        for line in Path(f"/proc/{proc.pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                total_kb += int(line.split()[1])
    return total_kb / 1024.0


def cpu_s(pids: list[int]) -> float:
    """The processes' CPU time so far (every thread, user and system), in seconds."""
    ticks = 0
    for pid in pids:
        # the fields after the command name, which may itself hold spaces and parentheses
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        ticks += int(fields[11]) + int(fields[12])  # utime, stime
    return ticks / os.sysconf("SC_CLK_TCK")


def run_costed(fleet: _Fleet, procs: list[subprocess.Popen], rate_hz: float, seconds: float) -> dict:
    """`fleet.run`'s figures, and what serving one observation cost the serving processes: CPU time per
    action (per CPU, not per wall second)."""
    pids = [proc.pid for proc in procs]
    before = cpu_s(pids)
    result = fleet.run(rate_hz, seconds)
    answered = result["actions_per_s"] * seconds
    result["cpu_us_per_action"] = (cpu_s(pids) - before) / answered * 1e6 if answered else float("nan")
    return result


def _measure(fleet: _Fleet, procs: list[subprocess.Popen], robots: int, rate_hz: float, seconds: float) -> dict:
    fleet.wait_for_peers()
    with fleet.measured(rate_hz):
        result = run_costed(fleet, procs, rate_hz, seconds)
        result["rss_mb"] = _rss_mb(procs)
        result["max_rate_hz"] = robots * _highest_rate(fleet, rate_hz, result["late_fraction"] < LATE_LIMIT,
                                                       min(seconds, 2.0))
    return result


def _highest_rate(fleet: _Fleet, rate_hz: float, holds: bool, seconds: float) -> float:
    """The highest per-robot rate the set-up holds: the doubling ladder through `rate_hz` (up from it while
    it holds, down from it to MIN_RATE_HZ, else 0, when it does not) brackets it between a rate that holds
    and its double that does not, and REFINE_STEPS bisections of that bracket narrow it to an eighth."""
    def holds_at(rate: float) -> bool:
        return fleet.run(rate, seconds)["late_fraction"] < LATE_LIMIT

    rate = rate_hz
    if holds:
        while rate * 2 <= MAX_RATE_HZ and holds_at(rate * 2):
            rate *= 2
        if rate * 2 > MAX_RATE_HZ:
            return rate
    else:
        rate /= 2
        while rate >= MIN_RATE_HZ and not holds_at(rate):
            rate /= 2
        if rate < MIN_RATE_HZ:
            return 0.0
    low, high = rate, rate * 2  # holds at low, not at high
    for _ in range(REFINE_STEPS):
        middle = (low + high) / 2
        low, high = (middle, high) if holds_at(middle) else (low, middle)
    return low


def bench_fleet(model: str | Path, robots: int, rate_hz: float, seconds: float = 5.0, fleet_threads: int = 1,
                executor: str | None = None, batch_window_s: float | None = None, sched_priority: int = 0) -> dict:
    """The fleet node runs onnxruntime on `fleet_threads` intra-op threads (its batches are where a second
    core helps); each single-robot node on one, as N of them already share the cores. `sched_priority`
    as in `bench_ros`: every node and this driver at that SCHED_FIFO priority."""
    env = loopback_ros_env()
    os.environ.update({k: env[k] for k in ("ROS_AUTOMATIC_DISCOVERY_RANGE", "ROS_DOMAIN_ID")})
    names = [f"r{i}" for i in range(robots)]
    runtime = PolicyRuntime(model)
    observation = runtime.reference_observation().astype(np.float64)
    node = [str(Path(sys.executable).parent / "policy_node")]
    executor = executor or PolicyNodeParameters.default("executor")
    batch_window_s = PolicyNodeParameters.default("batch_window_s") if batch_window_s is None else batch_window_s
    window_in_use = PolicyNodeParameters(batch_window_s=batch_window_s).batch_window(runtime.backend == "native")
    served = dict(model_path=str(model), observation_timeout_s=3600.0, executor=executor, sched_priority=sched_priority)
    setups = {"fleet": [node + ros_args(**served, robots=names, threads=fleet_threads, batch_window_s=batch_window_s)],
              "single": [node + ros_args(**served) + ["-r", f"__ns:=/{n}"] for n in names]}
    rclpy.init()
    fleet = _Fleet(names, observation)
    result = {"model": str(model), "robots": robots, "rate_hz": rate_hz, "seconds": seconds,
              "fleet_threads": fleet_threads, "executor": executor, "batch_window_s": window_in_use,
              "scheduling": apply_scheduling(sched_priority, [])}
    try:
        for setup, commands in setups.items():
            procs = [subprocess.Popen(c, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
                     for c in commands]
            try:
                figures = _measure(fleet, procs, robots, rate_hz, seconds)
            finally:
                for proc in procs:
                    stop_process(proc)
            result.update({f"{setup}_{k}": v for k, v in figures.items()})
    finally:
        fleet.close()
        rclpy.try_shutdown()
    result["fleet_over_single_max_rate"] = (result["fleet_max_rate_hz"] / result["single_max_rate_hz"]
                                            if result["single_max_rate_hz"] else None)
    return result


def print_bench_fleet(r: dict) -> None:
    import json

    print(f"{r['robots']} robots at {r['rate_hz']:g} Hz each ({r['seconds']:g} s, ticks staggered), "
          f"one fleet node ({r['fleet_threads']} onnxruntime thread(s), batch window {r['batch_window_s'] * 1e3:g} ms) "
          f"vs one node per robot, executor {r['executor']}; every process: {r['scheduling']}:")
    for setup in ("fleet", "single"):
        print(f"  {setup:6}  round trip p50 {r[f'{setup}_rtt_p50_us']:7.0f} us  p99 {r[f'{setup}_rtt_p99_us']:7.0f} us  "
              f"late {100 * r[f'{setup}_late_fraction']:6.2f} %  {r[f'{setup}_actions_per_s']:6.0f} actions/s  "
              f"RSS {r[f'{setup}_rss_mb']:6.0f} MB  CPU {r[f'{setup}_cpu_us_per_action']:5.0f} us/action  sustains {r[f'{setup}_max_rate_hz']:6.0f} obs/s in all")
    print(json.dumps(r))
