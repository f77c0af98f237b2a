"""The torch-free runtime: reproducible actions, metadata checks, refused models and observations."""

import subprocess
import sys

import numpy as np
import onnx
import pytest

from dmgdp_runtime import contract as C
from export.onnx_export import export_checkpoint
from dmgdp_runtime.runtime import ModelError, ObservationError, PolicyRuntime
from tests.helpers import ROOT, train_tiny


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    root = tmp_path_factory.mktemp("rt")
    path = root / "policy.onnx"
    export_checkpoint(train_tiny(root / "run"), path, candidates=4, unbounded=True)
    return path


def test_same_seed_same_actions_and_bounds_respected(model):
    a, b = PolicyRuntime(model, seed=5), PolicyRuntime(model, seed=5)
    obs = np.linspace(-1, 1, 7)
    outs = [(a.act(obs), b.act(obs)) for _ in range(3)]
    for x, y in outs:
        np.testing.assert_array_equal(x.action, y.action)
        assert x.action.shape == (3,) and np.isfinite(x.q_value) and 0 < x.ood_score < 1
        assert (x.action >= [-2, -1, 0]).all() and (x.action <= [2, 1, 1]).all()
    assert not np.array_equal(outs[0][0].action, outs[1][0].action)  # fresh noise each call
    batch = a.act(np.zeros((5, 7)))
    assert batch.action.shape == (5, 3) and batch.q_value.shape == (5,)
    assert a.provenance["algo"] == "dmgdp" and a.provenance["training_steps"] == "30"


def test_runtime_never_imports_torch(model):
    code = ("import sys, numpy as np; from dmgdp_runtime.runtime import PolicyRuntime; "
            f"p = PolicyRuntime({str(model)!r}, seed=0); p.act(np.zeros(7)); "
            "assert 'torch' not in sys.modules, 'torch was imported'; print('ok')")
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True)
    assert proc.returncode == 0 and proc.stdout.strip() == "ok", proc.stderr


def test_expectations_are_checked(model):
    with pytest.raises(ModelError, match="obs_dim = 7, expected 17"):
        PolicyRuntime(model, obs_dim=17)
    with pytest.raises(ModelError, match="action_high"):
        PolicyRuntime(model, action_high=[1, 1, 1])
    PolicyRuntime(model, obs_dim=7, act_dim=3, action_low=[-2, -1, 0], action_high=[2, 1, 1])


def test_bad_model_files_are_refused_with_the_reason(model, tmp_path):
    with pytest.raises(ModelError, match="does not exist"):
        PolicyRuntime(tmp_path / "none.onnx")
    truncated = tmp_path / "truncated.onnx"
    truncated.write_bytes(model.read_bytes()[:1000])
    with pytest.raises(ModelError, match="truncated.onnx could not be loaded"):
        PolicyRuntime(truncated)
    proto = onnx.load(str(model))
    for prop in proto.metadata_props:
        if prop.key == C.META_CONTRACT_VERSION:
            prop.value = "999"
    other = tmp_path / "other.onnx"
    onnx.save(proto, str(other))
    with pytest.raises(ModelError, match="contract version '999'"):
        PolicyRuntime(other)
    del proto.metadata_props[:]
    bare = tmp_path / "bare.onnx"
    onnx.save(proto, str(bare))
    with pytest.raises(ModelError, match="not a DMGDP policy"):
        PolicyRuntime(bare)


@pytest.mark.parametrize("bad, match", [
    (np.zeros(6), r"shape \[7\]"), (np.zeros((2, 8)), r"shape \[7\]"), ([], r"shape \[7\]"),
    (np.array([np.nan] + [0.0] * 6), "NaN or Inf"), (np.array([np.inf] * 7), "NaN or Inf"),
    ("seven", "numeric"),
])
def test_bad_observations_are_refused(model, bad, match):
    with pytest.raises(ObservationError, match=match):
        PolicyRuntime(model, seed=0).act(bad)


def test_the_trial_inference_draws_no_noise_from_the_seeded_generator(model):
    runtime = PolicyRuntime(model, seed=11)
    obs = np.linspace(-1, 1, 7).astype(np.float32)[None]
    noise = np.random.default_rng(11).standard_normal((1, runtime.candidates, runtime.n_timesteps + 1, 3),
                                                      dtype=np.float32)
    mid = ((runtime.action_low + runtime.action_high) / 2)[None]
    want, _, _ = runtime.session.run(None, {C.OBSERVATION: obs, C.NOISE: noise, C.PREV_OBSERVATION: obs,
                                            C.PREV_ACTION: mid})
    np.testing.assert_array_equal(runtime.act(obs[0]).action, want[0])  # the seed's first draw, not its second


def test_action_joint_names_are_checked_and_compared(model, tmp_path):
    def with_joints(name, joints):
        copy = onnx.load(model)
        onnx.helper.set_model_props(copy, {**{p.key: p.value for p in copy.metadata_props},
                                           C.META_ACTION_JOINT_NAMES: joints})
        onnx.save(copy, tmp_path / name)
        return tmp_path / name

    named = PolicyRuntime(with_joints("named.onnx", '["a", "b", "c"]'))
    assert named.action_joint_names == ("a", "b", "c") and PolicyRuntime(model).action_joint_names is None
    assert "differ" in named.compatible_with(PolicyRuntime(with_joints("other.onnx", '["c", "b", "a"]')))
    assert named.compatible_with(PolicyRuntime(model)) is None  # no names on one side: dims and bounds decide
    for bad in ('["a", "b"]', "a,b,c", '["a", "", "c"]'):
        with pytest.raises(ModelError, match="action joint names"):
            PolicyRuntime(with_joints("bad.onnx", bad))


def test_streams_served_in_one_batch_act_as_if_each_were_served_alone(model):
    from dmgdp_runtime.runtime import PolicyStream

    runtime = PolicyRuntime(model)
    rng = np.random.default_rng(0)
    together = [PolicyStream(seed) for seed in (1, 2, 3)]
    alone = [PolicyStream(seed) for seed in (1, 2, 3)]
    reference = PolicyRuntime(model, seed=2)  # a single robot's runtime with the second stream's seed
    for step in range(4):
        observations = rng.uniform(-1, 1, (3, 7)).astype(np.float32)
        batch = runtime.act_streams(together, observations)
        for i, stream in enumerate(alone):
            row = runtime.act_streams([stream], observations[i:i + 1])
            np.testing.assert_array_equal(batch.action[i], row.action[0])  # exactly: rows are independent
            np.testing.assert_array_equal(batch.ood_score[i], row.ood_score[0])
        np.testing.assert_array_equal(batch.action[1], reference.act(observations[1]).action)
    together[0].reset()
    assert together[0].prev is None and together[1].prev is not None


def test_window_percentiles_are_numpys_linear_percentiles():
    from collections import deque

    from dmgdp_runtime.scores import window_percentiles

    rng = np.random.default_rng(0)
    for size in (1, 2, 3, 10, 999, 1000):
        window = deque(rng.exponential(300.0, size).tolist(), maxlen=1000)
        np.testing.assert_allclose(window_percentiles(window, (0, 50, 99, 100)),
                                   np.percentile(np.asarray(window), [0, 50, 99, 100]), rtol=1e-12)
    assert all(np.isnan(window_percentiles([], (50, 99))))
