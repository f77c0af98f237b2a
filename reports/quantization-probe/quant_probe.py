"""Issue 16, item 1, a first probe: onnxruntime int8 quantisation of the shipped K = 50 model on this CPU.

    .venv/bin/python reports/quantization-probe/quant_probe.py

Quantises MatMul / Gemm of models/halfcheetah-medium-dmgdp.onnx statically (calibrated on 200
dataset observations, per-channel int8 weights, uint8 activations, QOperator format) and dynamically,
then times the three models in alternating rounds (batch 1, one thread) and compares their actions on
the same noise. A probe for the next step, not a product: its outputs go to /tmp.
"""
import time, numpy as np, onnxruntime as ort, onnx
from onnxruntime.quantization import quantize_static, QuantType, QuantFormat, CalibrationDataReader, quantize_dynamic
import minari, os, sys
os.environ.setdefault("MINARI_DATASETS_PATH", os.path.join(os.path.dirname(__file__), "../../../shared/datasets"))
src="models/halfcheetah-medium-dmgdp.onnx"
m=onnx.load(src)
print({i.name:[d.dim_value or d.dim_param for d in i.type.tensor_type.shape.dim] for i in m.graph.input})
print(len(m.graph.node), "nodes", {n.op_type for n in m.graph.node})
ds=minari.load_dataset("d4rlgen/halfcheetah/medium-v0")
obs=np.concatenate([ep.observations[:-1] for ep in ds.iterate_episodes(range(20))]).astype(np.float32)
act=np.concatenate([ep.actions for ep in ds.iterate_episodes(range(20))]).astype(np.float32)
sess=ort.InferenceSession(src, providers=["CPUExecutionProvider"])
shapes={i.name:i.shape for i in sess.get_inputs()}
print(shapes)
K,N1=shapes["noise"][1],shapes["noise"][2]
rng=np.random.default_rng(0)
def feed(i):
    return {"observation":obs[i:i+1],"noise":rng.standard_normal((1,K,N1,6)).astype(np.float32),"prev_observation":obs[i-1:i],"prev_action":act[i-1:i]}
class R(CalibrationDataReader):
    def __init__(self): self.it=iter([feed(i) for i in range(1,4000,20)])
    def get_next(self): return next(self.it,None)
quantize_static(src,"/tmp/q8.onnx",R(),quant_format=QuantFormat.QOperator,op_types_to_quantize=["MatMul","Gemm"],per_channel=True,activation_type=QuantType.QUInt8,weight_type=QuantType.QInt8)
quantize_dynamic(src,"/tmp/qd.onnx",op_types_to_quantize=["MatMul","Gemm"])
so=ort.SessionOptions(); so.intra_op_num_threads=1; so.inter_op_num_threads=1
sessions={n:ort.InferenceSession(p,so,providers=["CPUExecutionProvider"]) for n,p in [("fp32",src),("int8-static",'/tmp/q8.onnx'),("int8-dynamic","/tmp/qd.onnx")]}
feeds=[feed(i) for i in range(1,2000,10)]
for r in range(3):
    for n,s in sessions.items():
        t=[]
        for f in feeds[:100]:
            t0=time.perf_counter(); s.run(None,f); t.append(time.perf_counter()-t0)
        print(r,n,"p50 %.0f us"%(np.median(t)*1e6))
outs={n:np.concatenate([s.run(None,f)[0] for f in feeds]) for n,s in sessions.items()}
for n in outs: print(n,"max|da|", np.abs(outs[n]-outs["fp32"]).max(), "mean", np.abs(outs[n]-outs["fp32"]).mean())
