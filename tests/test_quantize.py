"""`dmgdp quantize`: static int8 and fp16-weight models that keep the contract, compute each row of a
batch on its own, and are written only after the closed-loop check against their fp32 source."""

import json

import numpy as np
import onnx
import pytest

from dmgdp_runtime import contract as C
from export.onnx_export import ExportError
from export.ood_calibration import NODE_PREFIX
from export.quantize import critic_products, quantize_model
from dmgdp_runtime.runtime import PolicyRuntime
from tests.helpers import run_cli


@pytest.fixture(scope="module")
def int8_model(hopper_model, datasets_root, tmp_path_factory):
    out = tmp_path_factory.mktemp("int8") / "hopper-int8.onnx"
    proc = run_cli("quantize", str(hopper_model), "--out", str(out), "--episodes", "2", "--tolerance", "1000",
                   env_root=datasets_root)
    return out, json.loads(proc.stdout.strip().splitlines()[-1])


def test_an_int8_model_keeps_the_contract_and_says_its_precision_and_source(int8_model, hopper_model):
    out, report = int8_model
    proto = onnx.load(str(out))
    meta = {p.key: p.value for p in proto.metadata_props}
    assert meta[C.META_PRECISION] == "int8" and meta[C.META_DATASET_ID] == "test/hopper/random-v0"
    import hashlib
    assert meta[C.META_SOURCE_MODEL_SHA256] == hashlib.sha256(hopper_model.read_bytes()).hexdigest()
    ops = {n.op_type for n in proto.graph.node}
    assert "QLinearMatMul" in ops or "QGemm" in ops, ops  # the products really are int8
    runtime = PolicyRuntime(out, seed=0)
    assert runtime.precision == "int8" and PolicyRuntime(hopper_model).precision == "fp32"
    assert report["passed"] and report["episodes"] == 2 and report["measure"] == "normalized_score_mean"
    # the twin critics (4 layers each) stay fp32: their error would move the choice among the candidates
    # and so do the OOD score's distances (the state's and the step's): squared distances outgrow one uint8 scale
    distances = [n.op_type for n in proto.graph.node
                 if n.name.startswith(NODE_PREFIX) and ("Gemm" in n.op_type or "MatMul" in n.op_type)]
    assert distances == ["Gemm", "Gemm"]
    assert report["fp32_products"] == 8 and sum(n.op_type == "Gemm" for n in proto.graph.node) == 8 + 2
    # in action units, at most the action range (2 here): a candidate switch moves the action that far
    assert 0 < report["mean_abs_action_diff"] <= report["max_abs_action_diff"] <= 2.0 + 1e-6


def test_an_fp16_model_stores_its_weights_as_halves_and_computes_like_its_source(hopper_model, datasets_root, tmp_path):
    out = tmp_path / "hopper-fp16.onnx"
    proc = run_cli("quantize", str(hopper_model), "--out", str(out), "--precision", "fp16", "--episodes", "2",
                   env_root=datasets_root)
    report = json.loads(proc.stdout.strip().splitlines()[-1])
    proto, source = onnx.load(str(out)), onnx.load(str(hopper_model))
    meta = {p.key: p.value for p in proto.metadata_props}
    assert meta[C.META_PRECISION] == "fp16" and report["precision"] == "fp16"
    halves = {t.name for t in proto.graph.initializer if t.data_type == onnx.TensorProto.FLOAT16}
    casts = [n for n in proto.graph.node if n.op_type == "Cast"]
    assert {n.input[0] for n in casts} == halves and len(proto.graph.node) == len(source.graph.node) + len(casts)
    # every product reads a half but the critics' 8 and the OOD distances' 2, which stay fp32
    weights = {n.input[1] for n in proto.graph.node if n.op_type in ("Gemm", "MatMul")}
    assert len(weights - {n.output[0] for n in casts}) == report["fp32_products"] + 2 == 8 + 2
    kept = set(critic_products(source, 11, 3))
    assert not kept & {n.name for n in proto.graph.node if n.op_type in ("Gemm", "MatMul")
                       and n.input[1] in {c.output[0] for c in casts}}
    # the same graph as its source, each weight rounded: onnxruntime computes in fp32 on the rounded weights
    assert 0 < report["max_abs_action_diff"] < 0.05 and report["passed"]
    assert PolicyRuntime(out, seed=0).precision == "fp16"


def test_a_weight_beyond_fp16s_range_is_refused_by_name():
    from onnx import TensorProto, helper, numpy_helper

    from export.quantize import halve_weights

    def model(largest: float):
        w = np.full((3, 2), 0.5, np.float32)
        w[1, 0] = largest
        return helper.make_model(helper.make_graph(
            [helper.make_node("MatMul", ["x", "w_big"], ["y"], name="layer")], "g",
            [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 3])],
            [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 2])], [numpy_helper.from_array(w, "w_big")]))

    with pytest.raises(ExportError, match="w_big of layer holds values beyond fp16's range"):
        halve_weights(model(1e5), [])  # fp16's largest finite value is 65504
    halved = halve_weights(model(6e4), [])
    assert [t.data_type for t in halved.graph.initializer] == [TensorProto.FLOAT16]


def test_the_critics_are_found_only_where_a_critic_chooses_among_candidates():
    """A one-step actor's first layer is as wide as a critic's (obs + noise of the action's size): it is
    not a critic, and a model serving one candidate has none."""
    from pathlib import Path

    models = Path(__file__).resolve().parents[1] / "models"
    for name, want in (("halfcheetah-medium-dmgdp-served.onnx", 0), ("halfcheetah-medium-dmgdp-onestep.onnx", 0),
                       ("halfcheetah-medium-dmgdp.onnx", 8)):
        proto = onnx.load(str(models / name))
        for i, node in enumerate(proto.graph.node):
            node.name = node.name or f"{node.op_type.lower()}_n{i}"
        assert len(critic_products(proto, 17, 6)) == want, name


def test_each_row_of_an_int8_batch_depends_on_its_own_inputs_only(int8_model):
    """Fixed activation scales: a fleet's robots cannot change each other's actions through the batch."""
    runtime = PolicyRuntime(int8_model[0], seed=0)
    rng = np.random.default_rng(3)
    lo, hi = runtime.obs_low, runtime.obs_high
    obs = (lo + (hi - lo) * rng.uniform(0.3, 0.7, (6, runtime.obs_dim))).astype(np.float32)
    obs[5] *= 40.0  # one far-off row, which a per-batch scale would spread to the others
    noise = rng.standard_normal((6, runtime.candidates, runtime.n_timesteps + 1, runtime.act_dim)).astype(np.float32)
    prev_a = np.zeros((6, runtime.act_dim), np.float32)
    feed = lambda rows: {C.OBSERVATION: obs[rows], C.NOISE: noise[rows], C.PREV_OBSERVATION: obs[rows],  # noqa: E731
                         C.PREV_ACTION: prev_a[rows]}
    batch = runtime.session.run(None, feed(slice(0, 6)))
    for row in range(5):
        alone = runtime.session.run(None, feed(slice(row, row + 1)))
        for got, want in zip(batch, alone):
            np.testing.assert_allclose(got[row], want[0], rtol=0, atol=1e-6)


def test_a_model_that_fails_the_closed_loop_check_is_not_written(hopper_model, minari_env, tmp_path):
    out = tmp_path / "never.onnx"
    with pytest.raises(ExportError, match="failed the closed-loop check.*nothing was written"):
        quantize_model(hopper_model, out, episodes=1, tolerance=-1.0)
    assert not out.exists() and not list(tmp_path.iterdir())


def test_only_fp32_models_with_their_data_quantize(int8_model, hopper_model, minari_env, tmp_path, monkeypatch):
    with pytest.raises(ExportError, match="already int8"):
        quantize_model(int8_model[0], tmp_path / "twice.onnx", check=False)
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "empty"))
    with pytest.raises(ExportError, match="test/hopper/random-v0.*not found"):
        quantize_model(hopper_model, tmp_path / "nodata.onnx", check=False)


def test_the_gate_passes_at_the_measured_gap_and_refuses_below_it(int8_model, hopper_model, minari_env, tmp_path):
    """The closed-loop gate at real tolerances: the int8 model's own score gap passes, half of it does not."""
    gap = abs(int8_model[1]["score"] - int8_model[1]["fp32_score"])
    report = quantize_model(hopper_model, tmp_path / "at-gap.onnx", episodes=2, tolerance=gap + 1e-6)
    assert report["passed"] and abs(report["score"] - report["fp32_score"]) == pytest.approx(gap)
    if gap > 1e-3:
        with pytest.raises(ExportError, match="failed the closed-loop check"):
            quantize_model(hopper_model, tmp_path / "below.onnx", episodes=2, tolerance=gap / 2)
        assert not (tmp_path / "below.onnx").exists()
