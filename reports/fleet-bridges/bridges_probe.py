"""Issue 18, item 2: N MuJoCo bridges as N processes (what `dmgdp closed-loop --robots N` runs) or one
process stepping N environments? This probe measures what differs between the two:

1. one process holding N environments: resident memory after the bridge's imports, after one env and
   after N, and the time of one env.step (what one process would do N of per lockstep tick);
2. `dmgdp closed-loop --robots N` on the shipped model with each layout (`--bridges per-robot`: a
   process per robot; `--bridges one`: one process stepping every robot): the bridges' resident memory
   (polled from /proc while it runs), their CPU time and the run's wall time, at two lengths, whose
   difference is the cost per robot-step without the start-up.

    python reports/fleet-bridges/bridges_probe.py [--robots 8] [--steps 200]

Readable lines, then one JSON line.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
MODEL = ROOT / "models" / "halfcheetah-medium-dmgdp.onnx"
ENV_ID = "HalfCheetah-v5"


def _rss_mb(pid: int | str = "self") -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return 0.0


def _cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")  # utime + stime


def one_process(robots: int) -> dict:
    """A fresh interpreter with the bridge's imports and `robots` environments."""
    code = f"""
import json, time, numpy as np, rclpy, gymnasium as gym
from std_msgs.msg import Float64MultiArray
import sim_bridge.bridge_node
def rss():
    for line in open('/proc/self/status'):
        if line.startswith('VmRSS:'):
            return int(line.split()[1]) / 1024.0
imports = rss()
envs = [gym.make({ENV_ID!r})]
envs[0].reset(seed=0)
one = rss()
envs += [gym.make({ENV_ID!r}) for _ in range({robots} - 1)]
for i, e in enumerate(envs): e.reset(seed=i)
n = rss()
a = np.zeros(envs[0].action_space.shape)
t = time.perf_counter()
for _ in range(200):
    for e in envs: e.step(a)
step_us = (time.perf_counter() - t) / (200 * len(envs)) * 1e6
print(json.dumps({{"imports_mb": imports, "one_env_mb": one, "n_envs_mb": n, "env_step_us": step_us}}))
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         env=dict(os.environ, OMP_NUM_THREADS="1"))
    return json.loads(out.stdout.strip().splitlines()[-1])


def bridge_pids() -> list[int]:
    pids = []
    for proc in Path("/proc").iterdir():
        if proc.name.isdigit():
            try:
                cmd = (proc / "cmdline").read_bytes().split(b"\0")
            except OSError:
                continue
            if any(part.endswith(b"/sim_bridge") for part in cmd):
                pids.append(int(proc.name))
    return pids


def closed_loop(robots: int, steps: int, bridges: str) -> dict:
    """`dmgdp closed-loop --robots N --bridges B`, its bridges' peak summed RSS and CPU time polled from /proc."""
    dmgdp = str(Path(sys.executable).parent / "dmgdp")
    with tempfile.TemporaryDirectory() as logs:
        start = time.perf_counter()
        proc = subprocess.Popen([dmgdp, "closed-loop", "--model", str(MODEL), "--robots", str(robots),
                                 "--episodes", "1", "--max-episode-steps", str(steps), "--bridges", bridges,
                                 "--log-dir", logs],
                                stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=ROOT)
        peak_rss, cpu = 0.0, {}
        while proc.poll() is None:
            pids = bridge_pids()
            try:
                peak_rss = max(peak_rss, sum(_rss_mb(p) for p in pids))
                cpu.update({p: _cpu_s(p) for p in pids})
            except OSError:  # a bridge that just exited
                pass
            time.sleep(0.1)
        wall = time.perf_counter() - start
        out = proc.stdout.read()
    if proc.returncode != 0:
        raise RuntimeError(f"closed-loop failed:\n{out}")
    summary = json.loads(out.strip().splitlines()[-1])
    return {"bridges": len(cpu), "bridges_peak_rss_mb": peak_rss, "bridges_cpu_s": sum(cpu.values()),
            "wall_s": wall, "steps": steps * robots, "summary": summary}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--robots", type=int, default=8)
    ap.add_argument("--steps", type=int, default=200, help="steps per robot (one episode each)")
    args = ap.parse_args()
    one = one_process(args.robots)
    per_env = (one["n_envs_mb"] - one["one_env_mb"]) / max(args.robots - 1, 1)
    print(f"one process: {one['imports_mb']:.0f} MB after the bridge's imports, {one['one_env_mb']:.0f} MB with one "
          f"{ENV_ID}, {one['n_envs_mb']:.0f} MB with {args.robots} ({per_env:.1f} MB per further env); "
          f"env.step {one['env_step_us']:.0f} us")
    result = {"robots": args.robots, "one_process_envs": one}
    for bridges in ("per-robot", "one"):
        runs = [closed_loop(args.robots, steps, bridges) for steps in (args.steps, 4 * args.steps)]
        for n in runs:
            print(f"--bridges {bridges:9}: {n['bridges']} bridge process(es), {n['steps'] // args.robots} steps per "
                  f"robot: peak {n['bridges_peak_rss_mb']:.0f} MB, {n['bridges_cpu_s']:.1f} s of CPU, "
                  f"run wall {n['wall_s']:.1f} s")
        short, long = runs
        extra = long["steps"] - short["steps"]
        marginal = {"cpu_us_per_robot_step": (long["bridges_cpu_s"] - short["bridges_cpu_s"]) / extra * 1e6,
                    "wall_us_per_robot_step": (long["wall_s"] - short["wall_s"]) / extra * 1e6,
                    "peak_rss_mb": long["bridges_peak_rss_mb"]}
        print(f"--bridges {bridges:9}: per robot-step {marginal['cpu_us_per_robot_step']:.0f} us of bridge CPU, "
              f"{marginal['wall_us_per_robot_step']:.0f} us of the run's wall (the difference of the two runs)")
        result[bridges] = {**marginal, "runs": [{k: v for k, v in n.items() if k != "summary"} for n in runs]}
    print(json.dumps(result))

if __name__ == "__main__":
    main()
