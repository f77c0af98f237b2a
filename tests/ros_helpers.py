"""Real DDS for the tests: nodes as subprocesses, the test-side rclpy probe of the policy node,
loopback-only discovery."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from lifecycle_msgs.msg import State, Transition
from lifecycle_msgs.srv import ChangeState, GetState
from rcl_interfaces.srv import GetParameters, SetParameters, SetParametersAtomically
from rclpy.parameter import Parameter, parameter_value_to_python
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray
from std_srvs.srv import SetBool, Trigger

from dmgdp_runtime.dds import wait_for_peer
from dmgdp_runtime.processes import DOMAIN_ENV, stop_process

BIN = Path(sys.executable).parent
DOMAIN_BLOCK = 20  # DDS domains per test process: the probe's, the CLI's, and the tests that pin their own


def dds_domain(offset: int) -> str:
    """A DDS domain of this test process's own block: pytest-xdist workers of one run take consecutive
    blocks (never the same), a lone pytest a block by its pid, so that concurrent runs rarely meet."""
    assert 0 <= offset < DOMAIN_BLOCK
    worker = os.environ.get("PYTEST_XDIST_WORKER", "")
    run = os.environ.get("PYTEST_XDIST_TESTRUNUID")
    index = int(worker[2:]) if worker.startswith("gw") else 0
    blocks = (230 - 10) // DOMAIN_BLOCK  # domains 10..229 (232 is the highest the default ports allow)
    block = (index + (int(run, 16) if run else os.getpid())) % blocks
    return str(10 + DOMAIN_BLOCK * block + offset)


# The probe's domain, on loopback only: no DDS traffic leaves this machine. Every `dmgdp` the tests
# start (closed loop, benchmarks) serves on the next domain unless the test pins another. Set, not
# defaulted: xdist's workers inherit the environment of the controller, which imports this module too.
ROS_ENV = {"ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST", "ROS_DOMAIN_ID": dds_domain(0)}
os.environ[DOMAIN_ENV] = dds_domain(1)


def ros_environment(extra: dict | None = None) -> dict:
    return dict(os.environ, **ROS_ENV, OMP_NUM_THREADS="1", **(extra or {}))


def torch_blocker(folder: Path) -> Path:
    """A folder to put first on PYTHONPATH: `import torch` there fails loudly, so a process that
    serves with it on its path proves it never imports torch."""
    package = folder / "torch"
    package.mkdir(parents=True, exist_ok=True)
    # ModuleNotFoundError named "torch", as on a machine without it
    (package / "__init__.py").write_text(
        'raise ModuleNotFoundError("torch must not be imported by this process", name="torch")\n')
    return folder


class NodeProcess:
    """A console-script node started as its own process; its log goes to a file for the failure message.
    Every one started is stopped after its test, whatever the test did (conftest's `no_orphans`)."""

    started: list["NodeProcess"] = []

    def __init__(self, executable: str, ros_args: list[str], log: Path, env: dict | None = None,
                 args: list[str] | None = None, prefix: list[str] | None = None):
        """`prefix`: a command the node runs under (e.g. setpriv, to start it without a capability)."""
        NodeProcess.started.append(self)
        self.log_path = log
        self._log = open(log, "w")
        command = [*(prefix or []), str(BIN / executable), *(args or [])]
        if ros_args:
            command += ["--ros-args", *ros_args]
        self.proc = subprocess.Popen(command, stdout=self._log, stderr=subprocess.STDOUT, env=env or ros_environment())

    def log(self) -> str:
        if not self._log.closed:
            self._log.flush()
        return self.log_path.read_text()

    def alive(self) -> bool:
        return self.proc.poll() is None

    def stop(self, sig=signal.SIGINT, timeout: float = 10.0) -> int:
        code = stop_process(self.proc, sig, timeout)
        self._log.close()
        return code


def params(**values) -> list[str]:
    out = []
    for name, value in values.items():
        if isinstance(value, (list, tuple)):  # strings quoted: an entry may hold brackets, commas, spaces
            value = "[" + ",".join(json.dumps(v) if isinstance(v, str) and not v.isidentifier() else str(v)
                                   for v in value) + "]"
        out += ["-p", f"{name}:={value}"]
    return out


def spin_until(node, condition, timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if condition():
            return True
        rclpy.spin_once(node, timeout_sec=0.02)
    return condition()


class Probe:
    """The robot side of the node: publishes observations, collects actions and diagnostics."""

    def __init__(self, joint_state: bool = False, namespace: str = ""):
        """`namespace`: one robot of a fleet node (its topics under /namespace)."""
        self.node = rclpy.create_node(f"probe_{uuid.uuid4().hex[:8]}")
        qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        prefix = f"/{namespace}/" if namespace else ""
        self.namespace = namespace
        self.obs_pub = self.node.create_publisher(JointState if joint_state else Float64MultiArray,
                                                  prefix + "observation", qos)
        self.actions: list[np.ndarray] = []
        self.action_sub = self.node.create_subscription(Float64MultiArray, prefix + "action",
                                                        lambda m: self.actions.append(np.array(m.data)), qos)
        self.statuses: list[DiagnosticStatus] = []
        self.node.create_subscription(DiagnosticArray, "/diagnostics", lambda m: self.statuses.extend(m.status), 10)
        self._clients: dict = {}

    def connect(self, node: NodeProcess, timeout: float = 30.0, served: bool = False) -> None:
        """Wait until the node's topics and ours are matched. Our side seeing the node's action publisher
        does not mean the node's side has matched our subscription yet (each side discovers the other on
        its own), and an action sent before that is lost: with `served`, also wait for the node's
        diagnostics to count us among its action subscribers (a configured node)."""
        assert wait_for_peer(self.node, self.obs_pub, self.action_sub, timeout), \
            f"the policy node did not appear on DDS within {timeout} s:\n{node.log()}"
        if served:
            self.status_where(lambda v: v.get("robot", "") == self.namespace
                              and int(v.get("action_subscribers", "0")) >= 1, timeout)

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

    def request_served(self, msg, processed_before: int, timeout: float = 10.0) -> list[np.ndarray]:
        """Like `request`, on a node that may also be publishing safe actions: sends `msg`, waits for the
        node's processed count to pass `processed_before`, returns every action received since the send."""
        before = len(self.actions)
        self.send(msg)
        self.status_where(lambda v: int(v["processed"]) > processed_before, timeout)
        return self.actions[before:]

    def idle(self, seconds: float) -> None:
        spin_until(self.node, lambda: False, seconds)

    def wait_actions(self, count: int, timeout: float = 10.0) -> list[np.ndarray]:
        """Spin until `count` actions have come in all told (a count, not a time window: a loaded
        machine stretches the node's timer, which is the benchmark's business, not a test's)."""
        assert spin_until(self.node, lambda: len(self.actions) >= count, timeout), \
            f"{len(self.actions)} actions within {timeout} s, expected {count}"
        return list(self.actions)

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

    def client(self, srv_type, name: str):
        """One client per service, kept: a new client's response channel must be matched again."""
        key = (srv_type, name)
        if key not in self._clients:
            self._clients[key] = self.node.create_client(srv_type, name)
        return self._clients[key]

    def close(self) -> None:
        """Idempotent: a fixture may close a probe early and again at teardown."""
        if self.node is not None:
            self.node.destroy_node()
            self.node = None


def load_model(probe: Probe, path, sha256: str | None = None, node: str = "policy_node") -> tuple[bool, str]:
    """~/load_model: answers once the model serves, or why it was refused."""
    parameters = [Parameter("model_path", value=str(path))]
    if sha256 is not None:
        parameters.append(Parameter("model_sha256", value=sha256))
    request = SetParameters.Request(parameters=[p.to_parameter_msg() for p in parameters])
    results = _call(probe, SetParameters, f"/{node}/load_model", request, resend_s=None).results
    assert len(results) == len(parameters) and len({(r.successful, r.reason) for r in results}) == 1
    return results[0].successful, results[0].reason


def set_parameters(probe: Probe, node: str = "policy_node", **values) -> tuple[bool, str]:
    """One atomic parameter set (sent once: a model set is a counted reload); its answer (for a model:
    accepted, the load follows)."""
    request = SetParametersAtomically.Request(parameters=[Parameter(k, value=v).to_parameter_msg()
                                                          for k, v in values.items()])
    result = _call(probe, SetParametersAtomically, f"/{node}/set_parameters_atomically", request,
                   resend_s=None).result
    return result.successful, result.reason


def get_parameter(probe: Probe, name: str, node: str = "policy_node"):
    answer = _call(probe, GetParameters, f"/{node}/get_parameters", GetParameters.Request(names=[name]))
    return parameter_value_to_python(answer.values[0])


def call_enable(probe: Probe, enabled: bool, node: str = "policy_node"):
    return _call(probe, SetBool, f"/{node}/enable", SetBool.Request(data=enabled))


def call_trigger(probe: Probe, service: str, node: str = "policy_node"):
    """A Trigger service (a reset is counted: sent once)."""
    return _call(probe, Trigger, f"/{node}/{service}", Trigger.Request(), resend_s=None)


def _call(probe: Probe, srv_type, name: str, request, timeout_s: float = 30.0, resend_s: float | None = 5.0):
    """One service call, answered within `timeout_s`. A node's services exist before its executor spins:
    on a loaded machine the first answer after a start can take many seconds. And DDS matches a service's
    response channel on its own: a server that has not yet matched a client's response reader waits
    briefly, then drops the answer. So a call whose repeat changes nothing is sent again every `resend_s`
    until an answer comes; `resend_s=None` sends once (a call that is counted, or has an effect)."""
    client = probe.client(srv_type, name)
    deadline = time.monotonic() + timeout_s
    assert client.wait_for_service(timeout_sec=timeout_s), f"no service {name}"
    futures, next_send = [], 0.0
    try:
        while time.monotonic() < deadline:
            if not futures or (resend_s is not None and time.monotonic() >= next_send):
                futures.append(client.call_async(request))
                next_send = time.monotonic() + (resend_s or 0.0)
            rclpy.spin_once(probe.node, timeout_sec=0.02)
            for future in futures:
                if future.done():
                    return future.result()
        raise AssertionError(f"{name} did not answer within {timeout_s} s")
    finally:
        for future in futures:
            if not future.done():
                client.remove_pending_request(future)


_TRANSITION_GOAL = {Transition.TRANSITION_CONFIGURE: State.PRIMARY_STATE_INACTIVE,
                    Transition.TRANSITION_CLEANUP: State.PRIMARY_STATE_UNCONFIGURED,
                    Transition.TRANSITION_ACTIVATE: State.PRIMARY_STATE_ACTIVE,
                    Transition.TRANSITION_DEACTIVATE: State.PRIMARY_STATE_INACTIVE,
                    Transition.TRANSITION_UNCONFIGURED_SHUTDOWN: State.PRIMARY_STATE_FINALIZED,
                    Transition.TRANSITION_INACTIVE_SHUTDOWN: State.PRIMARY_STATE_FINALIZED,
                    Transition.TRANSITION_ACTIVE_SHUTDOWN: State.PRIMARY_STATE_FINALIZED}


def lifecycle_state(probe: Probe, node: str = "policy_node") -> int:
    return _call(probe, GetState, f"/{node}/get_state", GetState.Request()).current_state.id


def change_state(probe: Probe, transition_id: int, node: str = "policy_node") -> bool:
    """A lifecycle transition, sent once (a repeat is another transition). Its answer can be dropped as
    any service's can (see `_call`); then the node's state says whether it took place: every valid
    transition moves the node to its goal state from another."""
    before = lifecycle_state(probe, node)
    try:
        return _call(probe, ChangeState, f"/{node}/change_state",
                     ChangeState.Request(transition=Transition(id=transition_id)), resend_s=None).success
    except AssertionError:
        goal = _TRANSITION_GOAL.get(transition_id)
        after = lifecycle_state(probe, node)
        return goal is not None and after == goal != before
