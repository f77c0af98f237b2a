"""Issue 16, int8 variants, round 1 (run as: MINARI_DATASETS_PATH=$PWD/../shared/datasets .venv/bin/python reports/int8-cpu/variants_1.py minmax percentile no-critic entropy).
Calibration methods over all MatMul / Gemm; "no-critic" excluded nothing (the shipped model's nodes had no names then). Outputs go to /tmp."""
import json, sys, time, tempfile, numpy as np, onnx
from pathlib import Path
from onnxruntime.quantization import CalibrationDataReader, QuantFormat, QuantType, quantize_static, CalibrationMethod
from export.quantize import action_difference
from export.ood_calibration import served_feeds as calibration_feeds
from export.onnx_export import read_model, model_training_data
from dmgdp_runtime.runtime import PolicyRuntime
from dmgdp_runtime.rollout import evaluate_model
src = Path("models/halfcheetah-medium-dmgdp.onnx")
proto, meta = read_model(src)
t = model_training_data(src, meta)
feeds = calibration_feeds(meta, t, 8, 64, 0)
test = calibration_feeds(meta, t, 4, 64, 1)
names = [n.name for n in proto.graph.node]
ops = [(n.name, n.op_type, list(n.input)) for n in proto.graph.node]
# the critic: nodes after the final Clip of the chain (Concat onward)
concat = next(i for i, n in enumerate(proto.graph.node) if n.op_type == "Concat")
critic_nodes = [n.name for n in proto.graph.node[concat:] if n.op_type in ("Gemm", "MatMul")]
print("critic gemms", len(critic_nodes), "unnamed" if not all(critic_nodes) else "")
class R(CalibrationDataReader):
    def __init__(self): self.it = iter(feeds)
    def get_next(self): return next(self.it, None)
variants = {
  "minmax": {},
  "percentile": {"calibrate_method": CalibrationMethod.Percentile},
  "entropy": {"calibrate_method": CalibrationMethod.Entropy},
  "no-critic": {"nodes_to_exclude": critic_nodes},
}
fp = evaluate_model(str(src), 10, 100).summary()["normalized_score_mean"]
print("fp32", fp, flush=True)
for name in sys.argv[1:]:
    out = f"/tmp/q-{name}.onnx"
    quantize_static(str(src), out, R(), quant_format=QuantFormat.QOperator, op_types_to_quantize=["MatMul", "Gemm"],
                    per_channel=True, activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8, **variants[name])
    m = onnx.load(out); onnx.helper.set_model_props(m, meta); onnx.save(m, out)
    d = action_difference(src.read_bytes(), Path(out).read_bytes(), test)
    s = evaluate_model(out, 10, 100).summary()["normalized_score_mean"]
    print(name, json.dumps(d), "score", round(s, 2), "fp32", round(fp, 2), flush=True)
