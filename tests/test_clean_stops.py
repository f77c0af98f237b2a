"""Clean stops: the policy node exits 0 without a traceback when SIGINT or SIGTERM arrives
while observations stream at 200 Hz, and `dmgdp closed-loop` never leaves its nodes behind."""

from __future__ import annotations

import os
import json
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy")
from std_msgs.msg import Float64MultiArray  # noqa: E402

from tests.helpers import ROOT  # noqa: E402
from tests.ros_helpers import NodeProcess, dds_domain, params, ros_environment, spin_until  # noqa: E402

NODES_PER_ROUND, ROUNDS, RATE_HZ = 4, 5, 200.0


def test_twenty_stops_under_a_200_hz_stream_exit_0_without_traceback(ros, node_env, node_models, tmp_path):
    probe = rclpy.create_node("stop_probe")
    pubs = [probe.create_publisher(Float64MultiArray, f"obs{i}", 1) for i in range(NODES_PER_ROUND)]
    received = [0] * NODES_PER_ROUND
    for i in range(NODES_PER_ROUND):
        probe.create_subscription(Float64MultiArray, f"act{i}", lambda _m, i=i: received.__setitem__(i, received[i] + 1), 1)
    msg = Float64MultiArray(data=np.linspace(-1, 1, 7).tolist())
    probe.create_timer(1.0 / RATE_HZ, lambda: [p.publish(msg) for p in pubs])
    try:
        for r in range(ROUNDS):
            nodes = [NodeProcess("policy_node", params(model_path=node_models["k1"], observation_topic=f"obs{i}",
                                                       action_topic=f"act{i}", observation_timeout_s=60.0),
                                 tmp_path / f"r{r}n{i}.log", env=node_env) for i in range(NODES_PER_ROUND)]
            start = list(received)  # four nodes load their models at once: slow on a loaded 2-core runner
            assert spin_until(probe, lambda: all(received[i] > start[i] + 20 for i in range(NODES_PER_ROUND)), 120), \
                [n.log() for n in nodes]
            for i, node in enumerate(nodes):  # alternate the two signals a supervisor sends
                node.proc.send_signal(signal.SIGINT if (r + i) % 2 else signal.SIGTERM)
            deadline = time.monotonic() + 20
            while any(n.alive() for n in nodes) and time.monotonic() < deadline:
                rclpy.spin_once(probe, timeout_sec=0.005)  # keep streaming while they stop
            for node in nodes:
                code = node.stop()
                log = node.log()
                assert code == 0 and "Traceback" not in log, f"round {r}: exit {code}\n{log}"
    finally:
        probe.destroy_node()


def _children(pid: int) -> list[int]:
    out = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                with open(f"/proc/{entry}/stat") as f:
                    fields = f.read().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[1]) == pid and fields[0] != "Z":
                out.append(int(entry))
    return out


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT, signal.SIGKILL])
def test_closed_loop_stopped_or_killed_leaves_no_node_behind(hopper_model, datasets_root, tmp_path, sig):
    """Stopped, it stops its children, says what finished and exits 128 + the signal, with no traceback
    anywhere; killed outright, its children still go (start_child)."""
    offset = {signal.SIGTERM: 2, signal.SIGKILL: 3, signal.SIGINT: 4}[sig]
    env = ros_environment({"MINARI_DATASETS_PATH": str(datasets_root), "DMGDP_ROS_DOMAIN_ID": dds_domain(offset)})
    proc = subprocess.Popen([sys.executable, "-m", "dmgdp_tools.cli", "closed-loop", "--model", str(hopper_model),
                             "--episodes", "1000", "--mode", "lockstep", "--log-dir", str(tmp_path)],
                            cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    episodes = tmp_path / "episodes.jsonl"
    deadline = time.monotonic() + 90
    while not (episodes.exists() and episodes.read_text().strip()):  # the loop runs: both nodes are up
        assert proc.poll() is None, proc.stdout.read()
        assert time.monotonic() < deadline, "no episode finished within 90 s"
        time.sleep(0.2)
    children = _children(proc.pid)
    assert len(children) == 2, children
    proc.send_signal(sig)
    proc.wait(30)
    deadline = time.monotonic() + 20
    while any(_alive(c) for c in children) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not any(_alive(c) for c in children), f"orphaned nodes after {sig!r}: {children}"
    if sig != signal.SIGKILL:
        out = proc.stdout.read()
        assert proc.returncode == 128 + sig, out
        assert f"problem: stopped by {signal.Signals(sig).name}" in out and "Traceback" not in out, out
        assert json.loads(out.strip().splitlines()[-1])["stopped_by"] == sig
        for log in ("policy_node.log", "sim_bridge.log"):
            assert "Traceback" not in (tmp_path / log).read_text(), log


def test_a_teardown_that_hangs_still_ends_the_process_with_its_code():
    """Both nodes tear down inside exit_guard: a hung DDS teardown cannot keep a stopped node alive."""
    hang = ("import time; from dmgdp_runtime.dds import exit_guard\n"
            "with exit_guard(7, grace_s=0.5):\n    time.sleep(60)\n")
    start = time.monotonic()
    proc = subprocess.run([sys.executable, "-c", hang], cwd=ROOT, capture_output=True, text=True, timeout=30)
    assert proc.returncode == 7 and time.monotonic() - start < 20, proc.stderr
    quick = "from dmgdp_runtime.dds import exit_guard\nwith exit_guard(7, grace_s=0.5):\n    pass\nprint('done')\n"
    assert subprocess.run([sys.executable, "-c", quick], cwd=ROOT, capture_output=True, text=True).stdout == "done\n"
