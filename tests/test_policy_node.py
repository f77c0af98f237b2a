"""The ROS 2 policy node over real DDS: the node runs as its own process (with torch made
unimportable), a test-side rclpy probe publishes observations and reads actions and diagnostics."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
import uuid

import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy")
from rclpy.parameter import Parameter  # noqa: E402
from rclpy.parameter_client import AsyncParameterClient  # noqa: E402
from rclpy.qos import QoSProfile, ReliabilityPolicy  # noqa: E402
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402
from std_msgs.msg import Float64MultiArray  # noqa: E402

from export.onnx_export import export_checkpoint  # noqa: E402
from export.runtime import PolicyRuntime  # noqa: E402
from tests.conftest import ROOT  # noqa: E402
from tests.ros_helpers import ROS_ENV, NodeProcess, params, ros_environment, spin_until, torch_blocker  # noqa: E402
from tests.test_export import train_tiny  # noqa: E402

OBS = np.linspace(-1.0, 1.0, 7)


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    root = tmp_path_factory.mktemp("node_models")
    paths = {}
    for name, algo, obs_dim, k in (("k4", "dmgdp", 7, 4), ("k1", "dmgdp", 7, 1), ("dql", "dql", 7, 1),
                                   ("obs5", "dmgdp", 5, 1)):
        paths[name] = root / f"{name}.onnx"
        export_checkpoint(train_tiny(root / name, algo=algo, obs_dim=obs_dim), paths[name], candidates=k)
    (root / "corrupt.onnx").write_bytes(paths["k1"].read_bytes()[:500])
    paths["corrupt"] = root / "corrupt.onnx"
    return paths


@pytest.fixture(scope="module")
def ros(tmp_path_factory):
    os.environ.update(ROS_ENV)
    rclpy.init()
    yield
    rclpy.shutdown()


@pytest.fixture
def node_env(tmp_path):
    blocker = torch_blocker(tmp_path / "no_torch")
    return ros_environment({"PYTHONPATH": str(blocker)})


class Probe:
    """The robot side of the node: publishes observations, collects actions and diagnostics."""

    def __init__(self, joint_state: bool = False):
        self.node = rclpy.create_node(f"probe_{uuid.uuid4().hex[:8]}")
        qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        self.obs_pub = self.node.create_publisher(JointState if joint_state else Float64MultiArray, "observation", qos)
        self.actions: list[np.ndarray] = []
        self.node.create_subscription(Float64MultiArray, "action", lambda m: self.actions.append(np.array(m.data)), qos)
        self.statuses: list[DiagnosticStatus] = []
        self.node.create_subscription(DiagnosticArray, "/diagnostics", lambda m: self.statuses.extend(m.status), 10)

    def connect(self, node: NodeProcess, timeout: float = 30.0) -> None:
        ok = spin_until(self.node, lambda: self.obs_pub.get_subscription_count() > 0
                        and self.node.count_publishers("action") > 0, timeout)
        assert ok, f"the policy node did not appear on DDS within {timeout} s:\n{node.log()}"

    def send(self, msg) -> None:
        if not isinstance(msg, JointState):
            msg = Float64MultiArray(data=[float(v) for v in msg])
        self.obs_pub.publish(msg)

    def request(self, msg, timeout: float = 10.0) -> np.ndarray:
        before = len(self.actions)
        self.send(msg)
        assert spin_until(self.node, lambda: len(self.actions) > before, timeout), "no action came back"
        assert len(self.actions) == before + 1
        return self.actions[-1]

    def idle(self, seconds: float) -> None:
        spin_until(self.node, lambda: False, seconds)

    def status_where(self, condition, timeout: float = 10.0) -> dict:
        """The values of the first diagnostics status (from now on) that satisfies `condition`."""
        self.statuses.clear()
        found = {}

        def check():
            for status in self.statuses:
                values = {kv.key: kv.value for kv in status.values}
                values["level"], values["message"] = status.level, status.message
                if condition(values):
                    found.update(values)
                    return True
            return False

        assert spin_until(self.node, check, timeout), f"no matching diagnostics; last: {self.statuses[-1:]}"
        return found

    def close(self) -> None:
        self.node.destroy_node()


@pytest.fixture
def start(ros, node_env, tmp_path):
    """start(**parameters) -> (NodeProcess, Probe), both torn down after the test (the node by SIGINT, exit 0)."""
    started = []

    def _start(joint_state=False, **parameters):
        parameters.setdefault("qos_depth", 10)
        # the watchdog only where a test asks for it: on a loaded machine a pause could fire it
        parameters.setdefault("observation_timeout_s", 60.0)
        node = NodeProcess("policy_node", params(**parameters), tmp_path / f"node{len(started)}.log", env=node_env)
        probe = Probe(joint_state)
        started.append((node, probe))
        probe.connect(node)
        return node, probe

    yield _start
    for node, probe in started:
        probe.close()
        code = node.stop(signal.SIGINT)
        assert code == 0, f"policy_node exited {code} on SIGINT:\n{node.log()}"


def test_actions_equal_the_runtime_and_bad_observations_are_dropped(start, models):
    node, probe = start(model_path=models["k4"], seed=3)
    reference = PolicyRuntime(models["k4"], seed=3)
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


def test_watchdog_publishes_the_zero_action_once_then_stays_silent(start, models):
    node, probe = start(model_path=models["k1"], observation_timeout_s=0.3, on_timeout="zero")
    probe.request(OBS)
    probe.idle(1.5)
    assert len(probe.actions) == 2, f"expected one safe action after the timeout, got {len(probe.actions) - 1}"
    np.testing.assert_array_equal(probe.actions[-1], [0.0, 0.0, 0.0])  # zero lies inside [-2,-1,0]..[2,1,1]
    status = probe.status_where(lambda v: v["timeouts"] == "1")
    assert status["level"] == DiagnosticStatus.WARN
    probe.request(OBS)  # observations return: the node serves again
    assert probe.status_where(lambda v: v["processed"] == "2")["level"] != DiagnosticStatus.ERROR


def test_timer_mode_acts_at_its_rate_and_holds_on_timeout(start, models):
    node, probe = start(model_path=models["k1"], mode="timer", rate_hz=40.0, observation_timeout_s=0.5,
                        on_timeout="hold")
    probe.send(OBS)
    probe.idle(1.5)
    served = len(probe.actions)
    assert served >= 10, f"timer mode at 40 Hz served only {served} actions in 0.5 s of fresh data"
    np.testing.assert_array_equal(probe.actions[-1], probe.actions[-2])  # the held action, once
    probe.idle(0.5)
    assert len(probe.actions) == served, "the node kept publishing on stale data"


def test_joint_state_observations_are_reordered_by_joint_name(start, models):
    joints = [f"joint{i}" for i in range(7)]
    node, probe = start(joint_state=True, model_path=models["k1"], observation_type="joint_state",
                        joint_names=joints, joint_state_fields=["position"], seed=1)
    reference = PolicyRuntime(models["k1"], seed=1)
    order = [3, 0, 6, 1, 5, 2, 4]
    msg = JointState(name=[joints[i] for i in order], position=[float(OBS[i]) for i in order],
                     velocity=[], effort=[])
    np.testing.assert_allclose(probe.request(msg), reference.act(OBS).action, rtol=0, atol=1e-7)
    probe.send(JointState(name=joints[:6], position=[0.0] * 6))  # a joint missing
    probe.idle(0.3)
    assert len(probe.actions) == 1
    assert probe.status_where(lambda v: v["dropped_malformed"] == "1")["processed"] == "1"


def _set_model(probe: Probe, path) -> tuple[bool, str]:
    client = AsyncParameterClient(probe.node, "policy_node")
    assert client.wait_for_services(10.0)
    future = client.set_parameters([Parameter("model_path", value=str(path))])
    rclpy.spin_until_future_complete(probe.node, future, timeout_sec=10.0)
    result = future.result().results[0]
    return result.successful, result.reason


def test_model_reload_swaps_a_compatible_model_and_refuses_the_rest(start, models):
    node, probe = start(model_path=models["k1"])
    probe.request(OBS)
    ok, reason = _set_model(probe, models["corrupt"])
    assert not ok and "corrupt.onnx" in reason
    ok, reason = _set_model(probe, models["obs5"])
    assert not ok and "dims" in reason
    probe.request(OBS)  # the old model keeps serving
    assert probe.status_where(lambda v: True)["model.algo"] == "dmgdp"
    ok, reason = _set_model(probe, models["dql"])
    assert ok, reason
    probe.request(OBS)
    status = probe.status_where(lambda v: v["processed"] == "3")
    assert status["model.algo"] == "dql" and status["reloads"] == "1" and status["reloads_refused"] == "2"


def test_sigterm_stops_the_node_with_exit_code_0(ros, node_env, models, tmp_path):
    node = NodeProcess("policy_node", params(model_path=models["k1"]), tmp_path / "node.log", env=node_env)
    deadline = time.monotonic() + 30
    while "serving" not in node.log() and node.alive() and time.monotonic() < deadline:
        time.sleep(0.1)
    assert "serving" in node.log(), node.log()
    assert node.stop(signal.SIGTERM) == 0, node.log()


@pytest.mark.parametrize("model, message", [("missing.onnx", "does not exist"), ("corrupt", "could not be loaded")])
def test_the_node_refuses_to_start_on_a_bad_model(node_env, models, tmp_path, model, message):
    path = models.get(model, tmp_path / model)
    node = NodeProcess("policy_node", params(model_path=path), tmp_path / "node.log", env=node_env)
    assert node.proc.wait(60) == 1
    assert message in node.log() and str(path) in node.log()


def test_colcon_build_and_ros2_run_resolution(tmp_path, node_env, models):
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
                            f"--ros-args -p model_path:={models['k1']}"], stdout=subprocess.PIPE,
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


def test_the_example_params_file_lists_every_parameter_with_its_declared_type():
    import yaml

    from dmgdp_ros.policy_node import PARAMETERS, _typed

    values = yaml.safe_load((ROOT / "dmgdp_ros" / "config" / "policy_node.yaml").read_text())
    values = values["policy_node"]["ros__parameters"]
    assert set(values) == set(PARAMETERS)
    for name, value in values.items():
        _typed(name, value, PARAMETERS[name][1])  # raises on a value of the wrong type
