"""Success rate against gradient steps of every trial of the sweep, finished (sweep/runs) or in flight
(in-flight), from their eval.csv:  .venv/bin/python reports/ogbench-cpu-small/curves.py
-> reports/ogbench-cpu-small/success_curves.png, and a Markdown table of each trial's last evaluation."""

import csv
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

HERE = Path(__file__).parent
trials = sorted([*HERE.glob("sweep/runs/*/eval.csv"), *HERE.glob("in-flight/*/eval.csv")])
fig, ax = plt.subplots(figsize=(7, 4))
print("| trial | steps evaluated | success at each evaluation (%) |\n| --- | --- | --- |")
for path in trials:
    rows = list(csv.DictReader(open(path)))
    steps = [int(r["step"]) for r in rows]
    success = [100 * float(r["eval/success_rate"]) for r in rows]
    name = path.parent.name.replace("ogbench:cube-single-play-singletask-", "")
    ax.plot(steps, success, marker="o", label=name)
    print(f"| {name} | {steps[-1]} | {', '.join(f'{s:.0f}' for s in success)} |")
ax.set_xlabel("gradient steps")
ax.set_ylabel("success (%), 20 episodes")
ax.set_title("OGBench cube-single singletask (regenerated play data)")
ax.legend(fontsize=7)
fig.tight_layout()
fig.savefig(HERE / "success_curves.png", dpi=120)
