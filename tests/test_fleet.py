"""One policy node serving a fleet: each robot under its namespace, batched inference, and nothing
of one robot (a bad message, a disarm, a timeout) reaching another's actions. Real DDS, real processes."""

from __future__ import annotations

import time

import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy")
from std_srvs.srv import SetBool  # noqa: E402

from dmgdp_runtime.runtime import PolicyRuntime  # noqa: E402
from tests.ros_helpers import NodeProcess, Probe, _call, call_trigger, params, spin_until  # noqa: E402

ROBOTS = ["r0", "r1", "r2"]


@pytest.fixture
def fleet(ros, node_env, node_models, tmp_path):
    """fleet(**parameters) -> (NodeProcess, {robot: Probe}), torn down after the test."""
    started = []

    def _start(**parameters):
        # an earlier fleet's probes would still subscribe to /rN/action, and the new node's count of
        # action subscribers would pass on them before it has matched the new probes
        for _, probes in started:
            for probe in probes.values():
                probe.close()
        parameters.setdefault("qos_depth", 10)
        parameters.setdefault("observation_timeout_s", 60.0)
        parameters.setdefault("model_path", node_models["k4"])
        node = NodeProcess("policy_node", params(robots=ROBOTS, **parameters),
                           tmp_path / f"fleet{len(started)}.log", env=node_env)
        probes = {name: Probe(namespace=name) for name in ROBOTS}
        started.append((node, probes))
        for probe in probes.values():
            probe.connect(node, served=True)  # the first batch goes to all three at once: none may miss it
        return node, probes

    yield _start
    for node, probes in started:
        for probe in probes.values():
            probe.close()
        assert node.stop() == 0, node.log()


def _robot_status(probe: Probe, robot: str, condition=lambda v: True) -> dict:
    return probe.status_where(lambda v: v.get("robot") == robot and condition(v))


def _all_answer(probes: dict, observations: dict, timeout: float = 10.0) -> dict:
    """Send every robot its observation at once (one batch), then wait for each one's action."""
    before = {name: len(probe.actions) for name, probe in probes.items()}
    for name, obs in observations.items():
        probes[name].send(obs)
    any_probe = next(iter(probes.values()))
    assert spin_until(any_probe.node, lambda: all(
        (rclpy.spin_once(p.node, timeout_sec=0.0) or True) and len(p.actions) > before[n]
        for n, p in probes.items() if n in observations), timeout), "not every robot got its action"
    return {name: probes[name].actions[-1] for name in observations}


def test_each_robot_of_a_fleet_gets_what_a_single_robot_node_with_its_seed_would_send(fleet, node_models):
    node, probes = fleet(seed=5)
    references = {name: PolicyRuntime(node_models["k4"], seed=5 + i) for i, name in enumerate(ROBOTS)}
    rng = np.random.default_rng(0)
    for step in range(3):
        observations = {name: rng.uniform(-1, 1, 7) for name in ROBOTS}
        actions = _all_answer(probes, observations)
        for name in ROBOTS:
            np.testing.assert_allclose(actions[name], references[name].act(observations[name]).action,
                                       rtol=0, atol=1e-7)
    # a robot's malformed message is its own: counted there, and the others are served as before
    probes["r1"].send([1.0, 2.0])
    assert _robot_status(probes["r1"], "r1", lambda v: v["dropped_malformed"] == "1")["processed"] == "3"
    assert _robot_status(probes["r0"], "r0")["dropped_malformed"] == "0"
    observations = {name: rng.uniform(-1, 1, 7) for name in ("r0", "r2")}
    actions = _all_answer(probes, observations)
    for name in ("r0", "r2"):
        np.testing.assert_allclose(actions[name], references[name].act(observations[name]).action, rtol=0, atol=1e-7)


def test_the_window_by_default_is_none_for_a_natively_planned_model_and_2_ms_for_others(fleet, node_models):
    native = PolicyRuntime(node_models["k1"]).backend == "native"
    node, probes = fleet(model_path=str(node_models["k1"]))
    rng = np.random.default_rng(1)
    _all_answer(probes, {name: rng.uniform(-1, 1, 7) for name in ROBOTS})
    status = _robot_status(probes["r0"], "r0", lambda v: int(v["batches"]) >= (3 if native else 1))
    assert status["batch_window_s"] == ("0" if native else "0.002"), status
    if native:  # no window: the three observations sent at once were three calls, not one batch
        assert status["batches"] == "3", status
    for parameters, window in ((dict(model_path=str(node_models["k1"]), backend="onnxruntime"), "0.002"),
                               (dict(model_path=str(node_models["k1"]), batch_window_s=0.005), "0.005"),
                               (dict(), "0.002")):
        assert node.stop() == 0, node.log()  # one fleet on these topics at a time: the status read is its own
        node, probes = fleet(**parameters)
        assert _robot_status(probes["r0"], "r0")["batch_window_s"] == window, parameters
    # the K = 4 model's window batches: two robots' observations sent together share one call (a robot
    # descheduled past the window splits them now and then, so three tries; without a window, never)
    shared = []
    for served in range(3):
        before = int(_robot_status(probes["r0"], "r0", lambda v: int(v["processed"]) == served)["batches"])
        _all_answer(probes, {name: rng.uniform(-1, 1, 7) for name in ("r0", "r1")})
        after = int(_robot_status(probes["r0"], "r0", lambda v: int(v["processed"]) == served + 1)["batches"])
        shared.append(after - before == 1)
        if shared[-1]:
            break
    assert any(shared), shared


def test_disarming_or_resetting_one_robot_leaves_the_others_serving(fleet, node_models):
    node, probes = fleet(seed=0)
    obs = np.linspace(-1, 1, 7)
    _all_answer(probes, {name: obs for name in ROBOTS})
    before = len(probes["r1"].actions)
    assert _call(probes["r1"], SetBool, "/policy_node/r1/enable", SetBool.Request(data=False)).success
    assert spin_until(probes["r1"].node, lambda: len(probes["r1"].actions) > before, 5.0)
    np.testing.assert_array_equal(probes["r1"].actions[-1], np.zeros(3))  # its safe action
    assert _robot_status(probes["r1"], "r1", lambda v: v["armed"] == "false")
    assert _robot_status(probes["r0"], "r0")["armed"] == "true"  # any status after r1's disarm
    probes["r0"].request(obs)  # r0 is still served
    assert call_trigger(probes["r2"], "r2/reset").success
    assert _robot_status(probes["r2"], "r2", lambda v: v["resets"] == "1")
    assert _robot_status(probes["r0"], "r0")["resets"] == "0"
    assert _call(probes["r0"], SetBool, "/policy_node/enable", SetBool.Request(data=True)).success  # all at once
    assert _robot_status(probes["r1"], "r1", lambda v: v["armed"] == "true")


def test_a_silent_robot_times_out_alone(fleet):
    node, probes = fleet(observation_timeout_s=2.0)  # long enough that r0's stream never pauses that long
    obs = np.linspace(-1, 1, 7)
    _all_answer(probes, {name: obs for name in ROBOTS})
    deadline = time.monotonic() + 20.0
    while "r1: no valid observation" not in node.log() and time.monotonic() < deadline:
        probes["r0"].request(obs)  # r0 keeps streaming, r1 and r2 fall silent
        probes["r0"].idle(0.05)
    status = _robot_status(probes["r1"], "r1", lambda v: v["timeouts"] == "1")
    assert status["armed"] == "false" and status["level"] != 0
    status = _robot_status(probes["r0"], "r0")
    assert status["timeouts"] == "0" and status["armed"] == "true"
    probes["r0"].request(obs)


def test_bench_ros_compares_a_fleet_node_with_single_robot_nodes(ros, node_models):
    import json

    from tests.helpers import run_cli

    proc = run_cli("bench", "ros", "--model", str(node_models["k1"]), "--robots", "2", "--rate-hz", "20",
                   "--seconds", "1", timeout=300)
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    for setup in ("fleet", "single"):
        for key in ("rtt_p50_us", "rtt_p99_us", "late_fraction", "max_rate_hz", "rss_mb", "actions_per_s",
                    "cpu_us_per_action"):
            assert np.isfinite(result[f"{setup}_{key}"]), (setup, key, result)
        # one action per observation: 2 robots x 20 Hz at most (a little slack for the window's edges),
        # and on a loaded machine still a good share of it
        assert 0.2 * 40 <= result[f"{setup}_actions_per_s"] <= 1.25 * 40, (setup, result)
        assert 0 < result[f"{setup}_rtt_p50_us"] <= result[f"{setup}_rtt_p99_us"], (setup, result)
        assert 0.0 <= result[f"{setup}_late_fraction"] <= 1.0 and result[f"{setup}_rss_mb"] > 10
    assert result["single_rss_mb"] > result["fleet_rss_mb"]  # two processes against one


class _CapacityOf:
    """A set-up that holds any per-robot rate up to `capacity_hz`: what _highest_rate searches."""

    def __init__(self, capacity_hz: float):
        self.capacity_hz, self.tried = capacity_hz, []

    def run(self, rate_hz: float, seconds: float) -> dict:
        self.tried.append(rate_hz)
        return {"late_fraction": 0.0 if rate_hz <= self.capacity_hz else 0.2}


def test_the_highest_rate_is_searched_up_from_a_rate_that_holds_and_down_from_one_that_does_not():
    from dmgdp_tools.bench_fleet import MAX_RATE_HZ, _highest_rate

    # the doubling ladder brackets the capacity, then three bisections narrow the bracket to an eighth
    up = _CapacityOf(450.0)
    assert _highest_rate(up, 50.0, holds=True, seconds=1.0) == 450.0
    assert up.tried == [100.0, 200.0, 400.0, 800.0, 600.0, 500.0, 450.0]
    down = _CapacityOf(15.0)
    assert _highest_rate(down, 50.0, holds=False, seconds=1.0) == 14.0625
    assert down.tried == [25.0, 12.5, 18.75, 15.625, 14.0625]
    assert _highest_rate(_CapacityOf(0.1), 50.0, holds=False, seconds=1.0) == 0.0
    capped = _CapacityOf(10 * MAX_RATE_HZ)  # the ramp's ceiling has no bracket to refine
    assert _highest_rate(capped, 50.0, holds=True, seconds=1.0) == MAX_RATE_HZ and capped.tried[-1] == MAX_RATE_HZ


def test_the_cpu_time_of_a_serving_process_is_read_from_its_proc_stat():
    import subprocess
    import sys

    from dmgdp_tools.bench_fleet import cpu_s

    # a child that burns CPU, says how much its process has used, and waits; the parent must read the same
    burn = ("import sys, time\nend = time.process_time() + 0.3\nwhile time.process_time() < end: pass\n"
            "print(time.process_time(), flush=True)\nsys.stdin.read()")
    proc = subprocess.Popen([sys.executable, "-c", burn], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        used = float(proc.stdout.readline())
        assert used >= 0.3
        assert abs(cpu_s([proc.pid]) - used) < 0.03  # the clock tick's resolution, and a little
        assert abs(cpu_s([proc.pid, proc.pid]) - 2 * used) < 0.06  # summed over the processes
    finally:
        proc.stdin.close()
        proc.wait(timeout=10)
