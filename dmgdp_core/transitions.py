"""Offline data as the learner reads it, whatever the source: transitions with the neighbour pair.

A transition t of an episode holds (s_t, a_t, r_t, s_{t+1}, a_{t+1}); (s_{t+1}, a_{t+1}) is the
neighbour the stacked discriminator sees (Prop. 3). At an episode's last step there is no a_{t+1}:
`has_next` is False there and the discriminator terms skip that sample. Terminations and
time-limit truncations are kept apart; only terminations stop bootstrapping. The sources are
data.py (Minari) and ogbench_data.py (OGBench's npz files).
"""

from __future__ import annotations

import hashlib
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Iterable, NamedTuple

import numpy as np

from dmgdp_runtime.runtime import action_scale


class DatasetError(ValueError):
    """A dataset that is missing, empty or malformed; the message says what was expected."""


@dataclass
class Transitions:
    observations: np.ndarray  # [N, S] float32
    actions: np.ndarray  # [N, A] float32, normalised to [-1, 1]
    rewards: np.ndarray  # [N]
    next_observations: np.ndarray  # [N, S]
    next_actions: np.ndarray  # [N, A]; a copy of `actions` where has_next is False
    terminals: np.ndarray  # [N] bool
    truncations: np.ndarray  # [N] bool
    has_next: np.ndarray  # [N] bool

    def __len__(self) -> int:
        return len(self.rewards)


@dataclass
class DatasetInfo:
    dataset_id: str
    env_id: str | None
    max_episode_steps: int | None  # the time limit the data was recorded with
    obs_dim: int
    act_dim: int
    action_low: list[float]
    action_high: list[float]
    ref_min_score: float | None
    ref_max_score: float | None
    episodes: int
    transitions: int
    sha256: str  # of the dataset's data file, so a checkpoint names exactly what it learnt from
    # goal-reaching data (dict observations): [[part, size], ...] in the flattened order (goals.py)
    observation_parts: list | None = None

    def to_dict(self) -> dict:
        return asdict(self)


class Episode(NamedTuple):
    observations: np.ndarray  # [T + 1, S]
    actions: np.ndarray  # [T, A]
    rewards: np.ndarray  # [T]
    terminations: np.ndarray  # [T]
    truncations: np.ndarray  # [T]


def transitions_from_episodes(episodes: Iterable[Episode], action_low: np.ndarray,
                              action_high: np.ndarray) -> Transitions:
    """Flatten episodes into transitions, with a_{t+1} of the same episode as the neighbour action."""
    parts: dict[str, list[np.ndarray]] = {k: [] for k in Transitions.__dataclass_fields__}
    center, half = action_scale(action_low, action_high)
    for n, ep in enumerate(episodes):
        _check_episode(n, ep)
        acts = ((np.asarray(ep.actions, np.float64) - center) / half).astype(np.float32)
        steps = len(acts)
        has_next = np.ones(steps, bool)
        has_next[-1] = False
        parts["observations"].append(ep.observations[:-1])
        parts["next_observations"].append(ep.observations[1:])
        parts["actions"].append(acts)
        parts["next_actions"].append(np.concatenate([acts[1:], acts[-1:]]))
        parts["rewards"].append(ep.rewards)
        parts["terminals"].append(np.asarray(ep.terminations, bool))
        parts["truncations"].append(np.asarray(ep.truncations, bool))
        parts["has_next"].append(has_next)
    if not parts["rewards"]:
        raise DatasetError("dataset has no episodes: expected at least one episode with one step or more")
    cat = {k: np.concatenate(v) for k, v in parts.items()}
    for k in ("observations", "next_observations", "actions", "next_actions", "rewards"):
        cat[k] = cat[k].astype(np.float32)
    return Transitions(**cat)


def _check_episode(n: int, ep: Episode) -> None:
    obs, acts = np.asarray(ep.observations), np.asarray(ep.actions)
    steps = len(acts)
    if obs.ndim != 2 or acts.ndim != 2:
        raise DatasetError(f"episode {n}: expected flat Box observations [T+1, S] and actions [T, A], "
                           f"got shapes {obs.shape} and {acts.shape}")
    if steps == 0:
        raise DatasetError(f"episode {n} has no steps: expected at least one")
    if len(obs) != steps + 1:
        raise DatasetError(f"episode {n}: expected {steps + 1} observations for {steps} actions, got {len(obs)}")
    for name in ("rewards", "terminations", "truncations"):
        if len(getattr(ep, name)) != steps:
            raise DatasetError(f"episode {n}: expected {steps} {name}, got {len(getattr(ep, name))}")
    for name, arr in (("observations", obs), ("actions", acts), ("rewards", np.asarray(ep.rewards))):
        if not np.isfinite(arr).all():
            raise DatasetError(f"episode {n}: {name} hold NaN or Inf values")


def file_sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()
