"""Minari datasets -> transitions (transitions.py), OGBench's by name (ogbench_data.py), and the
observation normaliser (torch-free; sampling on the device is `replay.py`)."""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dmgdp_runtime.goals import flatten, observation_parts, space_sizes

from .ogbench_data import is_ogbench_dataset, load_ogbench
from .transitions import DatasetError, DatasetInfo, Episode, Transitions, file_sha256, transitions_from_episodes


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
    """A Minari dataset by id (looked up in MINARI_DATASETS_PATH) or by its folder; `ogbench:<name>` an
    OGBench singletask dataset (ogbench_data.py)."""
    if is_ogbench_dataset(id_or_path):
        return load_ogbench(id_or_path)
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
        sha256=file_sha256(Path(spec.data_path) / "main_data.hdf5"),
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
