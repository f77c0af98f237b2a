"""The native plan: each operator it lowers computes what onnxruntime computes, the runtime serves a
one-step model with it exactly as with onnxruntime (the stream, the checks, the OOD rules), and a
graph it cannot lower, or a plan that disagrees, is left to onnxruntime or refused."""

import json
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import pytest
from onnx import TensorProto, helper, numpy_helper

from dmgdp_runtime import contract as C
from dmgdp_runtime import native_graph as NG
from dmgdp_runtime.onnx_wire import WireError, read_graph
from dmgdp_runtime.runtime import ModelError, NonFiniteObservation, OutOfBoundsObservation, PolicyRuntime, PolicyStream

ROOT = Path(__file__).resolve().parents[1]
ONESTEP = ROOT / "models" / "halfcheetah-medium-dmgdp-onestep.onnx"
CHAIN = ROOT / "models" / "halfcheetah-medium-dmgdp.onnx"
OBS, ACT = 5, 3


def _every_operator_graph(path: Path) -> None:
    """A contract-shaped graph through every operator and broadcast the plan lowers."""
    rng = np.random.default_rng(0)
    inits, nodes = [], []

    def const(name, value):
        inits.append(numpy_helper.from_array(np.asarray(value), name))
        return name

    def node(op, inputs, output, **attrs):
        nodes.append(helper.make_node(op, inputs, [output], **attrs))
        return output

    f = lambda *shape: rng.standard_normal(shape).astype(np.float32)  # noqa: E731
    x = node("Sub", ["observation", const("mean", f(OBS))], "x")
    x = node("Mul", [x, const("half", np.float32(0.5))], "x2")
    z = node("Reshape", ["noise", const("shape", np.array([-1, ACT], np.int64))], "z")
    nodes.append(helper.make_node("Split", [z, const("sizes", np.array([1, 2], np.int64))], ["z1", "z2"], axis=1))
    nodes.append(helper.make_node("Split", [x], ["xa", "xb"], axis=1, num_outputs=2))  # 3 and 2
    pair = node("Reshape", [node("Concat", ["prev_observation", "prev_action"], "pp", axis=1),
                            const("rows", np.array([-1, 2, 4], np.int64))], "pp3")
    nodes.append(helper.make_node("Split", [pair, const("halves", np.array([1, 1], np.int64))], ["p1", "p2"], axis=1))
    pair = node("Reshape", [node("Concat", ["p2", "p1"], "pswap", axis=1), const("flat", np.array([-1, 8], np.int64))], "pflat")
    h = node("Concat", ["z2", "z1", "xb", "xa", pair], "h", axis=1)  # 16 wide
    h = node("Gemm", [h, const("w1", f(91, 16)), const("b1", f(91))], "g1", transB=1, alpha=0.5, beta=2.0)
    a = node("Tanh", [h], "t1")
    b = node("Softplus", [h], "sp")
    c = node("LeakyRelu", [h], "lr", alpha=0.2)
    d = node("Min", [a, b, const("cap", np.float32(0.7))], "mn")
    e = node("Max", [c, node("Neg", [d], "ng")], "mx")
    e = node("Div", [e, node("Add", [node("Exp", [node("Relu", [d], "rl")], "ex"), const("one", np.float32(1.0))], "den")], "dv")
    e = node("Sigmoid", [e], "sg")
    u = node("Unsqueeze", [e, const("ax2", np.array([2], np.int64))], "us")  # [b, 91, 1]
    e = node("Flatten", [u], "fl", axis=1)
    y = node("MatMul", [e, const("w2", f(91, ACT))], "mm")
    node("Clip", [y, const("lo", np.float32(-0.4)), const("hi", np.float32(0.6))], "action")
    q = node("ReduceSum", [e, const("ax1", np.array([1], np.int64))], "rs", keepdims=0)
    node("Identity", [node("Sub", [q, node("ReduceMax", [y, const("ax1b", np.array([1], np.int64))], "rmx", keepdims=0)], "qq")],
         "q_value")
    m = node("ReduceMin", [e, const("ax1c", np.array([1], np.int64))], "rmn", keepdims=1)  # [b, 1]
    s = node("ReduceSumSquare", [x, const("ax1d", np.array([1], np.int64))], "ss", keepdims=1)
    sq = node("Squeeze", [node("Add", [m, s], "ms"), const("ax1e", np.array([1], np.int64))], "sq")
    node("Sigmoid", [node("Neg", [sq], "nsq")], "ood_score")  # in (0, 1), never 0 by itself
    graph = helper.make_graph(
        nodes, "every_operator",
        [helper.make_tensor_value_info("observation", TensorProto.FLOAT, ["batch", OBS]),
         helper.make_tensor_value_info("noise", TensorProto.FLOAT, ["batch", 1, 1, ACT]),
         helper.make_tensor_value_info("prev_observation", TensorProto.FLOAT, ["batch", OBS]),
         helper.make_tensor_value_info("prev_action", TensorProto.FLOAT, ["batch", ACT])],
        [helper.make_tensor_value_info("action", TensorProto.FLOAT, ["batch", ACT]),
         helper.make_tensor_value_info("q_value", TensorProto.FLOAT, ["batch"]),
         helper.make_tensor_value_info("ood_score", TensorProto.FLOAT, ["batch"])], inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])
    bounds = {"low": [-2.0] * OBS, "high": [2.0] * OBS}
    meta = {C.META_CONTRACT_VERSION: C.CONTRACT_VERSION, C.META_OBS_DIM: str(OBS), C.META_ACT_DIM: str(ACT),
            C.META_ACTION_LOW: json.dumps([-1.0] * ACT), C.META_ACTION_HIGH: json.dumps([1.0] * ACT),
            C.META_N_TIMESTEPS: "0", C.META_CANDIDATES: "1", C.META_FORM: "onestep", C.META_ALGO: "test",
            C.META_DATASET_ID: "none", C.META_CHECKPOINT_SHA256: "", C.META_CONFIG: "{}",
            C.META_OBS_BOUNDS: json.dumps(bounds)}
    helper.set_model_props(model, meta)
    onnx.checker.check_model(model)
    onnx.save(model, path)


def test_each_operator_the_plan_lowers_computes_what_onnxruntime_computes(tmp_path):
    path = tmp_path / "ops.onnx"
    _every_operator_graph(path)
    plan = NG.NativeGraph(path, OBS, ACT, (1, 1, ACT), action_low=-np.ones(ACT), action_high=np.ones(ACT))
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    rng = np.random.default_rng(1)
    for _ in range(20):
        inputs = {C.OBSERVATION: rng.standard_normal((1, OBS)).astype(np.float32) * 3,
                  C.NOISE: rng.standard_normal((1, 1, 1, ACT)).astype(np.float32),
                  C.PREV_OBSERVATION: rng.standard_normal((1, OBS)).astype(np.float32),
                  C.PREV_ACTION: rng.uniform(-1, 1, (1, ACT)).astype(np.float32)}
        want = session.run(list(C.OUTPUTS), inputs)
        got = plan.run(*(inputs[name][0] for name in C.INPUTS))
        np.testing.assert_allclose(got[0], want[0][0], rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(got[1], want[1][0], rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(got[2], want[2][0], rtol=1e-5, atol=1e-5)


def _halved_every_operator_graph(path: Path) -> None:
    """The every-operator graph with its weights stored as fp16 (`dmgdp quantize --precision fp16`), the
    first product unscaled so that it reads halves too (91 outputs: a run of 64, one of three eights, three more)."""
    from export.quantize import halve_weights

    model = onnx.load(path)
    gemm = next(n for n in model.graph.node if n.op_type == "Gemm")
    for attr in gemm.attribute:
        if attr.name == "alpha":
            attr.f = 1.0
    onnx.save(halve_weights(model, []), path)


@pytest.mark.parametrize("f16c", [True, False], ids=["f16c", "portable"])
def test_fp16_weights_are_read_as_stored_and_computed_in_fp32(f16c, tmp_path, monkeypatch):
    if not f16c:  # the conversion a CPU without F16C runs, built here with F16C turned off
        monkeypatch.setattr(NG, "FLAGS", [*NG.FLAGS, "-mno-f16c"])
    fp32, fp16 = tmp_path / "ops.onnx", tmp_path / "ops-fp16.onnx"
    _every_operator_graph(fp32)
    fp16.write_bytes(fp32.read_bytes())
    _halved_every_operator_graph(fp16)
    plan = NG.NativeGraph(fp16, OBS, ACT, (1, 1, ACT), action_low=-np.ones(ACT), action_high=np.ones(ACT))
    halves = plan.ops[plan.ops[:, 0] == NG.OP_GEMV16]
    assert sorted(halves[:, 6].tolist()) == [ACT, 91]  # both products read fp16, none was widened
    sessions = [ort.InferenceSession(str(p), providers=["CPUExecutionProvider"]) for p in (fp16, fp32)]
    rng = np.random.default_rng(1)
    apart = 0.0
    for _ in range(20):
        inputs = {C.OBSERVATION: rng.standard_normal((1, OBS)).astype(np.float32) * 3,
                  C.NOISE: rng.standard_normal((1, 1, 1, ACT)).astype(np.float32),
                  C.PREV_OBSERVATION: rng.standard_normal((1, OBS)).astype(np.float32),
                  C.PREV_ACTION: rng.uniform(-1, 1, (1, ACT)).astype(np.float32)}
        want, unrounded = (s.run(list(C.OUTPUTS), inputs) for s in sessions)
        got = plan.run(*(inputs[name][0] for name in C.INPUTS))
        for mine, theirs in zip(got, want):
            np.testing.assert_allclose(mine, theirs[0], rtol=1e-5, atol=1e-6)
        apart = max(apart, float(np.abs(want[1] - unrounded[1]).max()))
    assert apart > 1e-4  # fp16 rounding moves the outputs: the plan matched the halves, not the fp32 source


def test_each_fp16_weight_is_read_as_the_float_it_stores(tmp_path, monkeypatch):
    """One-hot observations through two fp16 products give back their weights' rows exactly: every
    class of half (subnormal, signed zero, normal, the largest finite) in each part of the product
    (a run of 64 columns, the run of eights, the last few), by F16C and by the portable conversion."""
    from export.quantize import halve_weights

    edges = np.array([6e-8, -3e-6, 2.0 ** -14, 0.0, -0.0, 1.0, -1.5, 65504.0, -0.333, 1e-3], np.float32)
    wide = np.resize(edges, (OBS, 91))  # each row the classes in another order
    narrow = np.resize(edges[::-1], (OBS, ACT))
    inits = [numpy_helper.from_array(wide, "wide"), numpy_helper.from_array(narrow, "narrow"),
             numpy_helper.from_array(np.array([1], np.int64), "ax")]
    nodes = [helper.make_node("MatMul", ["observation", "narrow"], ["action"]),
             helper.make_node("MatMul", ["observation", "wide"], ["h"]),
             helper.make_node("ReduceMax", ["h", "ax"], ["q_value"], keepdims=0),
             helper.make_node("ReduceMin", ["h", "ax"], ["ood_score"], keepdims=0),
             helper.make_node("Identity", ["noise"], ["unused_noise"])]
    io = [helper.make_tensor_value_info(n, TensorProto.FLOAT, ["batch", d]) for n, d in
          (("observation", OBS), ("prev_observation", OBS), ("prev_action", ACT))]
    graph = helper.make_graph(nodes, "halves", [io[0], helper.make_tensor_value_info("noise", TensorProto.FLOAT, ["batch", 1, 1, ACT]),
                                                 *io[1:]],
                              [helper.make_tensor_value_info("action", TensorProto.FLOAT, ["batch", ACT]),
                               helper.make_tensor_value_info("q_value", TensorProto.FLOAT, ["batch"]),
                               helper.make_tensor_value_info("ood_score", TensorProto.FLOAT, ["batch"])], inits)
    path = tmp_path / "halves.onnx"
    onnx.save(halve_weights(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)]), []), path)
    halved = {t.name: numpy_helper.to_array(t) for t in onnx.load(path).graph.initializer}
    plain = list(NG.FLAGS)
    for flags in ([], ["-mno-f16c"]):
        monkeypatch.setattr(NG, "FLAGS", [*plain, *flags])
        plan = NG.NativeGraph(path, OBS, ACT, (1, 1, ACT), action_low=-np.ones(ACT), action_high=np.ones(ACT))
        assert (plan.ops[:, 0] == NG.OP_GEMV16).sum() == 2
        for i in range(OBS):
            one_hot = np.eye(OBS, dtype=np.float32)[i]
            action, q, ood = plan.run(one_hot, np.zeros((1, 1, ACT), np.float32), one_hot, np.zeros(ACT, np.float32))
            np.testing.assert_array_equal(action, halved["narrow_fp16"][i].astype(np.float32))
            row = halved["wide_fp16"][i].astype(np.float32)
            assert (q, ood) == (row.max(), row.min())
            plan.obs[:] = one_hot  # the product's output itself, every column
            plan._run(*plan._serve_args[:4])
            h = plan.arena[[op[1] for op in plan.ops.tolist() if op[0] == NG.OP_GEMV16 and op[6] == 91][0]:][:91]
            np.testing.assert_array_equal(h, row)


def _pair(model=ONESTEP, **kw):
    return (PolicyRuntime(model, seed=3, **kw), PolicyRuntime(model, seed=3, backend="onnxruntime", **kw))


def _same(native_out, onnx_out, native, onnx_rt):
    np.testing.assert_allclose(native_out.action, onnx_out.action, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(native_out.q_value, onnx_out.q_value, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(native_out.ood_score, onnx_out.ood_score, rtol=1e-4, atol=1e-7)
    assert native.stream.cusum == pytest.approx(onnx_rt.stream.cusum, rel=1e-5, abs=1e-6)
    assert (native.stream.prev is None) == (onnx_rt.stream.prev is None)
    if native.stream.prev is not None:
        for mine, theirs in zip(native.stream.prev, onnx_rt.stream.prev):
            assert mine.shape == theirs.shape
            np.testing.assert_allclose(mine, theirs, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("model", ["shipped", "every-operator"])
@pytest.mark.parametrize("out_of_bounds", ["reject", "clip", "allow"])
def test_the_runtime_serves_a_one_step_stream_natively_as_onnxruntime_does(out_of_bounds, model, tmp_path):
    path = ONESTEP
    if model == "every-operator":
        path = tmp_path / "ops.onnx"
        _every_operator_graph(path)
    native, onnx_rt = _pair(path, out_of_bounds=out_of_bounds)
    assert (native.backend, onnx_rt.backend) == ("native", "onnxruntime") and native.native_refused is None
    rng = np.random.default_rng(4)
    trial = native.trial_observations()
    outside = native.obs_high + (native.obs_high - native.obs_low)  # far beyond every bound
    served_outside = 0
    for step in range(60):
        obs = trial[step % len(trial)] + rng.normal(0, 0.05, native.obs_dim).astype(np.float32)
        if step % 7 == 3:
            obs = np.where(np.arange(native.obs_dim) == step % native.obs_dim, outside, obs).astype(np.float32)
        if step % 11 == 5:
            obs = obs.astype(np.float64)  # cast as the slow path casts it
        if step % 13 == 6:
            native.reset(), onnx_rt.reset()
        if step % 7 == 3 and out_of_bounds == "reject":
            for rt in (native, onnx_rt):
                with pytest.raises(OutOfBoundsObservation, match="dimensions"):
                    rt.act(obs)
            continue  # neither stream's noise moved: the next steps still agree
        if step % 7 == 3:
            served_outside += 1
            graph_says = native._native.run(np.clip(obs, native.obs_low, native.obs_high) if out_of_bounds == "clip"
                                            else obs, np.zeros((1, 1, native.act_dim)), obs, native.action_low)[2]
        mine, theirs = native.act(obs), onnx_rt.act(obs)
        _same(mine, theirs, native, onnx_rt)
        if step % 7 == 3:
            assert mine.ood_score == 0.0  # outside the bounds scores 0, whatever the graph says
            if model == "every-operator":
                assert graph_says > 0.0
    assert served_outside == (0 if out_of_bounds == "reject" else 9)
    bad = trial[0].copy()
    bad[2] = np.nan
    for rt in (native, onnx_rt):
        with pytest.raises(NonFiniteObservation):
            rt.act(bad)
    _same(native.act(trial[1]), onnx_rt.act(trial[1]), native, onnx_rt)


def test_a_fleet_row_and_explicit_pairs_agree_across_backends():
    native, onnx_rt = _pair()
    trial = native.trial_observations()
    streams = [[s for s in (native.stream,)], [onnx_rt.stream]]
    for step in range(10):  # the fleet node's batch of one robot
        rows = trial[step:step + 1]
        mine, theirs = native.act_streams(streams[0], rows), onnx_rt.act_streams(streams[1], rows)
        assert mine.action.shape == (1, native.act_dim) and mine.q_value.shape == mine.ood_score.shape == (1,)
        _same(mine, theirs, native, onnx_rt)
    others = [PolicyStream(5), PolicyStream(5)]  # two robots served one at a time: the plan's kept pair switches
    for step in range(8):
        mine = native.act_streams([streams[0][0] if step % 2 else others[0]], trial[step:step + 1])
        theirs = onnx_rt.act_streams([streams[1][0] if step % 2 else others[1]], trial[step:step + 1])
        np.testing.assert_allclose(mine.action, theirs.action, rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(mine.ood_score, theirs.ood_score, rtol=1e-4, atol=1e-7)
    for rt in (native, onnx_rt):  # an action the caller changes is not the next step's previous action
        rt.act(trial[5]).action[:] = 0.5
    _same(native.act(trial[6]), onnx_rt.act(trial[6]), native, onnx_rt)
    two = trial[:2]  # a batch: onnxruntime's path on both
    np.testing.assert_allclose(native.act(two).action, onnx_rt.act(two).action, rtol=1e-5, atol=1e-5)
    mine = native.act(trial[3], prev_observation=trial[4], prev_action=np.zeros(native.act_dim))
    theirs = onnx_rt.act(trial[3], prev_observation=trial[4], prev_action=np.zeros(native.act_dim))
    np.testing.assert_allclose(mine.action, theirs.action, rtol=1e-5, atol=1e-5)


def test_a_model_that_goes_wrong_on_some_inputs_goes_wrong_alike_natively(tmp_path):
    from tests.hostile_models import OBS_DIM, nan_below
    from tests.helpers import train_tiny
    from export.onnx_export import export_checkpoint

    export_checkpoint(train_tiny(tmp_path / "run"), tmp_path / "k1.onnx", candidates=1, unbounded=True)
    path = nan_below(onnx.load(tmp_path / "k1.onnx"), tmp_path / "nan.onnx", -1.5)  # NaN action below -1.5
    native, onnx_rt = _pair(path, out_of_bounds="allow")
    assert native.backend == "native", native.native_refused
    rng, nans = np.random.default_rng(6), 0
    for step in range(40):
        obs = rng.uniform(-1, 1, OBS_DIM).astype(np.float32)
        if step % 5 == 2:
            obs[step % OBS_DIM] = -3.0
        mine, theirs = native.act(obs), onnx_rt.act(obs)
        assert np.array_equal(np.isnan(mine.action), np.isnan(theirs.action))
        nans += int(np.isnan(mine.action).any())
        assert (native.stream.prev is None) == (onnx_rt.stream.prev is None) == bool(np.isnan(mine.action).any())
        finite = ~np.isnan(theirs.action)
        np.testing.assert_allclose(mine.action[finite], theirs.action[finite], rtol=1e-5, atol=1e-5)
    assert nans == 8


def test_robots_served_from_several_threads_get_what_they_get_served_alone():
    import threading

    runtime = PolicyRuntime(ONESTEP, seed=0)
    trial = runtime.trial_observations()

    def serve(streams, out, robot):
        for step in range(150):
            out[robot].append(runtime.act_streams([streams[robot]], trial[(step + robot) % len(trial)][None]).action[0])

    alone = {r: [] for r in range(4)}
    streams = [PolicyStream(r) for r in range(4)]
    for r in range(4):
        serve(streams, alone, r)
    together = {r: [] for r in range(4)}
    streams = [PolicyStream(r) for r in range(4)]
    threads = [threading.Thread(target=serve, args=(streams, together, r)) for r in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for r in range(4):  # the C loop releases the GIL: without the plan's lock, rows would mix
        np.testing.assert_array_equal(np.array(together[r]), np.array(alone[r]))


def test_a_plan_that_reaches_outside_its_arena_is_refused():
    plan = PolicyRuntime(ONESTEP, seed=0)._native
    sizes = (plan.obs.size, plan.prev_act.size, plan.noise.size, plan.arena.size)
    NG._check_extents(plan.ops, plan.io, sizes[0], sizes[1], sizes[2], sizes[3])  # the real plan passes
    gemv = int(np.flatnonzero(plan.ops[:, 0] == NG.OP_GEMV)[-1])
    for column, value in ((2, sizes[3] - 1), (3, sizes[3] - 10), (1, -1)):
        ops = plan.ops.copy()
        ops[gemv, column] = value
        with pytest.raises(NG.Unsupported, match=f"operation {gemv}'s"):
            NG._check_extents(ops, plan.io, *sizes)
    io = plan.io.copy()
    io[NG.IO_FIELDS.index("action")] = sizes[3] - 2
    with pytest.raises(NG.Unsupported, match="the action slot"):
        NG._check_extents(plan.ops, io, *sizes)


def test_a_graph_the_plan_cannot_lower_is_left_to_onnxruntime_or_refused():
    chain = PolicyRuntime(CHAIN, seed=0)
    assert chain.backend == "onnxruntime" and "operator" in chain.native_refused
    with pytest.raises(ModelError, match="cannot be served by the native plan: operator"):
        PolicyRuntime(CHAIN, seed=0, backend="native")
    with pytest.raises(ValueError, match="backend must be one of"):
        PolicyRuntime(ONESTEP, backend="cuda")


def test_a_plan_that_disagrees_with_onnxruntime_is_not_served(monkeypatch):
    run = NG.NativeGraph.run

    def off_by_a_little(self, *inputs):
        action, q, ood = run(self, *inputs)
        return action + 1e-3, q, ood

    monkeypatch.setattr(NG.NativeGraph, "run", off_by_a_little)
    runtime = PolicyRuntime(ONESTEP, seed=0)
    assert runtime.backend == "onnxruntime" and "action differs from onnxruntime's on trial row 0" in runtime.native_refused
    with pytest.raises(ModelError, match="action differs"):
        PolicyRuntime(ONESTEP, seed=0, backend="native")


def test_native_off_by_environment(monkeypatch, tmp_path):
    monkeypatch.setenv("DMGDP_NATIVE", "0")
    runtime = PolicyRuntime(ONESTEP, seed=0)
    assert runtime.backend == "onnxruntime" and runtime.native_refused == "DMGDP_NATIVE=0"
    monkeypatch.setenv("DMGDP_NATIVE", "1")
    monkeypatch.setenv("CC", str(tmp_path / "no-such-compiler"))
    monkeypatch.setenv("DMGDP_CACHE", str(tmp_path / "cache"))  # nothing built yet: the compiler is needed
    runtime = PolicyRuntime(ONESTEP, seed=0)
    assert runtime.backend == "onnxruntime" and "could not be built" in runtime.native_refused


def test_a_source_the_compiler_rejects_is_not_compiled_again_at_every_load(tmp_path, monkeypatch):
    from dmgdp_runtime.native import NativeUnavailable, compiled

    calls = tmp_path / "calls"
    compiler = tmp_path / "cc"
    compiler.write_text(f"#!/bin/sh\necho x >> {calls}\nexec gcc \"$@\"\n")
    compiler.chmod(0o755)
    monkeypatch.setenv("CC", str(compiler))
    monkeypatch.setenv("DMGDP_CACHE", str(tmp_path / "cache"))
    broken = tmp_path / "broken.c"
    broken.write_text("int f(void) { return ; ")
    for _ in range(3):
        with pytest.raises(NativeUnavailable, match="did not compile"):
            compiled(broken, ["-O1", "-fPIC", "-shared"])
    assert calls.read_text().count("x") == 1
    broken.write_text("int f(void) { return 7; }\n")  # another source: built
    assert compiled(broken, ["-O1", "-fPIC", "-shared"]).f() == 7


def test_the_wire_reader_reads_what_onnx_reads_and_refuses_damage(tmp_path):
    data = ONESTEP.read_bytes()
    graph, model = read_graph(data), onnx.load(ONESTEP)
    assert [n.op_type for n in graph.nodes] == [n.op_type for n in model.graph.node]
    assert [n.inputs for n in graph.nodes] == [list(n.input) for n in model.graph.node]
    for mine, theirs in zip(graph.nodes, model.graph.node):
        for attr in theirs.attribute:
            assert mine.attributes[attr.name] == pytest.approx(helper.get_attribute_value(attr))
    for tensor in model.graph.initializer:
        np.testing.assert_array_equal(graph.initializers[tensor.name], numpy_helper.to_array(tensor))
    assert graph.inputs == list(C.INPUTS) and graph.outputs == list(C.OUTPUTS)
    with pytest.raises(WireError):
        read_graph(data[: len(data) // 2])
    onnx.save(model, tmp_path / "external.onnx", save_as_external_data=True, size_threshold=1024)
    with pytest.raises(WireError, match="external file"):
        read_graph((tmp_path / "external.onnx").read_bytes())
