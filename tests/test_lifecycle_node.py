"""The policy node as a managed (lifecycle) node over real DDS: transitions driven through its
lifecycle services as a lifecycle manager drives them, the safe action on each way out of active,
on a stop signal, and an incompatible QoS reported."""

from __future__ import annotations

import signal

import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy")
from lifecycle_msgs.msg import State, Transition  # noqa: E402

from tests.ros_helpers import (NodeProcess, Probe, _call, call_enable, change_state, lifecycle_state,  # noqa: E402
                               params, spin_until)

OBS = np.linspace(-1.0, 1.0, 7)
ZERO = [0.0, 0.0, 0.0]  # inside the tiny models' action bounds [-2,-1,0]..[2,1,1]


@pytest.fixture
def managed(ros, node_env, node_models, tmp_path):
    """A node started with autostart false, and a probe; the node is stopped by SIGTERM afterwards."""
    node = NodeProcess("policy_node", params(model_path=node_models["k1"], autostart=False, qos_depth=10,
                                             observation_timeout_s=60.0), tmp_path / "node.log", env=node_env)
    probe = Probe()
    yield node, probe
    probe.close()
    assert node.stop(signal.SIGTERM) == 0, node.log()


def test_it_serves_only_while_active_and_sends_the_safe_action_on_the_way_out(managed):
    node, probe = managed
    assert lifecycle_state(probe) == State.PRIMARY_STATE_UNCONFIGURED
    assert change_state(probe, Transition.TRANSITION_CONFIGURE)
    assert lifecycle_state(probe) == State.PRIMARY_STATE_INACTIVE
    probe.connect(node)
    probe.send(OBS)
    probe.idle(0.5)
    assert probe.actions == [], "an inactive node published"

    assert change_state(probe, Transition.TRANSITION_ACTIVATE)
    served = probe.request(OBS)
    assert not np.array_equal(served, ZERO)

    assert change_state(probe, Transition.TRANSITION_DEACTIVATE)
    assert spin_until(probe.node, lambda: len(probe.actions) == 2, 5.0)
    np.testing.assert_array_equal(probe.actions[-1], ZERO)  # deactivate: the safe action, once
    probe.send(OBS)
    probe.idle(0.5)
    assert len(probe.actions) == 2, "a deactivated node served"
    assert not call_enable(probe, True).success  # ~/enable cannot arm an inactive node

    assert change_state(probe, Transition.TRANSITION_ACTIVATE)
    probe.request(OBS)
    assert change_state(probe, Transition.TRANSITION_DEACTIVATE)
    assert change_state(probe, Transition.TRANSITION_CLEANUP)
    assert lifecycle_state(probe) == State.PRIMARY_STATE_UNCONFIGURED
    assert "cannot" not in node.log()


def test_a_stop_signal_sends_the_safe_action_before_the_node_exits(start, node_models):
    node, probe = start(model_path=node_models["k1"])
    probe.request(OBS)
    node.proc.send_signal(signal.SIGTERM)
    assert spin_until(probe.node, lambda: len(probe.actions) == 2, 10.0), node.log()
    np.testing.assert_array_equal(probe.actions[-1], ZERO)
    node.proc.send_signal(signal.SIGINT)  # a second signal during teardown changes nothing
    assert node.proc.wait(15) == 0, node.log()


def test_an_incompatible_action_qos_is_reported(ros, node_env, node_models, tmp_path):
    node = NodeProcess("policy_node", params(model_path=node_models["k1"], action_qos="best_effort"),
                       tmp_path / "node.log", env=node_env)
    probe = Probe()  # its action subscription is reliable: it cannot match a best-effort publisher
    try:
        status = probe.status_where(lambda v: int(v["incompatible_qos_action"]) > 0, timeout=30.0)
        assert status["incompatible_qos_observation"] == "0"
        assert "incompatible" in node.log()
        # and the robot's status says so at WARN (OK would hide a controller that never gets a command)
        warned = probe.status_where(lambda v: v["level"] == b"\x01" or v["level"] == 1, timeout=10.0)
        assert "incompatible QoS on the action topic" in warned["message"], warned
    finally:
        probe.close()
        assert node.stop(signal.SIGINT) == 0, node.log()


def test_policy_info_matches_each_action_to_its_stamped_observation(start, node_models):
    from diagnostic_msgs.msg import DiagnosticArray
    from sensor_msgs.msg import JointState

    from dmgdp_runtime.runtime import PolicyRuntime

    joints = [f"joint{i}" for i in range(7)]
    node, probe = start(joint_state=True, model_path=node_models["k1"], observation_type="joint_state",
                        joint_names=joints, joint_state_fields=["position"], publish_info=True, seed=5)
    infos = []
    probe.node.create_subscription(DiagnosticArray, "/policy_node/policy_info", infos.append, 10)
    reference = PolicyRuntime(node_models["k1"], seed=5)
    for k in (1, 2):
        stamp = probe.node.get_clock().now().to_msg()  # near the node's clock (max_observation_age_s)
        msg = JointState(name=joints, position=(OBS * k / 2).tolist())
        msg.header.stamp = stamp
        probe.request(msg)
        expected = reference.act(OBS * k / 2)
        assert spin_until(probe.node, lambda: len(infos) == k, 5.0)
        info = infos[-1]
        values = {kv.key: kv.value for kv in info.status[0].values}
        assert (info.header.stamp.sec, info.header.stamp.nanosec) == (stamp.sec, stamp.nanosec)
        assert values["observation_sequence"] == str(k)
        assert float(values["q_value"]) == pytest.approx(float(expected.q_value), rel=1e-5, abs=1e-6)
        assert float(values["ood_score"]) == pytest.approx(float(expected.ood_score), rel=1e-5)
        assert values["model_sha256"] == reference.sha256 and float(values["inference_us"]) > 0


def test_joint_trajectory_actions_and_the_hold_measured_safe_action(ros, node_env, node_models, tmp_path):
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import JointState
    from trajectory_msgs.msg import JointTrajectory

    obs_joints = [f"joint{i}" for i in range(7)]
    commanded = ["joint0", "joint1", "joint2"]  # the tiny models have 3 actions
    node = NodeProcess("policy_node", params(model_path=node_models["k1"], observation_type="joint_state",
                                             joint_names=obs_joints, joint_state_fields=["position"],
                                             action_type="joint_trajectory", action_joint_names=commanded,
                                             action_topic="trajectory", observation_timeout_s=0.3,
                                             on_timeout="hold_measured"), tmp_path / "node.log", env=node_env)
    probe = Probe(joint_state=True)
    trajectories = []
    sub = probe.node.create_subscription(JointTrajectory, "trajectory", trajectories.append,
                                         QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE))
    try:
        assert spin_until(probe.node, lambda: sub.get_publisher_count() > 0 and probe.obs_pub.get_subscription_count() > 0,
                          30.0), node.log()
        positions = np.array([0.3, -0.2, 0.1, 0.0, 0.0, 0.0, 0.0])
        probe.send(JointState(name=obs_joints, position=positions.tolist()))
        assert spin_until(probe.node, lambda: len(trajectories) >= 3, 10.0), node.log()  # the action, then safe ones
        first = trajectories[0]
        assert list(first.joint_names) == commanded and len(first.points) == 1
        assert first.points[0].time_from_start.nanosec > 0 or first.points[0].time_from_start.sec > 0
        # hold_measured: the commanded joints' measured positions, clipped into the bounds [-2,-1,0]..[2,1,1]
        np.testing.assert_allclose(trajectories[-1].points[0].positions, [0.3, -0.2, 0.1])
    finally:
        probe.close()
        assert node.stop(signal.SIGINT) == 0, node.log()


def test_the_watchdog_runs_on_steady_time_when_sim_time_stands_still(start, node_models):
    # use_sim_time without a /clock publisher: ROS time stays at 0, and a watchdog on it would never fire
    node, probe = start(model_path=node_models["k1"], use_sim_time=True, observation_timeout_s=0.3)
    probe.request(OBS)
    assert spin_until(probe.node, lambda: len(probe.actions) >= 3, 5.0), node.log()
    for action in probe.actions[1:]:
        np.testing.assert_array_equal(action, ZERO)


def test_an_observation_assembled_from_joint_states_and_odometry(ros, node_env, node_models, tmp_path):
    from nav_msgs.msg import Odometry
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import JointState

    from dmgdp_runtime.runtime import PolicyRuntime

    sources = ["/joints sensor_msgs/JointState position[b,a] velocity[a,b]",
               "/odom nav_msgs/Odometry pose.pose.position.z twist.twist.linear.x twist.twist.angular.z"]
    node = NodeProcess("policy_node", params(model_path=node_models["k1"], observation_sources=sources,
                                             max_source_age_s=0.5, sync_slop_s=0.05, seed=6, qos_depth=10,
                                             observation_timeout_s=60.0), tmp_path / "node.log", env=node_env)
    probe = Probe()
    qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
    joints_pub = probe.node.create_publisher(JointState, "/joints", qos)
    odom_pub = probe.node.create_publisher(Odometry, "/odom", qos)
    reference = PolicyRuntime(node_models["k1"], seed=6)
    try:
        assert spin_until(probe.node, lambda: joints_pub.get_subscription_count() > 0 and odom_pub.get_subscription_count() > 0
                          and probe.action_sub.get_publisher_count() > 0, 30.0), node.log()
        odom = Odometry()
        odom.pose.pose.position.z, odom.twist.twist.linear.x, odom.twist.twist.angular.z = 0.6, 1.5, -0.2
        joints = JointState(name=["a", "b"], position=[0.1, 0.2], velocity=[-0.3, 0.4])
        # Odometry as a stream, then the trigger, until the node answers: each side discovers the other on
        # its own, and a message sent before the node's side has matched is lost (a dropped trigger
        # draws no noise, so the answer is still the reference's first).
        for _ in range(20):
            for _ in range(3):
                odom_pub.publish(odom)
                probe.idle(0.05)
            joints_pub.publish(joints)
            if spin_until(probe.node, lambda: len(probe.actions) == 1, 1.0):
                break
        assert len(probe.actions) == 1, node.log()
        # the model's order: position[b, a], velocity[a, b], then the odometry's three fields
        expected = reference.act(np.array([0.2, 0.1, -0.3, 0.4, 0.6, 1.5, -0.2])).action
        np.testing.assert_allclose(probe.actions[0], expected, atol=1e-7)
        stale_before = int(probe.status_where(lambda v: v["processed"] == "1")["dropped_stale_source"])
        probe.idle(0.7)  # the odometry is now older than max_source_age_s: no observation
        joints_pub.publish(joints)
        status = probe.status_where(lambda v: int(v["dropped_stale_source"]) == stale_before + 1)
        assert status["processed"] == "1" and len(probe.actions) == 1
    finally:
        probe.close()
        assert node.stop(signal.SIGINT) == 0, node.log()


def test_an_invalid_transition_and_a_parameter_of_an_unknown_type_are_refused_and_the_node_serves_on(
        start, node_models):
    """What a lifecycle manager sends after a restart (configure while active) and a ParameterValue of type
    42: refused with a reason, logged, never a crash or a latched command: the node answers the next
    observation."""
    from rcl_interfaces.msg import Parameter as ParameterMsg, ParameterValue
    from rcl_interfaces.srv import SetParameters, SetParametersAtomically

    node, probe = start(model_path=node_models["k1"])
    first = probe.request(OBS)
    assert not change_state(probe, Transition.TRANSITION_CONFIGURE)  # not valid in active
    assert not change_state(probe, 77)  # no such transition
    assert lifecycle_state(probe) == State.PRIMARY_STATE_ACTIVE
    bad = [ParameterMsg(name="model_path", value=ParameterValue(type=42))]
    for service, srv_type in (("set_parameters", SetParameters), ("load_model", SetParameters)):
        answer = _call(probe, srv_type, f"/policy_node/{service}", srv_type.Request(parameters=bad))
        assert len(answer.results) == 1 and not answer.results[0].successful, service
        assert answer.results[0].reason, service
    atomic = _call(probe, SetParametersAtomically, "/policy_node/set_parameters_atomically",
                   SetParametersAtomically.Request(parameters=bad))
    assert not atomic.result.successful
    assert node.alive()
    assert probe.request(OBS).shape == first.shape
    assert "Traceback" not in node.log()


def test_nothing_received_while_inactive_is_acted_on_and_the_watchdog_counts_from_activation(
        ros, node_env, node_models, tmp_path):
    """Timer mode, 1 s timeout: an observation sent while inactive is not served at activation (timer
    ticks find no new observation), and the watchdog does not fire on the time it was received."""
    node = NodeProcess("policy_node", params(model_path=node_models["k1"], autostart=False, qos_depth=10, mode="timer",
                                             rate_hz=50.0, observation_timeout_s=1.0), tmp_path / "node.log",
                       env=node_env)
    probe = Probe()
    try:
        assert change_state(probe, Transition.TRANSITION_CONFIGURE)
        probe.connect(node)
        probe.send(OBS)
        probe.idle(1.5)  # longer than the timeout, while inactive
        assert change_state(probe, Transition.TRANSITION_ACTIVATE)
        probe.idle(0.4)
        assert probe.actions == [], "an observation received while inactive was acted on"
        assert "no valid observation" not in node.log()  # the watchdog starts afresh at activation
        served = probe.wait_actions(1, timeout=5.0) if probe.send(OBS) is None else None
        assert not np.array_equal(served[0], ZERO)
    finally:
        probe.close()
        assert node.stop(signal.SIGTERM) == 0, node.log()


def test_stamped_inputs_far_from_the_nodes_clock_are_dropped_and_counted(start, node_models):
    from builtin_interfaces.msg import Time
    from sensor_msgs.msg import JointState

    joints = [f"j{i}" for i in range(7)]
    node, probe = start(joint_state=True, model_path=node_models["k1"], observation_type="joint_state",
                        joint_names=joints, joint_state_fields=["position"], max_observation_age_s=0.5)

    def state_at(stamp) -> JointState:
        msg = JointState(name=joints, position=[float(v) for v in OBS])
        msg.header.stamp = stamp
        return msg

    now = probe.node.get_clock().now().to_msg()
    assert probe.request(state_at(now)).shape == (3,)
    for stamp in (Time(sec=1), Time(sec=now.sec + 60, nanosec=now.nanosec)):  # 1970, and a minute ahead
        probe.send(state_at(stamp))
    probe.idle(0.5)
    assert len(probe.actions) == 1, "a stale stamp was served"
    assert probe.request(state_at(Time())).shape == (3,)  # unstamped (zero): not checked
    status = probe.status_where(lambda v: v.get("dropped_stale_stamp") == "2")
    assert status["processed"] == "2"


def test_the_shutdown_transition_ends_the_process(ros, node_env, node_models, tmp_path):
    node = NodeProcess("policy_node", params(model_path=node_models["k1"], autostart=False, qos_depth=10),
                       tmp_path / "node.log", env=node_env)
    probe = Probe()
    try:
        assert change_state(probe, Transition.TRANSITION_CONFIGURE)
        assert change_state(probe, Transition.TRANSITION_INACTIVE_SHUTDOWN)
        assert node.proc.wait(30) == 0, node.log()
        assert "Traceback" not in node.log()
    finally:
        probe.close()
        node.stop(timeout=5.0)


def test_observations_missing_from_a_stamped_stream_are_counted(start, node_models):
    """A JointState stream at 100 Hz (by its stamps) with every fifth message never sent: the node counts
    the gaps as lost observations (what a KEEP_LAST queue overwrites leaves the same gaps)."""
    from rclpy.duration import Duration
    from sensor_msgs.msg import JointState

    joints = [f"j{i}" for i in range(7)]
    node, probe = start(joint_state=True, model_path=node_models["k1"], observation_type="joint_state",
                        joint_names=joints, joint_state_fields=["position"])
    t0 = probe.node.get_clock().now()
    sent = 0
    for k in range(30):
        if k % 5 == 4:
            continue  # lost on the way
        msg = JointState(name=joints, position=[float(v) for v in OBS])
        msg.header.stamp = (t0 + Duration(nanoseconds=10_000_000 * k)).to_msg()
        probe.request(msg)
        sent += 1
    status = probe.status_where(lambda v: v["processed"] == str(sent))
    assert status["lost_observations"] == "5", status  # the gaps after k = 3, 8, ..., 23 (29 is never followed)
