"""Models' act() p50 with the caches hot, after 2 MB written between calls (L2 cleared), and after
64 MB (L3 cleared), the models in alternating calls:
    OMP_NUM_THREADS=1 .venv/bin/python reports/node-cost/cold_cache.py MODEL [MODEL ...]"""
import sys, time
import numpy as np
from dmgdp_runtime.runtime import PolicyRuntime
rts = [PolicyRuntime(m, seed=0) for m in sys.argv[1:]]
obs = rts[0].reference_observation()
junk = {k: np.ones(n // 4, np.float32) for k, n in (("L2", 2 << 20), ("L3", 64 << 20))}
for level in ("hot", "L2", "L3"):
    ts = [[] for _ in rts]
    for it in range(600 if level == "L3" else 3000):
        for i, rt in enumerate(rts):
            if level != "hot":
                junk[level] += 1.0
            t = time.perf_counter(); rt.act(obs); ts[i].append(time.perf_counter() - t)
    print(level, "  ".join(f"{m.split('/')[-1]} p50 {np.median(t)*1e6:.1f} us" for m, t in zip(sys.argv[1:], ts)))
