"""The calibrated OOD score: the tails and the distance by hand, the graph against numpy (each term
flagging its own case), export with and without it, calibrating an older model, the threshold as served."""

import json
import math

import numpy as np
import onnx
import onnxruntime as ort
import pytest

from dmgdp_runtime import contract as C
from export.ood_calibration import (CENTRES, NODE_PREFIX, PAIR_SCORE, DistanceTerm, StateDistance, Tail,
                                    fit_calibration, kmeans, served_feeds)
from export.onnx_export import ExportError, calibrate_ood_score, model_training_data, read_model
from tests.helpers import SMALL, run_cli


def test_a_tail_is_one_half_at_the_median_and_one_percent_at_the_one_percent_point():
    low_is_rare = Tail.through(median=0.5, one_percent=0.2, sign=1.0)  # as for D
    assert low_is_rare.scale == pytest.approx(0.3 / math.log(50))
    assert low_is_rare(np.array([0.5, 0.2, 0.9]))[:2] == pytest.approx([0.5, 0.01])
    assert low_is_rare(np.array([0.9]))[0] == 1.0  # capped
    high_is_rare = Tail.through(median=1.0, one_percent=8.0, sign=-1.0)  # as for a distance
    assert high_is_rare(np.array([1.0, 8.0, 15.0])) == pytest.approx([0.5, 0.01, 0.01 / 50])
    assert Tail.through(1.0, 1.0, sign=1.0) is None  # a constant score (no D): no tail


def test_the_state_distance_is_the_nearest_standardised_training_state():
    rng = np.random.default_rng(0)
    x = rng.standard_normal((400, 3)) * [1.0, 10.0, 0.1] + [0.0, 5.0, -1.0]
    distance, held_out = StateDistance.fit(x)
    assert distance.centres.shape == (200, 3) and held_out.shape == (200,)
    point = np.array([[0.3, 2.0, -1.05]])
    z = (point - x.mean(axis=0)) / x.std(axis=0)
    brute = min(float(((z[0] - c) ** 2).sum()) for c in distance.centres)
    assert distance(point)[0] == pytest.approx(brute, rel=1e-6)
    assert (held_out > 0).all()  # no held-out state is a centre


def test_kmeans_centres_are_the_clusters_means_and_summarise_the_data_better_than_as_many_samples():
    rng = np.random.default_rng(2)
    means = np.array([[0.0, 0.0], [10.0, 0.0], [0.0, 10.0]])
    blobs = np.concatenate([m + 0.1 * rng.standard_normal((300, 2)) for m in means])
    found = kmeans(blobs, 3)
    np.testing.assert_allclose(found[np.argsort(found @ [1.0, 3.0])], means, atol=0.05)
    cloud = rng.standard_normal((20000, 4))  # 64 centres, or the best of five draws of 64 of its points
    fit, held = cloud[:10000], cloud[10000:]
    nearest = lambda c: (((held[:, None] - c[None]) ** 2).sum(-1)).min(1)  # noqa: E731
    best_subset = min(nearest(fit[rng.choice(10000, 64, replace=False)]).mean() for _ in range(5))
    assert nearest(kmeans(fit, 64)).mean() < 0.9 * best_subset


def test_a_constant_dimension_keeps_the_distance_finite_and_strict():
    x = np.random.default_rng(1).standard_normal((1000, 3))
    x[:, 2] = 7.0  # a fixed goal coordinate
    distance, _ = StateDistance.fit(x)
    assert np.isfinite(distance.centres).all()
    assert distance(np.array([[0.0, 0.0, 7.1]]))[0] > 1e6


def _with_pair_output(path) -> ort.InferenceSession:
    """The model with its former ood_score (D, before the calibration) as a fourth output."""
    proto = onnx.load(str(path))
    proto.graph.output.append(onnx.helper.make_tensor_value_info(PAIR_SCORE, onnx.TensorProto.FLOAT, ["batch"]))
    return ort.InferenceSession(proto.SerializeToString(), providers=["CPUExecutionProvider"])


def _data(path, datasets_root, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(datasets_root))
    _, meta = read_model(path)
    return meta, model_training_data(path, meta)


@pytest.fixture(scope="module")
def plain_model(hopper_model, datasets_root, tmp_path_factory):
    """The hopper model's checkpoint exported without the calibration: ood_score is D."""
    plain = tmp_path_factory.mktemp("plain") / "plain.onnx"
    run_cli("export", str(hopper_model.parent / "run" / "checkpoint.pt"), "--out", str(plain), "--candidates", "2",
            "--no-ood-calibration", env_root=datasets_root)
    return plain


def test_the_graph_serves_the_smallest_tail_of_d_of_the_state_and_of_the_step(
        hopper_model, plain_model, datasets_root, monkeypatch):
    meta, t = _data(hopper_model, datasets_root, monkeypatch)
    described = json.loads(meta[C.META_OOD_CALIBRATION])
    assert described["centres"] == min(CENTRES, len(t.observations) // 2) and described["pair_score"] is not None
    calibration = fit_calibration(onnx.load(str(plain_model)).SerializeToString(), meta, t)  # as the export fitted it
    assert [term.view for term in calibration.terms] == ["state", "step"]
    assert calibration.terms[0].tail.median == pytest.approx(described["state_distance"]["median"])
    assert calibration.terms[1].tail.median == pytest.approx(described["step_distance"]["median"])
    feeds = served_feeds(meta, t, 1, 64, seed=3)[0]
    obs, prev = feeds[C.OBSERVATION].copy(), feeds[C.PREV_OBSERVATION].copy()
    spread = t.observations.std(axis=0)
    obs[:8] += 10 * spread  # eight states far from every training state (and so a step far from the data's)
    prev[8:16] = obs[8:16] + 10 * spread  # eight known states reached by a step the data never took
    feeds = {**feeds, C.OBSERVATION: obs, C.PREV_OBSERVATION: prev}
    _, _, ood, pair = _with_pair_output(hopper_model).run(None, feeds)
    np.testing.assert_allclose(ood, calibration.score(pair, obs, prev), rtol=1e-4, atol=1e-7)
    assert (ood[:16] < 1e-6).all()
    state, step = (term(obs[8:16], prev[8:16]) for term in calibration.terms)
    assert (state > 1e-3).all() and (step < 1e-6).all()  # flagged by the step term alone
    assert np.median(ood[16:]) > 0.1  # the data's own steps: spread over (0, 1), not flagged


def test_without_the_calibration_the_score_is_d_and_calibrating_later_gives_the_export(
        hopper_model, plain_model, datasets_root, monkeypatch, tmp_path):
    meta_plain, t = _data(plain_model, datasets_root, monkeypatch)
    assert C.META_OOD_CALIBRATION not in meta_plain
    assert not any(n.name.startswith(NODE_PREFIX) for n in onnx.load(str(plain_model)).graph.node)
    feeds = served_feeds(meta_plain, t, 1, 64, seed=4)[0]
    d_alone = ort.InferenceSession(str(plain_model), providers=["CPUExecutionProvider"]).run([C.OOD_SCORE], feeds)[0]
    _, _, _, pair = _with_pair_output(hopper_model).run(None, feeds)
    np.testing.assert_allclose(d_alone, pair, rtol=1e-6)

    calibrated = tmp_path / "calibrated.onnx"
    r = calibrate_ood_score(plain_model, calibrated)
    want = ort.InferenceSession(str(hopper_model), providers=["CPUExecutionProvider"]).run(None, feeds)
    got = ort.InferenceSession(str(calibrated), providers=["CPUExecutionProvider"]).run(None, feeds)
    for w, g in zip(want, got):
        np.testing.assert_allclose(g, w, rtol=1e-5, atol=1e-7)
    _, meta = read_model(calibrated)
    assert json.loads(meta[C.META_OOD_QUANTILES]) == r["ood_quantiles"]
    assert meta[C.META_OOD_THRESHOLD] == str(r["ood_quantiles"]["q01"])
    with pytest.raises(ExportError, match="already calibrated"):
        calibrate_ood_score(calibrated)


def test_the_threshold_flags_about_one_percent_of_training_pairs_as_served(hopper_model, datasets_root, monkeypatch):
    meta, t = _data(hopper_model, datasets_root, monkeypatch)
    threshold = float(meta[C.META_OOD_THRESHOLD])
    assert threshold == json.loads(meta[C.META_OOD_QUANTILES])["q01"] < json.loads(meta[C.META_OOD_QUANTILES])["q50"]
    session = ort.InferenceSession(str(hopper_model), providers=["CPUExecutionProvider"])
    # other noise than the calibration's (the tiny dataset has fewer pairs than the calibration takes)
    fresh = np.concatenate([session.run([C.OOD_SCORE], f)[0] for f in served_feeds(meta, t, 4, 256, seed=9)])
    assert 0.0 < np.mean(fresh < threshold) < 0.05


def test_a_model_without_d_serves_the_distance_tails_alone(datasets_root, monkeypatch, tmp_path):
    run_cli("train", "--dataset", "test/hopper/random-v0", "--algo", "dql", "--steps", "10", "--run-dir",
            str(tmp_path / "run"), "--eval-every", "0", *SMALL, "--set", "checkpoint_every=10", env_root=datasets_root)
    model = tmp_path / "dql.onnx"
    run_cli("export", str(tmp_path / "run" / "checkpoint.pt"), "--out", str(model), "--candidates", "2",
            env_root=datasets_root)
    meta, t = _data(model, datasets_root, monkeypatch)
    assert json.loads(meta[C.META_OOD_CALIBRATION])["pair_score"] is None  # D's place holds a constant 1
    feeds = served_feeds(meta, t, 1, 32, seed=5)[0]
    has_next = t.has_next
    state = DistanceTerm.fit("state", t.observations)
    step = DistanceTerm.fit("step", t.next_observations[has_next] - t.observations[has_next])
    ood = ort.InferenceSession(str(model), providers=["CPUExecutionProvider"]).run([C.OOD_SCORE], feeds)[0]
    obs, prev = feeds[C.OBSERVATION], feeds[C.PREV_OBSERVATION]
    np.testing.assert_allclose(ood, np.minimum(state(obs, prev), step(obs, prev)), rtol=1e-4, atol=1e-7)


def test_stamp_bounds_writes_the_training_datas_bounds_into_an_older_model(
        plain_model, datasets_root, monkeypatch, tmp_path):
    meta, t = _data(plain_model, datasets_root, monkeypatch)
    proto = onnx.load(str(plain_model))
    older = {k: v for k, v in meta.items() if k != C.META_OBS_BOUNDS}
    older["dmgdp.checkpoint_path"] = "/home/someone/run/checkpoint.pt"  # a stale key of older exports
    del proto.metadata_props[:]
    onnx.helper.set_model_props(proto, older)
    model = tmp_path / "older.onnx"
    onnx.save(proto, str(model))

    out = run_cli("stamp-bounds", str(model), env_root=datasets_root).stdout
    _, stamped = read_model(model)
    assert json.loads(stamped[C.META_OBS_BOUNDS]) == json.loads(meta[C.META_OBS_BOUNDS])
    assert "dmgdp.checkpoint_path" not in stamped
    assert json.loads(out.splitlines()[-1])["low"] == json.loads(meta[C.META_OBS_BOUNDS])["low"]


def test_the_windowed_score_is_set_on_the_data_and_served_per_stream(hopper_model, datasets_root, monkeypatch):
    """The export's drift is the data's -log score at its 90 % point, its threshold above every sum along
    the data's own stretches; the runtime sums each stream's scores with it, and a stream fed states
    shifted off the data alarms where the data's own never do."""
    from dmgdp_runtime.runtime import PolicyRuntime, PolicyStream
    from dmgdp_runtime.windowed import cusum_step

    meta, t = _data(hopper_model, datasets_root, monkeypatch)
    cusum = json.loads(meta[C.META_OOD_CUSUM])
    assert cusum["drift"] > 0 and cusum["threshold"] > 0
    runtime = PolicyRuntime(hopper_model, seed=0)
    assert runtime.ood_cusum == (cusum["drift"], cusum["threshold"])
    episode = np.flatnonzero(~t.has_next)[0] + 1  # the first episode's transitions
    clean, shifted, total = PolicyStream(1), PolicyStream(1), 0.0
    std = t.observations.std(axis=0)
    for i in range(episode):
        out = runtime.act_streams([clean], t.observations[i:i + 1])
        total = cusum_step(total, float(out.ood_score[0]), cusum["drift"])
        assert clean.cusum == pytest.approx(total)  # the stream's own sum, step by step
        runtime.act_streams([shifted], t.observations[i:i + 1] + 1.5 * std)  # a sensor offset on every dimension
    assert not runtime.persistent_ood(clean) and runtime.persistent_ood(shifted)
    shifted.reset()
    assert shifted.cusum == 0.0 and not runtime.persistent_ood(shifted)


@pytest.mark.parametrize("value, message", [('{"drift": "x", "threshold": 3}', "unreadable"),
                                            ('{"drift": 0.1, "threshold": 0}', "threshold > 0"),
                                            ('{"drift": 0.1}', "unreadable")])
def test_a_windowed_score_that_cannot_serve_is_refused(hopper_model, tmp_path, value, message):
    from dmgdp_runtime.runtime import ModelError, PolicyRuntime
    from tests.hostile_models import edited

    with pytest.raises(ModelError, match=message):
        PolicyRuntime(edited(onnx.load(str(hopper_model)), tmp_path / "cusum.onnx", **{C.META_OOD_CUSUM: value}))
