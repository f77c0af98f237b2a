"""The policy node as a managed (lifecycle) node over real DDS: transitions driven through its
lifecycle services as a lifecycle manager drives them, the safe action on each way out of active,
on a stop signal, and an incompatible QoS reported."""

from __future__ import annotations

import signal

import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy")
from lifecycle_msgs.msg import State, Transition  # noqa: E402
from lifecycle_msgs.srv import ChangeState, GetState  # noqa: E402

from tests.ros_helpers import NodeProcess, Probe, _call, call_enable, params, spin_until  # noqa: E402

OBS = np.linspace(-1.0, 1.0, 7)
ZERO = [0.0, 0.0, 0.0]  # inside the tiny models' action bounds [-2,-1,0]..[2,1,1]


def transition(probe: Probe, transition_id: int) -> bool:
    return _call(probe, ChangeState, "/policy_node/change_state",
                 ChangeState.Request(transition=Transition(id=transition_id))).success


def state(probe: Probe) -> int:
    return _call(probe, GetState, "/policy_node/get_state", GetState.Request()).current_state.id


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
    assert state(probe) == State.PRIMARY_STATE_UNCONFIGURED
    assert transition(probe, Transition.TRANSITION_CONFIGURE)
    assert state(probe) == State.PRIMARY_STATE_INACTIVE
    probe.connect(node)
    probe.send(OBS)
    probe.idle(0.5)
    assert probe.actions == [], "an inactive node published"

    assert transition(probe, Transition.TRANSITION_ACTIVATE)
    served = probe.request(OBS)
    assert not np.array_equal(served, ZERO)

    assert transition(probe, Transition.TRANSITION_DEACTIVATE)
    assert spin_until(probe.node, lambda: len(probe.actions) == 2, 5.0)
    np.testing.assert_array_equal(probe.actions[-1], ZERO)  # deactivate: the safe action, once
    probe.send(OBS)
    probe.idle(0.5)
    assert len(probe.actions) == 2, "a deactivated node served"
    assert not call_enable(probe, True).success  # ~/enable cannot arm an inactive node

    assert transition(probe, Transition.TRANSITION_ACTIVATE)
    probe.request(OBS)
    assert transition(probe, Transition.TRANSITION_DEACTIVATE)
    assert transition(probe, Transition.TRANSITION_CLEANUP)
    assert state(probe) == State.PRIMARY_STATE_UNCONFIGURED
    assert "cannot" not in node.log()


def test_a_stop_signal_sends_the_safe_action_before_the_node_exits(start, node_models):
    node, probe = start(model_path=node_models["k1"])
    probe.request(OBS)
    node.proc.send_signal(signal.SIGTERM)
    assert spin_until(probe.node, lambda: len(probe.actions) == 2, 10.0), node.log()
    np.testing.assert_array_equal(probe.actions[-1], ZERO)


def test_an_incompatible_action_qos_is_reported(ros, node_env, node_models, tmp_path):
    node = NodeProcess("policy_node", params(model_path=node_models["k1"], action_qos="best_effort"),
                       tmp_path / "node.log", env=node_env)
    probe = Probe()  # its action subscription is reliable: it cannot match a best-effort publisher
    try:
        status = probe.status_where(lambda v: int(v["incompatible_qos_action"]) > 0, timeout=30.0)
        assert status["incompatible_qos_observation"] == "0"
        assert "incompatible" in node.log()
    finally:
        probe.close()
        assert node.stop(signal.SIGINT) == 0, node.log()
