"""Offline data: Minari datasets -> transitions with the neighbour pair, and normalisation (torch-free;
sampling on the device is `replay.py`).

A transition t of an episode holds (s_t, a_t, r_t, s_{t+1}, a_{t+1}); (s_{t+1}, a_{t+1}) is the
neighbour the stacked discriminator sees (Prop. 3). At an episode's last step there is no a_{t+1}:
`has_next` is False there and the discriminator terms skip that sample. Terminations and
time-limit truncations are kept apart; only terminations stop bootstrapping.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Iterable, NamedTuple

import numpy as np

from dmgdp_runtime.runtime import action_scale

from dmgdp_runtime.goals import flatten, observation_parts, space_sizes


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


@dataclass
class Normalizer:
    """Observation statistics, applied once on the way in (and inside the exported graph)."""

    obs_mean: np.ndarray
    obs_std: np.ndarray

    @classmethod
    def fit(cls, observations: np.ndarray, min_std: float = 1e-3) -> "Normalizer":
        return cls(observations.mean(0).astype(np.float32),
                   np.maximum(observations.std(0), min_std).astype(np.float32))

    def normalize(self, obs: np.ndarray) -> np.ndarray:
        return ((obs - self.obs_mean) / self.obs_std).astype(np.float32)

    def to_dict(self) -> dict:
        return {"obs_mean": self.obs_mean.tolist(), "obs_std": self.obs_std.tolist()}

    @classmethod
    def from_dict(cls, d: dict) -> "Normalizer":
        return cls(np.asarray(d["obs_mean"], np.float32), np.asarray(d["obs_std"], np.float32))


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


def open_dataset(id_or_path: str):
    """The MinariDataset (metadata only, no episodes read), or a DatasetError naming what is missing."""
    import minari  # Minari (with h5py and Gymnasium) loads only when data is read
    from minari.dataset.minari_dataset import MinariDataset

    path = Path(id_or_path)
    try:
        if path.exists():
            data_dir = path / "data" if (path / "data").is_dir() else path
            dataset = MinariDataset(data_dir)
        else:
            dataset = minari.load_dataset(id_or_path)
    except FileNotFoundError as exc:
        root = os.environ.get("MINARI_DATASETS_PATH", "~/.minari/datasets")
        raise DatasetError(f"dataset {id_or_path!r} not found: expected a Minari dataset id under "
                           f"MINARI_DATASETS_PATH={root} or a folder holding data/main_data.hdf5 ({exc})") from None
    except Exception as exc:  # minari raises plain exceptions for corrupt metadata or storage
        raise DatasetError(f"dataset {id_or_path!r} could not be read as a Minari dataset: {exc}") from None
    return dataset


def load_dataset(id_or_path: str) -> tuple[Transitions, DatasetInfo]:
    """A Minari dataset by id (looked up in MINARI_DATASETS_PATH) or by its folder."""
    dataset = open_dataset(id_or_path)
    low, high = _action_bounds(id_or_path, dataset)
    if dataset.total_episodes == 0:
        raise DatasetError(f"dataset {id_or_path!r} has no episodes: expected at least one")
    spec = dataset.spec
    env_id = spec.env_spec.id if spec.env_spec is not None else None
    parts = None
    if hasattr(spec.observation_space, "spaces"):  # a Dict space: a goal-reaching task's observation
        try:
            parts = observation_parts(env_id or "", space_sizes(spec.observation_space))
        except ValueError as exc:
            raise DatasetError(f"dataset {id_or_path!r}: {exc}") from None
    try:
        episodes = [Episode(flatten(e.observations, parts) if parts else np.asarray(e.observations),
                            np.asarray(e.actions), np.asarray(e.rewards),
                            np.asarray(e.terminations), np.asarray(e.truncations))
                    for e in dataset.iterate_episodes()]
    except (KeyError, OSError, ValueError) as exc:
        raise DatasetError(f"dataset {id_or_path!r} is malformed: {exc}") from None
    try:
        transitions = transitions_from_episodes(episodes, low, high)
    except DatasetError as exc:
        raise DatasetError(f"dataset {id_or_path!r}: {exc}") from None
    meta = _metadata(dataset)
    info = DatasetInfo(
        dataset_id=spec.dataset_id, env_id=env_id,
        max_episode_steps=spec.env_spec.max_episode_steps if spec.env_spec is not None else None,
        obs_dim=transitions.observations.shape[1], act_dim=transitions.actions.shape[1],
        action_low=low.tolist(), action_high=high.tolist(),
        ref_min_score=meta.get("ref_min_score"), ref_max_score=meta.get("ref_max_score"),
        episodes=len(episodes), transitions=len(transitions),
        sha256=_file_sha256(Path(spec.data_path) / "main_data.hdf5"),
        observation_parts=[list(part) for part in parts] if parts else None,
    )
    return transitions, info


def _action_bounds(name: str, dataset) -> tuple[np.ndarray, np.ndarray]:
    space = dataset.spec.action_space
    low, high = getattr(space, "low", None), getattr(space, "high", None)
    if low is None or len(np.shape(low)) != 1:
        raise DatasetError(f"dataset {name!r}: expected a flat Box action space, got {space}")
    low, high = np.asarray(low, np.float64), np.asarray(high, np.float64)
    if not (np.isfinite(low).all() and np.isfinite(high).all() and (high > low).all()):
        raise DatasetError(f"dataset {name!r}: expected finite action bounds with high > low, got {low}..{high}")
    return low, high


def _metadata(dataset) -> dict:
    meta_file = Path(dataset.spec.data_path) / "metadata.json"
    return json.loads(meta_file.read_text()) if meta_file.exists() else {}


def _file_sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()
