"""`dmgdp quantize`: an exported fp32 model -> int8 or fp16, checked in closed loop before it is written.

int8: the MatMul / Gemm weights become int8 per output channel; their input activations uint8 with
one scale per tensor, fixed by calibration on the model's own training data (states, the previous
pairs, and noise as the runtime draws it). Fixed scales keep every row of a batch a function of its
own inputs: a dynamic scale, computed from each batch, would let one robot's observation change
another's action in a fleet. onnxruntime serves it.

fp16: the same weights are stored as fp16 and cast back to float before their products, which still
compute in fp32: the model is its fp32 source with each weight rounded to 11 significant bits. It
halves the bytes a batch-1 action reads, which is what the native plan's time goes to (it reads the
halves as stored; onnxruntime folds the casts at load). Both keep the contract's inputs and outputs.

Two figures decide whether it may serve, both against the fp32 model it came from: the action
difference on the same inputs (action units), and the normalised score over closed-loop episodes
with the same seeds, which must lie within `tolerance` points.
"""

from __future__ import annotations

import hashlib
import tempfile
from collections import Counter
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
from onnx import numpy_helper

from dmgdp_core.checkpoint import atomic_write
from dmgdp_runtime.rollout import evaluate_model

from dmgdp_runtime import contract as C
from .onnx_export import ExportError, model_training_data, read_model
from .ood_calibration import NODE_PREFIX, served_feeds


def critic_products(proto: onnx.ModelProto, obs_dim: int, act_dim: int) -> list[str]:
    """Names of the twin critics' MatMul / Gemm nodes: from the layer that takes (s, a) to q_value. Their
    int8 error moves the argmax over the K candidates (reports/int8-cpu). A critic's first layer reads
    an action some product made; a one-step actor's, as wide, reads (s, z), made by none. A model
    serving one candidate has no critic: its q_value is 0."""
    weights = {t.name: tuple(t.dims) for t in proto.graph.initializer}
    producers = {out: node for node in proto.graph.node for out in node.output}

    def ancestors(names) -> set[str]:
        seen, todo = set(), list(names)
        while todo:
            node = producers.get(todo.pop())
            if node is not None and node.name not in seen:
                seen.add(node.name)
                todo.extend(node.input)
        return seen

    products = {n.name for n in proto.graph.node if n.op_type in ("Gemm", "MatMul")}
    above = ancestors([C.Q_VALUE])  # every node q_value depends on
    below, frontier = set(), {n.name for n in proto.graph.node if n.name in products
                              and weights.get(n.input[1], (0,))[0] == obs_dim + act_dim
                              and ancestors(n.input[:1]) & products}
    while frontier:  # every node downstream of the critics' first layers
        below |= frontier
        outs = {o for n in proto.graph.node if n.name in frontier for o in n.output}
        frontier = {n.name for n in proto.graph.node if outs & set(n.input)} - below
    return [n.name for n in proto.graph.node if n.name in above & below and n.op_type in ("Gemm", "MatMul")]


def quantize_int8(model_bytes: bytes, feeds: list[dict], keep_fp32: list[str]) -> onnx.ModelProto:
    """Static QOperator quantization of MatMul / Gemm but the nodes named in `keep_fp32` (the form that
    ran fastest here: reports/quantization-probe)."""
    from onnxruntime.quantization import CalibrationDataReader, QuantFormat, QuantType, quantize_static

    class Feeds(CalibrationDataReader):
        def __init__(self):
            self._it = iter(feeds)

        def get_next(self):
            return next(self._it, None)

    with tempfile.TemporaryDirectory() as tmp:
        src, dst = Path(tmp) / "fp32.onnx", Path(tmp) / "int8.onnx"
        src.write_bytes(model_bytes)
        quantize_static(str(src), str(dst), Feeds(), quant_format=QuantFormat.QOperator,
                        op_types_to_quantize=["MatMul", "Gemm"], per_channel=True, nodes_to_exclude=keep_fp32,
                        activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8)
        return onnx.load(str(dst))


def halve_weights(proto: onnx.ModelProto, keep_fp32: list[str]) -> onnx.ModelProto:
    """fp16 storage for the MatMul / Gemm weights but those of the nodes named in `keep_fp32`: each
    becomes an fp16 initializer and a Cast to float, placed before every node."""
    model = onnx.ModelProto()
    model.CopyFrom(proto)
    inits = {t.name: t for t in model.graph.initializer}
    uses = Counter(name for node in model.graph.node for name in node.input)
    casts = []
    for node in model.graph.node:
        name = node.input[1] if node.op_type in ("MatMul", "Gemm") and len(node.input) > 1 else ""
        if node.name in keep_fp32 or name not in inits or uses[name] != 1:
            continue
        w = numpy_helper.to_array(inits[name])
        if w.dtype != np.float32:
            continue
        half = w.astype(np.float16)
        if not np.isfinite(half).all() and np.isfinite(w).all():
            raise ExportError(f"weight {name} of {node.name} holds values beyond fp16's range "
                              f"(|w| up to {float(np.abs(w).max()):.4g} > 65504)")
        model.graph.initializer.remove(inits[name])
        model.graph.initializer.append(numpy_helper.from_array(half, f"{name}_fp16"))
        casts.append(onnx.helper.make_node("Cast", [f"{name}_fp16"], [name], name=f"cast_{name}", to=onnx.TensorProto.FLOAT))
    nodes = casts + list(model.graph.node)
    del model.graph.node[:]
    model.graph.node.extend(nodes)
    return model


def action_difference(reference: bytes, candidate: bytes, feeds: list[dict]) -> dict:
    """max and mean |action| difference (environment units) of two models on the same inputs."""
    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    ref, cand = (ort.InferenceSession(m, options, providers=["CPUExecutionProvider"]) for m in (reference, candidate))
    diff = np.concatenate([np.abs(ref.run([C.ACTION], f)[0] - cand.run([C.ACTION], f)[0]) for f in feeds])
    return {"max_abs_action_diff": float(diff.max()), "mean_abs_action_diff": float(diff.mean())}


def quantize_model(model: str | Path, out: str | Path, episodes: int = 10, seed: int = 0,
                   tolerance: float = 1.0, critic: bool = False, check: bool = True,
                   calibration_rows: int = 512, precision: str = "int8") -> dict:
    """Write the int8 or fp16 form of an fp32 model (atomically) once its closed-loop score is within
    `tolerance` normalised points of the fp32 model's over the same `episodes` (unless not `check`).
    The critics stay fp32 unless `critic`, and the OOD score's distances always do."""
    if precision not in C.QUANTIZED_PRECISIONS:
        raise ValueError(f"precision must be one of {list(C.QUANTIZED_PRECISIONS)}, got {precision!r}")
    if check and episodes < 1:
        raise ValueError(f"the closed-loop check needs at least one episode, got {episodes}")
    path = Path(model)
    proto, meta = read_model(path)
    for i, node in enumerate(proto.graph.node):  # models exported before nodes had names
        node.name = node.name or f"{node.op_type.lower()}_n{i}"
    if meta.get(C.META_PRECISION, "fp32") != "fp32":
        raise ExportError(f"model {path} is already {meta[C.META_PRECISION]}: quantize its fp32 source")
    missing = [k for k in C.REQUIRED_META if k not in meta]
    if missing:
        raise ExportError(f"model {path} is not a DMGDP policy: metadata lacks {missing}")
    source = path.read_bytes()
    transitions = model_training_data(path, meta)
    rows = max(1, calibration_rows // 8)
    keep = [] if critic else critic_products(proto, int(meta[C.META_OBS_DIM]), int(meta[C.META_ACT_DIM]))
    if not critic and not keep and int(meta.get(C.META_CANDIDATES, "1")) > 1:
        raise ExportError(f"model {path}: no critic layer found (a Gemm / MatMul taking obs_dim + act_dim inputs "
                          "that q_value depends on)")
    # the OOD distance's products stay fp32: squared distances need more than one uint8 scale can hold,
    # and their expanded form (|x|^2 - 2 x.c + |c|^2) loses what it has to fp16's rounding
    support = [n.name for n in proto.graph.node if n.name.startswith(NODE_PREFIX) and n.op_type in ("MatMul", "Gemm")]
    if precision == "int8":
        quantized = quantize_int8(proto.SerializeToString(), served_feeds(meta, transitions, 8, rows, seed=0),
                                  keep + support)
    else:
        quantized = halve_weights(proto, keep + support)
    meta = {**meta, C.META_PRECISION: precision, C.META_SOURCE_MODEL_SHA256: hashlib.sha256(source).hexdigest()}
    del quantized.metadata_props[:]
    onnx.helper.set_model_props(quantized, meta)
    data = quantized.SerializeToString()
    report = {"model": str(path), "out": str(out), "precision": precision, "nodes": len(quantized.graph.node),
              "fp32_products": len(keep),
              **action_difference(source, data, served_feeds(meta, transitions, 4, rows, seed=1))}
    if check:
        report.update(closed_loop_check(path, data, episodes, seed, tolerance))
        if not report["passed"]:
            raise ExportError(f"{precision} model of {path} failed the closed-loop check: {report['measure']} "
                              f"{report['score']:.2f} against fp32 {report['fp32_score']:.2f} over {episodes} "
                              f"episodes (seed {seed}), more than {tolerance} points apart; nothing was written")
    atomic_write(out, lambda f: f.write(data))
    report["sha256"] = hashlib.sha256(data).hexdigest()
    return report


def closed_loop_check(fp32_model: Path, quantized: bytes, episodes: int, seed: int, tolerance: float) -> dict:
    """Both models over the same seeded episodes in their environment."""
    with tempfile.TemporaryDirectory() as tmp:
        candidate = Path(tmp) / "quantized.onnx"
        candidate.write_bytes(quantized)
        fp32 = evaluate_model(str(fp32_model), episodes, seed).summary()
        got = evaluate_model(str(candidate), episodes, seed).summary()
    measure = "normalized_score_mean" if fp32.get("normalized_score_mean") is not None else "return_mean"
    score, ref = float(got[measure]), float(fp32[measure])  # without reference scores, returns
    return {"episodes": episodes, "seed": seed, "measure": measure, "score": score, "fp32_score": ref,
            "success_rate": got.get("success_rate"), "fp32_success_rate": fp32.get("success_rate"),
            "tolerance": tolerance, "passed": abs(score - ref) <= tolerance}
