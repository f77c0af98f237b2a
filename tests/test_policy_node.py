"""The ROS 2 policy node over real DDS: the node runs as its own process (with torch made
unimportable), a test-side rclpy probe publishes observations and reads actions and diagnostics
(fixtures `start`, `node_models` and `node_env` in conftest.py)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy")
from diagnostic_msgs.msg import DiagnosticStatus  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402

from dmgdp_runtime.runtime import PolicyRuntime  # noqa: E402
from tests.helpers import ROOT  # noqa: E402
from tests.ros_helpers import (NodeProcess, call_enable, call_trigger, get_parameter, load_model,  # noqa: E402
                               params, set_parameters)

OBS = np.linspace(-1.0, 1.0, 7)


def test_actions_equal_the_runtime_and_bad_observations_are_dropped(start, node_models):
    node, probe = start(model_path=node_models["k4"], seed=3)
    reference = PolicyRuntime(node_models["k4"], seed=3)
    # the test models are --unbounded, and no limits are given: both said at WARN (the log may lag DDS)
    deadline = time.monotonic() + 10.0
    while "no action_min / action_max" not in node.log() and time.monotonic() < deadline:
        time.sleep(0.1)
    assert "WARN" in node.log() and "no bounds to check" in node.log(), node.log()
    assert "no action_min / action_max: the command limits are the model file's" in node.log(), node.log()
    for k in range(3):
        obs = OBS * (k + 1) / 3
        np.testing.assert_allclose(probe.request(obs), reference.act(obs).action, rtol=0, atol=1e-7)

    for bad in ([0.0] * 5, [], [float("nan")] * 7, [0.0] * 6 + [float("inf")]):
        probe.send(bad)
    probe.idle(0.5)
    assert len(probe.actions) == 3, "a bad observation produced an action"

    # the node keeps serving, and the dropped messages consumed no noise
    np.testing.assert_allclose(probe.request(OBS), reference.act(OBS).action, rtol=0, atol=1e-7)
    status = probe.status_where(lambda v: v["processed"] == "4")
    assert status["dropped_malformed"] == "2" and status["dropped_nonfinite"] == "2"
    assert status["received"] == "8" and status["timeouts"] == "0"
    assert status["model.algo"] == "dmgdp" and float(status["inference_p50_us"]) > 0
    assert 0.0 < float(status["ood_score"]) < 1.0 and "ood_threshold" in status  # tiny data: no quantiles
    assert status["level"] in (DiagnosticStatus.OK, DiagnosticStatus.WARN)
    assert "dropped" in node.log()  # the throttled warning


def test_watchdog_disarms_and_repeats_the_zero_action_until_enabled(start, node_models):
    node, probe = start(model_path=node_models["k1"], observation_timeout_s=0.3, on_timeout="zero")
    probe.request(OBS)
    # after 0.3 s the safe action, then again at the command rate (event mode before any input
    # period is known: timeout / 5 = 60 ms): 8 of them take about 0.8 s
    safe = probe.wait_actions(1 + 8)[1:]
    for action in safe:
        np.testing.assert_array_equal(action, [0.0, 0.0, 0.0])  # zero lies inside [-2,-1,0]..[2,1,1]
    status = probe.status_where(lambda v: v["timeouts"] == "1")
    assert status["level"] == DiagnosticStatus.WARN and status["armed"] == "false"
    count = len(probe.actions)
    probe.send(OBS)  # observations return, but without auto_resume the node stays disarmed
    probe.idle(0.3)
    assert all(np.array_equal(a, [0.0, 0.0, 0.0]) for a in probe.actions[count:])
    assert probe.status_where(lambda v: v["received"] == "2")["processed"] == "1"
    assert call_enable(probe, True).success
    since = probe.request_served(OBS, processed_before=1)
    assert any(not np.array_equal(a, [0.0, 0.0, 0.0]) for a in since), "no served action after ~/enable"


def test_auto_resume_serves_again_when_observations_return(start, node_models):
    node, probe = start(model_path=node_models["k1"], observation_timeout_s=0.3, auto_resume=True)
    probe.request(OBS)
    probe.status_where(lambda v: v["timeouts"] == "1" and v["armed"] == "true")  # timed out, still armed
    since = probe.request_served(OBS, processed_before=1)
    assert any(not np.array_equal(a, [0.0, 0.0, 0.0]) for a in since), "no served action after the timeout"


def test_enable_false_disarms_at_once_and_the_safe_action_repeats(start, node_models):
    node, probe = start(model_path=node_models["k1"], observation_timeout_s=0.5, on_timeout="hold_last")
    served = probe.request(OBS)
    assert call_enable(probe, False).success
    held = probe.wait_actions(1 + 3)[1:]
    assert all(np.array_equal(a, served) for a in held)  # hold_last: the served action
    count = len(probe.actions)
    probe.send(OBS)
    probe.idle(0.3)
    assert all(np.array_equal(a, served) for a in probe.actions[count:])  # nothing new is served
    assert probe.status_where(lambda v: v["received"] == "2")["processed"] == "1"


def test_timer_mode_acts_on_new_observations_and_repeats_the_safe_action(start, node_models):
    node, probe = start(model_path=node_models["k1"], mode="timer", rate_hz=40.0, observation_timeout_s=0.5,
                        on_timeout="hold_last")
    probe.send(OBS)
    served = probe.wait_actions(8)  # 0.2 s at 40 Hz
    # one observation: one inference, then the same command at every tick (not new noise each tick)
    assert all(np.array_equal(a, served[0]) for a in served)
    assert probe.status_where(lambda v: v["processed"] == "1")["received"] == "1"
    assert probe.status_where(lambda v: v["timeouts"] == "1")["armed"] == "false"
    # stale: the held safe action continues at the timer's rate
    held = probe.wait_actions(len(probe.actions) + 20)
    assert all(np.array_equal(a, served[0]) for a in held)


def test_a_re_armed_timer_node_waits_for_an_observation_newer_than_the_arming(start, node_models):
    node, probe = start(model_path=node_models["k1"], mode="timer", rate_hz=40.0, observation_timeout_s=5.0,
                        on_timeout="zero")
    probe.send(OBS)
    probe.status_where(lambda v: v["processed"] == "1")  # acted on (a fixed wait raced a loaded machine)
    assert call_enable(probe, False).success
    probe.send(OBS * 0.5)  # comes while disarmed: never acted on
    probe.status_where(lambda v: v["received"] == "2")  # arrived before the re-arming
    assert call_enable(probe, True).success
    count = len(probe.actions)
    probe.idle(0.3)
    assert len(probe.actions) > count and all(not a.any() for a in probe.actions[count:]), "held the safe action"
    assert probe.status_where(lambda v: v["received"] == "2")["processed"] == "1"
    probe.send(OBS * 0.25)
    probe.idle(0.3)
    assert probe.status_where(lambda v: v["received"] == "3")["processed"] == "2" and probe.actions[-1].any()


def test_reset_starts_a_new_episode_and_limits_shape_the_action(start, node_models):
    node, probe = start(model_path=node_models["k1"], action_max=[0.5, 0.5, 0.5], seed=2)
    reference = PolicyRuntime(node_models["k1"], seed=2)
    np.testing.assert_allclose(probe.request(OBS), np.minimum(reference.act(OBS).action, 0.5), atol=1e-7)
    assert call_trigger(probe, "reset").success
    reference.reset()  # the same new episode: no previous observation or action for the OOD pair
    second = reference.act(OBS * 0.5)
    np.testing.assert_allclose(probe.request(OBS * 0.5), np.minimum(second.action, 0.5), atol=1e-7)
    status = probe.status_where(lambda v: v["processed"] == "2")
    assert status["resets"] == "1"
    assert float(status["ood_score"]) == pytest.approx(float(second.ood_score), rel=1e-5)


def test_the_slew_limit_bounds_the_change_between_actions(start, node_models):
    node, probe = start(model_path=node_models["k1"], max_action_rate=0.5, seed=4)
    reference = PolicyRuntime(node_models["k1"], seed=4)
    unslewed = [reference.act(OBS).action, reference.act(-OBS).action]
    sent = time.monotonic()
    first = probe.request(OBS)
    time.sleep(0.2)
    second = probe.request(-OBS)
    bound = 0.5 * (time.monotonic() - sent)  # the node's interval between the two is shorter than this
    np.testing.assert_allclose(first, unslewed[0], atol=1e-7)
    assert np.abs(unslewed[1] - unslewed[0]).max() > bound, "the model's own change is too small to test the limit"
    assert np.abs(second - first).max() <= bound + 1e-9


def test_joint_state_observations_are_reordered_by_joint_name(start, node_models):
    joints = [f"joint{i}" for i in range(7)]
    node, probe = start(joint_state=True, model_path=node_models["k1"], observation_type="joint_state",
                        joint_names=joints, joint_state_fields=["position"], seed=1)
    reference = PolicyRuntime(node_models["k1"], seed=1)
    order = [3, 0, 6, 1, 5, 2, 4]
    msg = JointState(name=[joints[i] for i in order], position=[float(OBS[i]) for i in order],
                     velocity=[], effort=[])
    np.testing.assert_allclose(probe.request(msg), reference.act(OBS).action, rtol=0, atol=1e-7)
    probe.send(JointState(name=joints[:6], position=[0.0] * 6))  # a joint missing
    probe.idle(0.3)
    assert len(probe.actions) == 1
    assert probe.status_where(lambda v: v["dropped_malformed"] == "1")["processed"] == "1"


@pytest.mark.parametrize("executor", ["events", "single_threaded"])
def test_load_model_swaps_a_compatible_model_and_refuses_the_rest(start, node_models, executor):
    node, probe = start(model_path=node_models["k1"], executor=executor)
    probe.request(OBS)
    ok, reason = load_model(probe, node_models["corrupt"])
    assert not ok and "corrupt.onnx" in reason
    ok, reason = load_model(probe, node_models["obs5"])
    assert not ok and "dims" in reason
    probe.request(OBS)  # the old model keeps serving
    assert probe.status_where(lambda v: True)["model.algo"] == "dmgdp"
    assert get_parameter(probe, "model_path") == str(node_models["k1"])
    ok, reason = load_model(probe, node_models["dql"])
    assert ok, reason
    assert get_parameter(probe, "model_path") == str(node_models["dql"])  # the parameter names what serves
    probe.request(OBS)
    status = probe.status_where(lambda v: v["processed"] == "3")
    assert status["model.algo"] == "dql" and status["reloads"] == "1" and status["reloads_refused"] == "2"


def test_a_model_parameter_is_accepted_at_once_and_put_back_when_the_load_is_refused(start, node_models):
    node, probe = start(model_path=node_models["k1"])
    probe.request(OBS)
    ok, reason = set_parameters(probe, model_path=str(node_models["obs5"]))
    assert ok, reason  # the set answers before the load: the executor never waits for it
    status = probe.status_where(lambda v: v["reloads_refused"] == "1")
    assert status["model_path"] == str(node_models["k1"])
    deadline = time.monotonic() + 10
    while get_parameter(probe, "model_path") != str(node_models["k1"]) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert get_parameter(probe, "model_path") == str(node_models["k1"])
    assert "refused, still serving" in node.log()
    ok, reason = set_parameters(probe, model_path=str(node_models["dql"]))
    assert ok, reason
    status = probe.status_where(lambda v: v["reloads"] == "1")
    assert status["model.algo"] == "dql" and get_parameter(probe, "model_path") == str(node_models["dql"])
    probe.request(OBS)


def test_load_model_takes_only_the_model_parameters(start, node_models):
    from rcl_interfaces.srv import SetParameters
    from rclpy.parameter import Parameter

    from tests.ros_helpers import _call

    node, probe = start(model_path=node_models["k1"])
    for parameters in ([], [Parameter("rate_hz", value=5.0)], [Parameter("model_path", value=3)]):
        request = SetParameters.Request(parameters=[p.to_parameter_msg() for p in parameters])
        results = _call(probe, SetParameters, "/policy_node/load_model", request).results
        assert results and not any(r.successful for r in results), parameters
        assert "load_model takes" in results[0].reason or "must be a str" in results[0].reason
    probe.request(OBS)
    assert node.alive()


def test_the_models_joint_names_must_match_the_nodes(start, node_models, node_env, tmp_path):
    joints = ["a0", "a1", "a2"]
    node, probe = start(model_path=node_models["named"], action_joint_names=joints)
    probe.request(OBS)
    ok, reason = load_model(probe, node_models["renamed"])  # the same joints, in another order
    assert not ok and "['a1', 'a0', 'a2']" in reason
    ok, reason = load_model(probe, node_models["k1"])  # a model without names: dims and bounds decide
    assert ok, reason
    refused = NodeProcess("policy_node", params(model_path=node_models["renamed"], action_joint_names=joints),
                          tmp_path / "renamed.log", env=node_env)
    assert refused.proc.wait(60) == 1
    assert "commands the joints ['a1', 'a0', 'a2']" in refused.log() and "Traceback" not in refused.log()


def test_sigterm_stops_the_node_with_exit_code_0(ros, node_env, node_models, tmp_path):
    node = NodeProcess("policy_node", params(model_path=node_models["k1"]), tmp_path / "node.log", env=node_env)
    deadline = time.monotonic() + 30
    while "serving" not in node.log() and node.alive() and time.monotonic() < deadline:
        time.sleep(0.1)
    assert "serving" in node.log(), node.log()
    assert node.stop(signal.SIGTERM) == 0, node.log()


@pytest.mark.parametrize("model, message", [("missing.onnx", "does not exist"), ("corrupt", "could not be loaded")])
def test_the_node_refuses_to_start_on_a_bad_model(node_env, node_models, tmp_path, model, message):
    path = node_models.get(model, tmp_path / model)
    node = NodeProcess("policy_node", params(model_path=path), tmp_path / "node.log", env=node_env)
    assert node.proc.wait(60) == 1
    assert message in node.log() and str(path) in node.log()


def test_colcon_build_and_ros2_run_resolution(tmp_path, node_env, node_models):
    """colcon builds the ament_python package; after sourcing install/setup.bash, the ament index finds
    lib/dmgdp_ros/policy_node exactly as `ros2 run dmgdp_ros policy_node` does, and it runs."""
    bin_dir = os.path.dirname(sys.executable)
    build = subprocess.run([os.path.join(bin_dir, "colcon"), "build", "--base-paths", str(ROOT / "dmgdp_ros"),
                            "--build-base", str(tmp_path / "build"), "--install-base", str(tmp_path / "install")],
                           cwd=tmp_path, capture_output=True, text=True, timeout=300, env=node_env)
    assert build.returncode == 0, build.stdout + build.stderr
    script = (f"source {tmp_path}/install/setup.bash && python -c \"from ament_index_python.packages import "
              f"get_package_prefix; print(get_package_prefix('dmgdp_ros'))\"")
    env = dict(node_env, PATH=f"{bin_dir}{os.pathsep}{node_env['PATH']}")
    found = subprocess.run(["bash", "-c", script], capture_output=True, text=True, env=env, timeout=60)
    assert found.returncode == 0, found.stderr
    prefix = found.stdout.strip().splitlines()[-1]
    assert prefix == str(tmp_path / "install" / "dmgdp_ros")
    executable = os.path.join(prefix, "lib", "dmgdp_ros", "policy_node")
    assert os.access(executable, os.X_OK)
    run = subprocess.Popen(["bash", "-c", f"source {tmp_path}/install/setup.bash && exec {executable} "
                            f"--ros-args -p model_path:={node_models['k1']}"], stdout=subprocess.PIPE,
                           stderr=subprocess.STDOUT, text=True, env=env)
    try:
        line = ""
        deadline = time.monotonic() + 30
        while "serving" not in line and time.monotonic() < deadline:
            line = run.stdout.readline()
            assert line or run.poll() is None, "the colcon-installed node exited early"
        assert "serving" in line
    finally:
        run.send_signal(signal.SIGINT)
        assert run.wait(10) == 0


@pytest.mark.parametrize("package", ["dmgdp_ros", "sim_bridge"])
def test_package_xml_passes_catkin_pkg_validation(package):
    """A malformed package.xml silently demotes an ament_python package to a plain Python one."""
    from catkin_pkg.package import parse_package

    pkg = parse_package(str(ROOT / package))
    pkg.validate()
    assert pkg.name == package and pkg.get_build_type() == "ament_python"
    assert (ROOT / package / "resource" / package).exists()
    assert f"$base/lib/{package}" in (ROOT / package / "setup.cfg").read_text()


def test_the_example_params_file_lists_every_parameter_with_its_default():
    """The parameters YAML is the schema's: every parameter, each at its default (the model path aside)."""
    import yaml

    from dmgdp_runtime.node_params import PolicyNodeParameters, typed

    values = yaml.safe_load((ROOT / "dmgdp_ros" / "config" / "policy_node.yaml").read_text())["/**"]["ros__parameters"]
    names = [f.name for f in PolicyNodeParameters.fields()]
    assert sorted(values) == sorted(names)
    for name, value in values.items():
        if name != "model_path":
            assert typed(name, value) == PolicyNodeParameters.default(name), name
