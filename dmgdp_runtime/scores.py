"""Scores: the D4RL-normalised return, and the AUROC of a detector. Torch-free: the simulation
bridge imports this too."""

from __future__ import annotations

import numpy as np

# D4RL's published random / expert returns, used when a dataset's metadata has none.
D4RL_REF_SCORES: dict[str, tuple[float, float]] = {
    "halfcheetah": (-280.178953, 12135.0),
    "hopper": (-20.272305, 3234.3),
    "walker2d": (1.629008, 4592.3),
    "ant": (-325.6, 3879.7),
    "antmaze": (0.0, 1.0),
}


def reference_scores(env_id: str | None, ref_min: float | None = None,
                     ref_max: float | None = None) -> tuple[float, float] | None:
    """Minari metadata ref scores when present, else the D4RL table entry for the env, else None."""
    if ref_min is not None and ref_max is not None:
        return float(ref_min), float(ref_max)
    name = (env_id or "").lower().replace("_", "")
    for key in sorted(D4RL_REF_SCORES, key=len, reverse=True):  # 'antmaze' before 'ant'
        if key in name:
            return D4RL_REF_SCORES[key]
    return None


def normalized_score(episode_return: float, ref: tuple[float, float] | None) -> float | None:
    """100 * (R - random) / (expert - random)."""
    if ref is None:
        return None
    low, high = ref
    return 100.0 * (episode_return - low) / (high - low)


def auroc(positive: np.ndarray, negative: np.ndarray) -> float:
    """P(positive > negative), ties half, from ranks (Mann-Whitney U)."""
    scores = np.concatenate([positive, negative])
    order = scores.argsort(kind="mergesort")
    ranks = np.empty(len(scores))
    sorted_scores = scores[order]
    # average ranks over ties
    _, first, counts = np.unique(sorted_scores, return_index=True, return_counts=True)
    for start, count in zip(first, counts):
        ranks[order[start:start + count]] = start + (count + 1) / 2.0
    u = ranks[:len(positive)].sum() - len(positive) * (len(positive) + 1) / 2.0
    return float(u / (len(positive) * len(negative)))


def sample_std(values) -> float:
    """The sample standard deviation (ddof 1), what every reported +- is; 0.0 for fewer than two values."""
    values = np.asarray(values, dtype=np.float64)
    return float(values.std(ddof=1)) if values.size > 1 else 0.0


def window_percentiles(values, qs) -> list[float]:
    """np.percentile's default (linear) percentiles of a short window of floats, by one sort in plain
    Python: a node's diagnostics timer runs between two actions, and np.percentile of a 1000-long deque
    costs several times as much (its first call, 20 ms here, stalled a 1 kHz timer). NaN when empty."""
    ordered = sorted(values)
    if not ordered:
        return [float("nan")] * len(qs)
    out = []
    for q in qs:
        position = (len(ordered) - 1) * q / 100.0
        low = int(position)
        high = min(low + 1, len(ordered) - 1)
        out.append(ordered[low] + (ordered[high] - ordered[low]) * (position - low))
    return out
