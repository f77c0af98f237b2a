"""Closed loop over real DDS with real MuJoCo: the policy node and the bridge as separate processes."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy")
from rclpy.qos import QoSProfile, ReliabilityPolicy  # noqa: E402
from std_msgs.msg import Float64MultiArray  # noqa: E402

from dmgdp_core.bench import synthetic_transitions  # noqa: E402
from dmgdp_core.config import TrainConfig  # noqa: E402
from dmgdp_core.transitions import DatasetInfo  # noqa: E402
from dmgdp_core.train import Trainer  # noqa: E402
from export.onnx_export import export_checkpoint  # noqa: E402
from tests.helpers import ROOT, run_cli  # noqa: E402
from tests.ros_helpers import BIN, ROS_ENV, NodeProcess, dds_domain, params, ros_environment, spin_until  # noqa: E402


@pytest.fixture(scope="module")
def cheetah_model(tmp_path_factory):
    """HalfCheetah-v5 shapes (it never terminates: long episodes to interrupt)."""
    root = tmp_path_factory.mktemp("cl_cheetah")
    t = synthetic_transitions(17, 6, size=3000, episode_len=100)
    info = DatasetInfo("synthetic/cheetah", "HalfCheetah-v5", 1000, 17, 6, [-1.0] * 6, [1.0] * 6, None, None,
                       30, 3000, "0" * 64)
    cfg = TrainConfig(dataset="synthetic/cheetah", steps=20, hidden_dim=32, disc_hidden=(32, 32), batch_size=64,
                      eval_every=0, checkpoint_every=20)
    Trainer(cfg, root / "run", data=(t, info), progress=False).run()
    export_checkpoint(root / "run" / "checkpoint.pt", root / "cheetah.onnx", unbounded=True)  # synthetic data
    return root / "cheetah.onnx"


def closed_loop(model, *args, log_dir):
    proc = run_cli("closed-loop", "--model", str(model), "--log-dir", str(log_dir), *args, check=False,
                   timeout=300)
    return proc, json.loads(proc.stdout.strip().splitlines()[-1])


def test_lockstep_returns_equal_the_in_process_eval_of_the_same_model(hopper_model, tmp_path):
    video = tmp_path / "episode0.mp4"
    proc, summary = closed_loop(hopper_model, "--episodes", "3", "--seed", "7", "--record", str(video),
                                log_dir=tmp_path)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert summary["ok"] and summary["rejected"] == 0 and summary["missed"] == 0
    assert summary["rtt_p50_us"] > 0 and summary["steps_per_s"] > 0 and len(summary["returns"]) == 3
    in_process = json.loads(run_cli("eval", str(hopper_model), "--episodes", "3", "--seed", "7").stdout
                            .strip().splitlines()[-1])
    np.testing.assert_allclose(summary["returns"], in_process["returns"], rtol=1e-12, atol=1e-12)
    assert summary["lengths"] == in_process["lengths"]
    assert summary["normalized_score_mean"] == pytest.approx(in_process["normalized_score_mean"])
    episodes = [json.loads(line) for line in (tmp_path / "episodes.jsonl").read_text().splitlines()]
    assert [e["type"] for e in episodes] == ["episode"] * 3 + ["run"]
    assert all(e["terminated"] or e["truncated"] for e in episodes[:3])
    # episode 0 rendered offscreen: its first observation and every step after it
    import imageio.v2 as imageio

    reader = imageio.get_reader(video, format="FFMPEG")
    assert reader.count_frames() == summary["lengths"][0] + 1 and reader.get_data(0).std() > 0


def test_realtime_mode_paces_steps_and_counts_missed_actions(hopper_model, tmp_path):
    proc, summary = closed_loop(hopper_model, "--episodes", "2", "--mode", "realtime", "--seed", "1",
                                log_dir=tmp_path)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert summary["ok"] and summary["mode"] == "realtime" and summary["rejected"] == 0
    # Hopper's control rate is 125 Hz: a paced loop cannot run faster than that (1.5x for rounding),
    # and an 8 ms period leaves the node (a round trip near 1 ms) time to answer most steps
    assert summary["steps_per_s"] < 1.5 * 125
    assert summary["missed"] < 0.5 * sum(summary["lengths"])
    # at 4 kHz a period (0.25 ms) is shorter than a DDS round trip: most steps find no fresh action
    proc, fast = closed_loop(hopper_model, "--episodes", "2", "--mode", "realtime", "--seed", "1",
                             "--rate-hz", "4000", log_dir=tmp_path / "fast")
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert fast["missed"] > 0.5 * sum(fast["lengths"]), fast


class FakePolicy:
    """Answers every observation with a wrong-length action, a NaN action, then a valid one. An
    observation that comes before its action publisher has matched the bridge's subscription (each
    side of DDS discovers on its own) is answered once it has: an earlier answer would be lost."""

    def __init__(self, act_dim: int):
        self.node = rclpy.create_node("fake_policy")
        qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        self.pub = self.node.create_publisher(Float64MultiArray, "action", qos)
        self.node.create_subscription(Float64MultiArray, "observation", self._observed, qos)
        self.node.create_timer(0.01, self._answer)
        self.act_dim = act_dim
        self.pending = 0

    def _observed(self, _msg) -> None:
        self.pending += 1
        self._answer()

    def _answer(self) -> None:
        while self.pending and self.pub.get_subscription_count() > 0:
            self.pending -= 1
            self.pub.publish(Float64MultiArray(data=[0.0] * (self.act_dim + 1)))
            self.pub.publish(Float64MultiArray(data=[float("nan")] * self.act_dim))
            self.pub.publish(Float64MultiArray(data=[0.1] * self.act_dim))


def test_the_bridge_rejects_malformed_actions_and_applies_only_valid_ones(tmp_path):
    os.environ.update(ROS_ENV)
    rclpy.init()
    try:
        fake = FakePolicy(act_dim=3)
        summary_path = tmp_path / "episodes.jsonl"
        bridge = NodeProcess("sim_bridge", params(env_id="Hopper-v5", episodes=1, max_episode_steps=20, seed=0,
                                                  summary_path=summary_path, qos_depth=10, action_timeout_s=30.0),
                             tmp_path / "bridge.log")
        spin_until(fake.node, lambda: bridge.proc.poll() is not None, 120)
        assert bridge.proc.returncode == 0, bridge.log()
        episode, run = [json.loads(line) for line in summary_path.read_text().splitlines()]
        assert not episode["failed"] and episode["length"] >= 1
        # the valid action always came last: every step had two rejected answers before it
        assert episode["rejected"] == 2 * episode["length"] == run["rejected"]
        assert "action rejected" in bridge.log()
        fake.node.destroy_node()
    finally:
        rclpy.shutdown()


def _pids_with(text: str) -> list[int]:
    out = subprocess.run(["pgrep", "-f", text], capture_output=True, text=True).stdout.split()
    return [int(p) for p in out if int(p) != os.getpid()]


def test_a_killed_policy_node_fails_the_run_clearly_and_leaves_no_orphans(cheetah_model, tmp_path):
    log_dir = tmp_path / "logs"
    env = ros_environment({"DMGDP_ROS_DOMAIN_ID": dds_domain(4)})
    cli = subprocess.Popen([sys.executable, "-m", "dmgdp_tools.cli", "closed-loop", "--model", str(cheetah_model),
                            "--episodes", "20", "--action-timeout", "1.0", "--log-dir", str(log_dir)],
                           stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env, cwd=ROOT)
    try:
        deadline = time.monotonic() + 120
        while not ((log_dir / "episodes.jsonl").exists() and (log_dir / "episodes.jsonl").read_text()):
            assert time.monotonic() < deadline and cli.poll() is None, "the first episode never finished"
            time.sleep(0.1)
        node_pids = _pids_with(f"model_path:={cheetah_model}")
        assert node_pids, "policy_node process not found"
        for pid in node_pids:
            os.kill(pid, signal.SIGKILL)
        out, _ = cli.communicate(timeout=60)
    finally:
        if cli.poll() is None:
            cli.kill()
    assert cli.returncode == 1, out
    summary = json.loads(out.strip().splitlines()[-1])
    assert not summary["ok"]
    assert any("policy_node died" in p for p in summary["problems"]), summary["problems"]
    # killed mid-episode: an action is missing; killed between episodes: the new episode's reset is
    # not confirmed. Either way the episode is listed as failed, not averaged into the return.
    answers = ("no valid action", "no answer from the policy")
    assert any(a in p for p in summary["problems"] for a in answers), summary["problems"]
    assert len(summary["failed_episodes"]) == 1
    assert any(a in summary["failed_episodes"][0]["reason"] for a in answers), summary["failed_episodes"]
    assert len(summary["returns"]) == len(summary["lengths"]) >= 1
    assert all(length == 1000 for length in summary["lengths"]), summary["lengths"]
    assert not _pids_with(str(log_dir)), "the bridge outlived the closed-loop command"
    assert not _pids_with(f"model_path:={cheetah_model}")


@pytest.mark.parametrize("bridges", ["one", "per-robot"])
def test_a_fleet_closed_loop_gives_each_robot_the_returns_of_its_own_single_robot_run(hopper_model, tmp_path, bridges):
    proc, summary = closed_loop(hopper_model, "--episodes", "2", "--seed", "7", "--robots", "2", "--bridges", bridges,
                                log_dir=tmp_path)
    assert proc.returncode == 0 and summary["ok"], proc.stdout + proc.stderr
    assert [r["robot"] for r in summary["robots"]] == ["robot0", "robot1"]
    bridge_logs = sorted(p.name for p in tmp_path.glob("sim_bridge*.log"))
    assert bridge_logs == (["sim_bridge.log"] if bridges == "one" else ["sim_bridge_robot0.log", "sim_bridge_robot1.log"])
    for i, robot in enumerate(summary["robots"]):
        alone = json.loads(run_cli("eval", str(hopper_model), "--episodes", "2", "--seed", str(7 + i)).stdout
                           .strip().splitlines()[-1])
        np.testing.assert_allclose(robot["returns"], alone["returns"], rtol=1e-12, atol=1e-12)
        assert robot["lengths"] == alone["lengths"] and robot["rejected"] == 0
    assert "2 robots (robot0, robot1)" in (tmp_path / "policy_node.log").read_text()


def test_the_bridge_refuses_robot_names_that_would_share_topics():
    for robots in ("[a,a]", "[a/b]"):
        proc = subprocess.run([str(BIN / "sim_bridge"), "--ros-args", "-p", f"robots:={robots}"], env=ros_environment(),
                              capture_output=True, text=True, timeout=60)
        assert proc.returncode == 1 and "parameter robots must be distinct, non-empty names" in proc.stdout + proc.stderr
