import time, sys, numpy as np, onnxruntime as ort, openvino as ov
from dmgdp_runtime import contract as C
path = sys.argv[1]
rng = np.random.default_rng(0)
def feeds():
    return {C.OBSERVATION: rng.standard_normal((1,17),dtype=np.float32), C.NOISE: rng.standard_normal((1,50,6,6),dtype=np.float32),
            C.PREV_OBSERVATION: rng.standard_normal((1,17),dtype=np.float32), C.PREV_ACTION: rng.uniform(-1,1,(1,6)).astype(np.float32)}
so = ort.SessionOptions(); so.intra_op_num_threads = 1
s = ort.InferenceSession(path, so, providers=["CPUExecutionProvider"])
core = ov.Core()
variants = {}
for name, cfg in (("ov_fp32", {"INFERENCE_NUM_THREADS": 1, "INFERENCE_PRECISION_HINT": "f32", "PERFORMANCE_HINT": "LATENCY"}),
                  ("ov_default", {"INFERENCE_NUM_THREADS": 1, "PERFORMANCE_HINT": "LATENCY"})):
    variants[name] = core.compile_model(path, "CPU", cfg)
    print(name, "precision", variants[name].get_property("INFERENCE_PRECISION_HINT"))
reqs = {k: v.create_infer_request() for k, v in variants.items()}
f = feeds()
ref = s.run(None, f)
for k, r in reqs.items():
    out = r.infer(f)
    vals = list(out.values())
    print(k, "max|action diff| vs ort", float(np.abs(vals[0] - ref[0]).max()), "ood diff", float(np.abs(vals[2]-ref[2]).max()))
times = {k: [] for k in ["ort", *reqs]}
for rnd in range(5):
    for k in times:
        f = feeds()
        t0 = time.perf_counter()
        for _ in range(100):
            if k == "ort": s.run(None, f)
            else: reqs[k].infer(f)
        times[k].append((time.perf_counter() - t0) / 100 * 1e6)
for k, v in times.items():
    print(k, "median of 5 rounds (us/call):", round(float(np.median(v)), 1))
