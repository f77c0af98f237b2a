"""The diagnostics summary of a tuning sweep (issue 13), one row per trial over its last 2000 steps:

    python3 reports/diag.py SWEEP_DIR        (a runs/sweeps/NAME folder, or a report's sweep/ folder)
"""
import csv, glob, json, sys
import numpy as np
rows=[]
for run in sorted(glob.glob(sys.argv[1] + "/runs/*/")):
    name = run.rstrip('/').split('/')[-1]
    ds, label, seed = name.split('__')[:3]
    m = list(csv.DictReader(open(run + "metrics.csv")))
    e = list(csv.DictReader(open(run + "eval.csv"))) if glob.glob(run + "eval.csv") else []
    last = m[-4:]  # the last 2000 steps (log every 500)
    def avg(k):
        vals = [float(r[k]) for r in last if r.get(k) not in (None, "")]
        return np.mean(vals) if vals else float('nan')
    allm = lambda k: np.mean([float(r[k]) for r in m if r.get(k) not in (None, "")]) if k in m[0] else float('nan')
    frac_real_ge_fake = np.mean([float(r["disc/d_real"]) >= float(r["disc/d_fake"]) for r in m]) if "disc/d_real" in m[0] else float('nan')
    score = {int(r["step"]): float(r["eval/normalized_score"]) for r in e}
    rows.append((ds.replace('d4rlgen-', '').replace('-v0', ''), label, seed, score, avg("disc/d_real"), avg("disc/d_fake"), frac_real_ge_fake, avg("disc/auroc_heldout"), avg("disc/confidence_p50"),
                 avg("grad/actor_q_term"), avg("grad/actor_score_term"), avg("grad/actor_bc_term"), avg("losses/bc_loss_unweighted"),
                 avg("charts/steps_per_s")))
steps = sorted({step for r in rows for step in r[3]})  # the evaluation steps, e.g. 4k and 8k for tuning
print("| dataset | setting | seed | " + " | ".join(f"score {s // 1000}k" for s in steps) + " | D(real) | D(fake) | share of logs "
      "with D(real) >= D(fake) | held-out AUROC | confidence p50 | grad alpha Q | grad S_D | grad BC | BC loss | steps/s |")
print("|---" * (13 + len(steps)) + "|")
fmt = lambda v: "" if (isinstance(v, float) and np.isnan(v)) else f"{v:.3g}"
for r in rows:
    scores = [r[3].get(s, float('nan')) for s in steps]
    print("| " + " | ".join([r[0], r[1], r[2].replace("seed", "")] + [fmt(v) for v in scores + list(r[4:])]) + " |")
