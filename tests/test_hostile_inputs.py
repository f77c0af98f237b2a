"""Hostile models and inputs: a model is checked against itself before it serves, extreme
observations never reach an actuator at full scale, and every node parameter is validated."""

from __future__ import annotations

import json
import time
import os

import numpy as np
import onnx
import pytest

from dmgdp_runtime import contract as C
from export.onnx_export import export_checkpoint, observation_bounds
from dmgdp_runtime.runtime import ModelError, OutOfBoundsObservation, PolicyRuntime
from tests.helpers import ROOT, run_cli, train_tiny

OBS_DIM = 7


def edited(model: onnx.ModelProto, path, **meta) -> str:
    """A copy of `model` with metadata keys replaced (what a careless or hostile user hands the node)."""
    copy = onnx.ModelProto()
    copy.CopyFrom(model)
    props = {p.key: p.value for p in copy.metadata_props}
    props.update(meta)
    del copy.metadata_props[:]
    onnx.helper.set_model_props(copy, props)
    onnx.save(copy, str(path))
    return str(path)


def nan_below(model: onnx.ModelProto, path, threshold: float) -> str:
    """A copy of `model` whose action is NaN whenever an observation component is below `threshold` (a
    model that goes wrong on some inputs): action = action + (0 * sqrt(observation - threshold)) @ 0."""
    copy = onnx.ModelProto()
    copy.CopyFrom(model)
    graph = copy.graph
    last = next(n for n in graph.node if C.ACTION in n.output)
    last.output[list(last.output).index(C.ACTION)] = "action_raw"
    act_dim = int({p.key: p.value for p in copy.metadata_props}[C.META_ACT_DIM])
    graph.initializer.extend([onnx.numpy_helper.from_array(np.zeros((OBS_DIM, act_dim), np.float32), "zeros_sa"),
                              onnx.numpy_helper.from_array(np.zeros((), np.float32), "zero"),
                              onnx.numpy_helper.from_array(np.float32(threshold), "threshold")])
    graph.node.extend([
        onnx.helper.make_node("Sub", [C.OBSERVATION, "threshold"], ["obs_shifted"]),
        onnx.helper.make_node("Sqrt", ["obs_shifted"], ["obs_sqrt"]),
        onnx.helper.make_node("Mul", ["obs_sqrt", "zero"], ["nan_or_zero"]),
        onnx.helper.make_node("MatMul", ["nan_or_zero", "zeros_sa"], ["poison"]),
        onnx.helper.make_node("Add", ["action_raw", "poison"], [C.ACTION]),
    ])
    onnx.save(copy, str(path))
    return str(path)


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    root = tmp_path_factory.mktemp("hostile")
    paths = {"k4": root / "k4.onnx", "k1": root / "k1.onnx"}
    ckpt = train_tiny(root / "run")
    export_checkpoint(ckpt, paths["k4"], candidates=4, unbounded=True)
    export_checkpoint(ckpt, paths["k1"], candidates=1, unbounded=True)
    base = onnx.load(str(paths["k1"]))
    bounds = json.dumps({"low": [-2.0] * OBS_DIM, "high": [2.0] * OBS_DIM})
    paths["bounded"] = edited(base, root / "bounded.onnx", **{C.META_OBS_BOUNDS: bounds})
    paths["n4"] = edited(base, root / "n4.onnx", **{C.META_N_TIMESTEPS: "4"})  # the graph has N = 5
    paths["k7"] = edited(onnx.load(str(paths["k4"])), root / "k7.onnx", **{C.META_CANDIDATES: "7"})
    paths["act2"] = edited(base, root / "act2.onnx", **{C.META_ACT_DIM: "2", C.META_ACTION_LOW: "[-1, -1]",
                                                         C.META_ACTION_HIGH: "[1, 1]"})
    paths["garbled"] = edited(base, root / "garbled.onnx", **{C.META_ACTION_LOW: "[-1, oops"})
    # NaN far outside the trial's points (within +-1 of zero for a model without bounds): it loads
    paths["refs"] = edited(base, root / "refs.onnx", **{C.META_REF_SCORES: "5"})  # a number, not two
    paths["k_huge"] = edited(onnx.load(str(paths["k4"])), root / "k_huge.onnx", **{C.META_CANDIDATES: str(10**12)})
    paths["nan"] = nan_below(base, root / "nan.onnx", -1.5)
    paths["nan_often"] = nan_below(base, root / "nan_often.onnx", 0.0)  # NaN on half the data: refused
    data_range = json.dumps({"low": [-2.0, -1.0, 0.0], "high": [2.0, 1.0, 1.0]})  # the tiny data's action box
    paths["ranged"] = edited(base, root / "ranged.onnx", **{C.META_DATA_ACTION_RANGE: data_range})
    narrow_range = json.dumps({"low": [-1.0, -0.5, 0.25], "high": [1.0, 0.5, 0.75]})  # data that never filled the box
    paths["narrow"] = edited(base, root / "narrow.onnx", **{C.META_DATA_ACTION_RANGE: narrow_range})
    paths["wide"] = edited(base, root / "wide.onnx", **{C.META_DATA_ACTION_RANGE: data_range,
                                                         C.META_ACTION_LOW: json.dumps([-1e30] * 3),
                                                         C.META_ACTION_HIGH: json.dumps([1e30] * 3)})
    return {k: str(v) for k, v in paths.items()}


@pytest.mark.parametrize("name, message", [("n4", "the graph's noise has shape"), ("k7", "the graph's noise"),
                                           ("act2", "the graph's"), ("garbled", "unreadable metadata"),
                                           ("wide", "wider than its training data's actions"),
                                           ("nan_often", "non-finite values on"),
                                           ("refs", "unreadable metadata dmgdp.max_episode_steps=.* or dmgdp.ref_scores='5'"),
                                           ("k_huge", "1 <= K <= 4096")])
def test_metadata_that_disagrees_with_the_graph_is_refused_at_load(models, name, message):
    with pytest.raises(ModelError, match=message):
        PolicyRuntime(models[name])


def test_action_bounds_within_the_data_range_load(models):
    assert PolicyRuntime(models["ranged"]).action_high.tolist() == [2.0, 1.0, 1.0]


def test_actions_are_served_within_the_data_range_when_the_data_never_filled_the_box(models):
    """The same graph and noise: the narrow-data model serves the box model's actions clipped into the
    data's range widened by ACTION_RANGE_SLACK of its span."""
    box, narrow = PolicyRuntime(models["ranged"], seed=3), PolicyRuntime(models["narrow"], seed=3)
    slack = C.ACTION_RANGE_SLACK * np.array([2.0, 1.0, 0.5])
    low, high = np.array([-1.0, -0.5, 0.25]) - slack, np.array([1.0, 0.5, 0.75]) + slack
    np.testing.assert_allclose(narrow.action_low, low, rtol=1e-6)
    np.testing.assert_allclose(narrow.action_high, high, rtol=1e-6)
    obs = np.random.default_rng(0).normal(size=(200, OBS_DIM)).astype(np.float32) * 2
    wide_actions = np.stack([box.act(o).action for o in obs])
    served = np.stack([narrow.act(o).action for o in obs])
    assert ((wide_actions < low) | (wide_actions > high)).any()  # the clip has something to do
    np.testing.assert_allclose(served, np.clip(wide_actions, low, high), atol=1e-6)


def test_sha256_is_checked_when_expected(models):
    runtime = PolicyRuntime(models["k1"])
    assert PolicyRuntime(models["k1"], expect_sha256=runtime.sha256.upper()).sha256 == runtime.sha256
    with pytest.raises(ModelError, match="expected 00"):
        PolicyRuntime(models["k1"], expect_sha256="00" * 32)
    assert runtime.provenance["model_sha256"] == runtime.sha256


def test_the_cli_refuses_a_model_with_another_sha256(models):
    for command in (("eval", models["k1"], "--episodes", "1"), ("closed-loop", "--model", models["k1"])):
        proc = run_cli(*command, "--expect-sha256", "00" * 32, check=False)
        assert proc.returncode == 2 and "expected " + "00" * 32 in proc.stderr, proc.stderr


@pytest.mark.parametrize("scale", [10.0, 1e3, 1e30])
def test_extreme_observations_are_refused_clipped_or_scored_zero(models, scale):
    obs = np.full(OBS_DIM, scale)
    with pytest.raises(OutOfBoundsObservation, match="outside the model's bounds"):
        PolicyRuntime(models["bounded"]).validate_observation(obs)
    clipped = PolicyRuntime(models["bounded"], seed=0, out_of_bounds="clip").act(obs)
    at_bound = PolicyRuntime(models["bounded"], seed=0, out_of_bounds="allow").act(np.full(OBS_DIM, 2.0))
    np.testing.assert_allclose(clipped.action, at_bound.action, rtol=0, atol=1e-6)  # served as the bound
    assert clipped.ood_score == 0.0 and at_bound.ood_score > 0.0  # clipped, so it is out of distribution
    assert PolicyRuntime(models["bounded"], seed=0, out_of_bounds="allow").act(obs).ood_score == 0.0


def test_a_non_finite_output_is_never_kept_as_the_previous_action(models):
    runtime = PolicyRuntime(models["nan"], seed=0)
    assert np.isfinite(runtime.act(np.zeros(OBS_DIM)).action).all() and runtime.stream.prev is not None
    out = runtime.act(np.full(OBS_DIM, -2.0))
    assert np.isnan(out.action).all()
    assert runtime.stream.prev is None  # the next OOD pair starts afresh instead of reading NaN
    follow = runtime.act(np.zeros(OBS_DIM))
    assert np.isfinite(follow.action).all() and np.isfinite(follow.ood_score)


def test_observation_bounds_widen_the_data_range():
    data = np.array([[0.0, 5.0], [1.0, 5.0]])
    bounds = observation_bounds(data, margin=3.0)
    np.testing.assert_allclose(bounds["low"], [-3.0, 5.0 - 3e-3])
    np.testing.assert_allclose(bounds["high"], [4.0, 5.0 + 3e-3])


def test_the_shipped_policy_never_reaches_its_own_bounds_in_10_closed_loop_episodes():
    """The bounds must be wide enough that no real state trips them: the shipped model's own states,
    10 episodes of HalfCheetah-v5 (seeds 100-109, as in the model card), stay inside."""
    import gymnasium as gym

    runtime = PolicyRuntime(ROOT / "models" / "halfcheetah-medium-dmgdp.onnx", seed=100)
    assert runtime.obs_low is not None, "the shipped model has no observation bounds"
    env = gym.make("HalfCheetah-v5")
    low, high = runtime.obs_low.astype(np.float64), runtime.obs_high.astype(np.float64)
    closest = np.inf  # the smallest distance to a bound, as a fraction of the bounds' width
    for episode in range(10):
        obs, _ = env.reset(seed=100 + episode)
        runtime.reset()
        for _ in range(1000):
            assert runtime.in_bounds(obs[None].astype(np.float32))[0], f"episode {episode}: {obs} left the bounds"
            closest = min(closest, float(np.min(np.minimum(obs - low, high - obs) / (high - low))))
            obs, _, terminated, truncated, _ = env.step(runtime.act(obs).action)
            if terminated or truncated:
                break
    assert closest > 0.05, f"a state came within {closest:.3f} of the bounds' width"


# ---------------------------------------------------------------------------------------------- the node
rclpy = pytest.importorskip("rclpy")
from diagnostic_msgs.msg import DiagnosticStatus  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402

from tests.ros_helpers import NodeProcess, call_enable, get_parameter, load_model, params, set_parameters  # noqa: E402

OBS = np.linspace(-1.0, 1.0, 7)


BAD_PARAMETERS = [
    (dict(threads=100_000), "threads must be in [1"),
    (dict(diagnostics_period_s=0.0), "diagnostics_period_s must be in [0.05"),
    (dict(diagnostics_period_s=-1.0), "diagnostics_period_s must be in [0.05"),
    (dict(diagnostics_period_s=1e-9), "diagnostics_period_s must be in [0.05"),  # a /diagnostics flood
    (dict(mode="timer", rate_hz="inf"), "rate_hz must be in (0"),
    (dict(observation_timeout_s="nan"), "observation_timeout_s must be in [0.005"),
    (dict(observation_timeout_s=1e-9), "observation_timeout_s must be in [0.005"),  # never serves, spins its thread
    (dict(max_observation_age_s=0.0), "max_observation_age_s must be in [0.005"),
    (dict(max_nonfinite_actions=0), "max_nonfinite_actions must be in [1"),
    (dict(qos_depth=0), "qos_depth must be in [1"),
    (dict(rate_hz="fast"), "rate_hz must be a float"),
    (dict(out_of_bounds="ignore"), "out_of_bounds must be one of"),
    (dict(observation_qos="sometimes"), "observation_qos must be one of"),
    (dict(action_qos="sensor_data"), "action_qos must be one of"),
    (dict(qos_reliability="reliable"), "unknown parameter(s) ['qos_reliability']"),
    (dict(action_max=["a", "b", "c"]), "action_max must be a list of numbers"),
    (dict(action_max=[-5.0, -5.0, -5.0]), "leave no room"),
    (dict(on_timeout="hold_measured"), "hold_measured needs observation_type joint_state"),
    (dict(max_action_rate=-1.0), "max_action_rate must be in [0"),
    (dict(observation_type="joint_state", joint_names=["a", "b", "a", "c", "d", "e", "f"],
          joint_state_fields=["position"]), "joint_names names ['a'] more than once"),
    (dict(robots=["r1", "r1"]), "robots names ['r1'] more than once"),
    (dict(robots=["r1", "2r"]), "['2r'] are not namespace names"),
    (dict(robots=["r1"], action_topic="/arm/commands"), "['/arm/commands'] must be relative"),
    (dict(robots=["r1"], batch_window_s=-0.1), "batch_window_s must be in [0"),
    (dict(robots=5), "robots must be a list[str], got 5"),
    (dict(joint_names=5), "joint_names must be a list[str], got 5"),
    (dict(use_sim_time="maybe"), "use_sim_time"),
]


def test_every_bad_parameter_is_a_one_line_fatal_and_exit_1(node_env, models, tmp_path):
    for start in range(0, len(BAD_PARAMETERS), 4):  # 4 at a time: a loaded 2-core machine starts them slowly
        batch = BAD_PARAMETERS[start:start + 4]
        nodes = [NodeProcess("policy_node", params(model_path=models["k1"], **values), tmp_path / f"bad{start + i}.log",
                             env=node_env) for i, (values, _) in enumerate(batch)]
        try:
            for node, (values, message) in zip(nodes, batch):
                assert node.proc.wait(120) == 1, (values, node.log())
                log = node.log()
                assert message in log and "FATAL" in log and "Traceback" not in log, (values, log)
                assert len([line for line in log.splitlines() if line.strip()]) == 1, log
        finally:
            for node in nodes:  # a node that did not exit must not outlive the test
                node.stop(timeout=5.0)


def test_arguments_rcl_cannot_parse_are_a_fatal_and_exit_1(node_env, models, tmp_path):
    node = NodeProcess("policy_node", params(model_path=models["k1"], action_max=[1.0, "x", 2.0]),
                       tmp_path / "mixed.log", env=node_env)
    try:
        assert node.proc.wait(120) == 1, node.log()
        assert "cannot start: bad --ros-args" in node.log() and "Traceback" not in node.log()  # rcl adds its own ERROR line
    finally:
        node.stop(timeout=5.0)


@pytest.mark.parametrize("model, extra, message", [
    ("n4", {}, "the graph's noise has shape"),
    ("k1", {"model_sha256": "ab" * 32}, "expected " + "ab" * 32),
    ("refs", {}, "dmgdp.ref_scores='5'"),
    ("k_huge", {}, "1 <= K <= 4096"),
    ("refs", {"autostart": False}, None),  # under a lifecycle manager: configure fails, said in one line
])
def test_a_model_that_fails_its_own_checks_never_starts(ros, node_env, models, tmp_path, model, extra, message):
    """One FATAL line naming what is wrong, exit 1; under the lifecycle, configure fails and says why."""
    node = NodeProcess("policy_node", params(model_path=models[model], **extra), tmp_path / "node.log", env=node_env)
    if message is None:
        from lifecycle_msgs.msg import Transition
        from lifecycle_msgs.srv import ChangeState

        from tests.ros_helpers import Probe, _call

        probe = Probe()
        try:
            answer = _call(probe, ChangeState, "/policy_node/change_state",
                           ChangeState.Request(transition=Transition(id=Transition.TRANSITION_CONFIGURE)))
            assert not answer.success
            deadline = time.monotonic() + 10.0
            while "cannot configure" not in node.log() and time.monotonic() < deadline:
                time.sleep(0.1)
            assert "FATAL" in node.log() and "dmgdp.ref_scores='5'" in node.log(), node.log()
        finally:
            probe.close()
            node.stop(timeout=10.0)
        return
    assert node.proc.wait(60) == 1
    assert message in node.log() and "Traceback" not in node.log()
    assert len([line for line in node.log().splitlines() if line.strip()]) == 1, node.log()


def test_an_integer_rate_is_a_rate_and_a_pinned_node_refuses_every_other_file(start, models):
    pinned = PolicyRuntime(models["k1"]).sha256
    other = PolicyRuntime(models["k4"]).sha256
    node, probe = start(model_path=models["k1"], model_sha256=pinned, mode="timer", rate_hz=5)
    probe.send(OBS)
    probe.wait_actions(2)  # 5 Hz, not 5 kHz: two commands take 0.2 s to 0.4 s
    ok, reason = load_model(probe, models["k4"])  # another file under the pin
    assert not ok and "sha256" in reason
    ok, reason = load_model(probe, models["k4"], sha256=other)  # naming its own hash does not lift the pin
    assert not ok and "pinned" in reason
    ok, reason = set_parameters(probe, model_sha256="")  # the pin is read-only while the node runs
    assert not ok
    ok, reason = load_model(probe, models["k4"])
    assert not ok and "sha256" in reason
    assert get_parameter(probe, "model_sha256") == pinned and get_parameter(probe, "model_path") == str(models["k1"])
    ok, reason = load_model(probe, models["k1"], sha256=pinned)  # the pinned file itself reloads
    assert ok, reason
    status = probe.status_where(lambda v: v["reloads"] == "1")
    assert status["model.model_sha256"] == pinned and status["reloads_refused"] == "2"


def test_metadata_lies_are_refused_on_reload_and_the_node_keeps_serving(start, models):
    node, probe = start(model_path=models["k1"])
    probe.request(OBS)
    for bad in ("n4", "k7", "garbled"):
        ok, reason = load_model(probe, models[bad])
        assert not ok, bad
    probe.request(OBS)
    assert node.alive() and probe.status_where(lambda v: v["reloads_refused"] == "3")["processed"] == "2"


def test_extreme_observations_are_dropped_or_clipped_never_served_at_full_scale(start, models):
    node, probe = start(model_path=models["bounded"], observation_timeout_s=0.3)
    probe.request(OBS)
    for scale in (10.0, 1e3, 1e30):
        probe.send(np.full(7, scale))
    probe.wait_actions(2)
    status = probe.status_where(lambda v: v["dropped_out_of_bounds"] == "3")
    assert status["processed"] == "1" and status["timeouts"] == "1"
    for action in probe.actions[1:]:  # one served, then only the watchdog's safe action, repeated
        np.testing.assert_array_equal(action, [0.0, 0.0, 0.0])


def test_clipped_observations_are_served_as_the_bound_and_flagged(start, models):
    node, probe = start(model_path=models["bounded"], out_of_bounds="clip")
    probe.request(np.full(7, 1e30))
    status = probe.status_where(lambda v: v["processed"] == "1")
    assert float(status["ood_score"]) == 0.0 and status["served_out_of_bounds"] == "1"
    assert status["level"] == DiagnosticStatus.WARN and "outside the model's bounds" in status["message"]


def test_a_non_finite_model_output_is_answered_with_the_safe_action_and_repeated_ones_disarm(start, models):
    """A model finite on its trial and NaN on real inputs: each NaN answer is the safe action (never the
    previous policy command left latched), counted; max_nonfinite_actions in a row disarm until ~/enable."""
    node, probe = start(model_path=models["nan"], max_nonfinite_actions=3)
    good, poison, zero = OBS * 0 + 0.5, -2 * np.ones(7), np.zeros(3)
    assert not np.array_equal(probe.request(good), zero)
    for _ in range(2):
        np.testing.assert_array_equal(probe.request(poison), zero)
    assert not np.array_equal(probe.request(good), zero)  # a finite answer resets the count
    for _ in range(3):
        np.testing.assert_array_equal(probe.request(poison), zero)
    sent = len(probe.actions)
    probe.send(good)
    probe.idle(0.5)
    assert all(np.array_equal(a, zero) for a in probe.actions[sent:]), "a disarmed robot acted"
    status = probe.status_where(lambda v: v["nonfinite_actions"] == "5")
    assert status["processed"] == "2" and node.alive()
    call_enable(probe, True)
    assert not np.array_equal(probe.request(good), zero)
    assert "disarmed until ~/enable" in node.log()


def test_a_joint_state_naming_a_joint_twice_is_dropped(start, models):
    joints = [f"j{i}" for i in range(7)]
    node, probe = start(joint_state=True, model_path=models["k1"], observation_type="joint_state",
                        joint_names=joints, joint_state_fields=["position"])
    probe.send(JointState(name=joints + ["j0"], position=[0.1] * 8))
    probe.idle(0.5)
    assert not probe.actions
    assert probe.status_where(lambda v: v["dropped_malformed"] == "1")["processed"] == "0"


def test_a_model_path_that_is_no_file_is_named_for_what_it_is(tmp_path):
    fifo = tmp_path / "fifo.onnx"
    os.mkfifo(fifo)
    for path, message in ((tmp_path, "is a directory"), (fifo, "not a regular file"), ("/dev/zero", "not a regular file"),
                          (tmp_path / "missing.onnx", "does not exist")):
        with pytest.raises(ModelError, match=message):
            PolicyRuntime(path)
