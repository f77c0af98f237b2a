"""PNG plots of what people would rather look at than CSV files."""

from __future__ import annotations

import csv
from pathlib import Path


def _read_csv(path: Path) -> dict[str, list[float]]:
    if not path.exists():
        return {}
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    cols: dict[str, list[float]] = {}
    for key in rows[0] if rows else []:
        cols[key] = [float(r[key]) if r[key] not in ("", None) else float("nan") for r in rows]
    return cols


def pyplot():
    """matplotlib.pyplot on the headless Agg backend (training machines and CI have no display);
    matplotlib is imported on first use, not with this module."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_learning_curves(run_dir: str | Path) -> Path | None:
    """learning_curves.png: the losses of metrics.csv and the evaluation score of eval.csv."""
    plt = pyplot()

    run_dir = Path(run_dir)
    metrics, evals = _read_csv(run_dir / "metrics.csv"), _read_csv(run_dir / "eval.csv")
    if not metrics:
        return None
    panels = [k for k in ("losses/critic_loss", "losses/bc_loss", "losses/q_loss", "losses/disc_loss",
                          "disc/gap", "disc/auroc_heldout", "disc/confidence", "q/q_data") if k in metrics]
    eval_key = next((k for k in ("eval/normalized_score", "eval/return_mean") if k in evals), None)
    n = len(panels) + (1 if eval_key else 0)
    fig, axes = plt.subplots(1, n, figsize=(3.2 * n, 3.0), squeeze=False)
    for ax, key in zip(axes[0], panels):
        ax.plot(metrics["step"], metrics[key], lw=1)
        ax.set_title(key, fontsize=9)
        ax.set_xlabel("gradient step", fontsize=8)
    if eval_key:
        ax = axes[0][-1]
        ax.plot(evals["step"], evals[eval_key], marker="o", color="tab:green")
        ax.set_title(eval_key, fontsize=9)
        ax.set_xlabel("gradient step", fontsize=8)
    fig.tight_layout()
    out = run_dir / "learning_curves.png"
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out
