"""Each native-plan operation's time, as the difference of the plan run to operation k and to k + 1
(best of three rounds of 4000 calls), the twelve largest:
    OMP_NUM_THREADS=1 .venv/bin/python reports/node-cost/plan_ops.py MODEL"""
import sys, timeit
import numpy as np
from dmgdp_runtime.runtime import PolicyRuntime
rt = PolicyRuntime(sys.argv[1], seed=0)
plan = rt._native
rt.act(rt.reference_observation())
arena, ops, params = plan._serve_args[:3]
N = 4000
prefix = [min(timeit.repeat(lambda: plan._run(arena, ops, params, k), number=N, repeat=3)) / N * 1e6 for k in range(len(plan.ops) + 1)]
print(f"empty {prefix[0]:.2f} us, all {prefix[-1]:.2f} us")
rows = sorted(((prefix[k+1]-prefix[k], k, plan.ops[k].tolist()) for k in range(len(plan.ops))), reverse=True)
for t, k, o in rows[:12]:
    print(f"{t:6.2f} us  op {k} code {o[0]} n {o[5]} m {o[6]}")
