"""Score against serving cost: the shipped one-step model at K = 1, its checkpoint at K = 10 and 50, and
the shipped chain at K = 50 (10 episodes each, seeds 100-109; p50 from one `bench inference` run).
    .venv/bin/python reports/onestep-serving/plot.py   ->  reports/onestep-serving/score-vs-cost.png"""

import json
import re
from pathlib import Path

import matplotlib
import numpy as np

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

HERE = Path(__file__).parent
MODELS = HERE.parent.parent / "models"
REF = (-280.18, 12135.0)  # HalfCheetah's D4RL reference returns


def score(path: Path) -> tuple[float, float]:
    returns = np.asarray(json.loads(path.read_text().strip().splitlines()[-1])["returns"])
    s = 100 * (returns - REF[0]) / (REF[1] - REF[0])
    return float(s.mean()), float(s.std(ddof=1))


def p50s() -> list[float]:
    text = (HERE / "k-variants.txt").read_text()
    return [float(v) for v in re.findall(r"onnxruntime p50 ([0-9.]+) us", text)]


rows = [("one-step, K = 1", MODELS / "halfcheetah-medium-dmgdp-onestep-run" / "eval-onnx.txt"),
        ("one-step, K = 10", HERE / "eval-onestep-k10.json"), ("one-step, K = 50", HERE / "eval-onestep-k50.json"),
        ("chain, K = 50", MODELS / "halfcheetah-medium-dmgdp-run" / "eval-onnx.txt")]
costs = p50s()
fig, ax = plt.subplots(figsize=(6, 4))
print("| form | p50 us | score (mean +- std, n = 10) |\n| --- | --- | --- |")
for (label, path), cost in zip(rows, costs):
    mean, std = score(path)
    print(f"| {label} | {cost:.0f} | {mean:.1f} +- {std:.1f} |")
    ax.errorbar(cost, mean, yerr=std, fmt="o", capsize=3, label=label)
ax.set_xscale("log")
ax.set_xlabel("inference p50 per action, one thread (us, log scale)")
ax.set_ylabel("D4RL normalised score")
ax.set_title("halfcheetah-medium, dmgdp, 100k steps, seed 0")
ax.legend(fontsize=8)
fig.tight_layout()
fig.savefig(HERE / "score-vs-cost.png", dpi=120)
