"""Issue 16, int8 variants, round 2 (run as: MINARI_DATASETS_PATH=$PWD/../shared/datasets .venv/bin/python reports/int8-cpu/variants_2.py hidden-only actor-only actor-hidden-only).
Which products to quantize: the 256 x 256 layers only, everything but the critics and D, or both restrictions; then thread CPU time per action, alternating. Outputs go to /tmp."""
import json, sys, time, numpy as np, onnx
from pathlib import Path
from onnx import numpy_helper
from onnxruntime.quantization import CalibrationDataReader, QuantFormat, QuantType, quantize_static
from export.quantize import action_difference
from export.ood_calibration import served_feeds as calibration_feeds
from export.onnx_export import read_model, model_training_data
from dmgdp_runtime.runtime import PolicyRuntime
from dmgdp_runtime.rollout import evaluate_model
src = Path("models/halfcheetah-medium-dmgdp.onnx")
proto, meta = read_model(src)
for i, n in enumerate(proto.graph.node): n.name = f"{n.op_type}_{i}"
named = "/tmp/named.onnx"; onnx.save(proto, named)
inits = {t.name: numpy_helper.to_array(t).shape for t in proto.graph.initializer}
concat = next(i for i, n in enumerate(proto.graph.node) if n.op_type == "Concat")
prods = [(i, n) for i, n in enumerate(proto.graph.node) if n.op_type in ("Gemm", "MatMul")]
shape = lambda n: inits.get(n.input[1])
hidden = [n.name for i, n in prods if shape(n) == (256, 256)]
critic = [n.name for i, n in prods if i > concat]
allp = [n.name for i, n in prods]
t = model_training_data(src, meta)
feeds = calibration_feeds(meta, t, 8, 64, 0); test = calibration_feeds(meta, t, 4, 64, 1)
class R(CalibrationDataReader):
    def __init__(self): self.it = iter(feeds)
    def get_next(self): return next(self.it, None)
variants = {"hidden-only": [n for n in allp if n not in hidden],
            "actor-only": critic,
            "actor-hidden-only": [n for n in allp if n not in hidden or n in critic]}
print({k: len(allp) - len(v) for k, v in variants.items()}, "of", len(allp), flush=True)
fp = evaluate_model(str(src), 10, 100).summary()["normalized_score_mean"]
outs = {}
for name in sys.argv[1:]:
    out = f"/tmp/q-{name}.onnx"
    quantize_static(named, out, R(), quant_format=QuantFormat.QOperator, op_types_to_quantize=["MatMul", "Gemm"],
                    per_channel=True, activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8, nodes_to_exclude=variants[name])
    m = onnx.load(out); onnx.helper.set_model_props(m, meta); onnx.save(m, out)
    d = action_difference(src.read_bytes(), Path(out).read_bytes(), test)
    s = evaluate_model(out, 10, 100).summary()["normalized_score_mean"]
    print(name, json.dumps(d), "score", round(s, 2), "fp32", round(fp, 2), flush=True)
    outs[name] = out
rts = {"fp32": PolicyRuntime(src, seed=0), **{k: PolicyRuntime(v, seed=0) for k, v in outs.items()}}
obs = rts["fp32"].reference_observation()
res = {k: [] for k in rts}
for r in range(20):
    for k, rt in rts.items():
        t0 = time.thread_time()
        for _ in range(50): rt.act(obs)
        res[k].append((time.thread_time() - t0) * 2e4)
for k in rts: print(k, "cpu us/action median %.0f" % np.median(res[k]), "ratio to fp32 %.2f" % (np.median(res["fp32"]) / np.median(res[k])))
