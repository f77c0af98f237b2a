"""OGBench's manipulation datasets, read as transitions (the [ogbench] extra).

OGBench's play data cannot be downloaded here; `dmgdp ogbench-data` regenerates it with the oracles
that ship in the ogbench wheel (dmgdp_tools/ogbench_generate.py) into OGBench's own npz layout, in a
cache outside the repository. Training names a singletask variant, `ogbench:<name>` with <name> as
OGBench spells it (`ogbench:cube-single-play-singletask-task1-v0`): one play file serves the five
tasks of its environment, and OGBench's `make_env_and_datasets` labels the rewards and the successes
for the task on loading, so they are OGBench's own (a Minari copy per task would store the same steps
five times and re-implement that labelling).

Episode boundaries come from the file; a step where OGBench's mask is 0 (the task solved) is a
termination for bootstrapping, and the episode's last step is a time-limit truncation.
"""

from __future__ import annotations

import json
import os
import re
from pathlib import Path

import numpy as np

from .transitions import DatasetError, DatasetInfo, Episode, Transitions, file_sha256, transitions_from_episodes

PREFIX = "ogbench:"
CACHE_ENV = "DMGDP_OGBENCH_DIR"
DEFAULT_CACHE = "~/.cache/dmgdp/ogbench"


def cache_dir() -> Path:
    return Path(os.path.expanduser(os.environ.get(CACHE_ENV, DEFAULT_CACHE)))


def is_ogbench_dataset(name: str) -> bool:
    return name.startswith(PREFIX)


SINGLETASK = re.compile(r"(?P<env>[a-z0-9-]+?)-(?P<kind>play|noisy)-singletask(?:-task(?P<task>\d+))?-(?P<v>v\d+)")


def _parse(name: str) -> re.Match:
    bare = name[len(PREFIX):] if is_ogbench_dataset(name) else name
    match = SINGLETASK.fullmatch(bare)
    if match is None:
        raise DatasetError(f"dataset {name!r}: expected an OGBench singletask name such as "
                           f"{PREFIX}cube-single-play-singletask-task1-v0")
    return match


def split_name(name: str) -> tuple[str, str]:
    """`ogbench:cube-single-play-singletask-task1-v0` -> (play data `cube-single-play-v0`,
    environment `cube-single-singletask-task1-v0`), as OGBench's make_env_and_datasets splits it."""
    match = _parse(name)
    env, kind, task, version = match["env"], match["kind"], match["task"], match["v"]
    return f"{env}-{kind}-{version}", f"{env}-singletask{f'-task{task}' if task else ''}-{version}"


def task_of(name: str) -> tuple[str, int] | None:
    """`ogbench:cube-single-play-singletask-task2-v0` -> (`cube-single-play-v0`, 2): the play data
    and the task number, the unit OGBench's tables average over; None for any other dataset name
    (or a singletask name without its task number, OGBench's default task)."""
    match = SINGLETASK.fullmatch(name[len(PREFIX):]) if is_ogbench_dataset(name) else None
    if match is None or not match["task"]:
        return None
    return f"{match['env']}-{match['kind']}-{match['v']}", int(match["task"])


def data_path(play_name: str, root: Path | None = None) -> Path:
    return (root or cache_dir()) / f"{play_name}.npz"


def record_path(npz: Path) -> Path:
    """The JSON beside each generated file: how it was made and its sha256."""
    return npz.with_suffix(".json")


def verified(npz: Path) -> dict:
    """The file's generation record, after checking the file against the sha256 the record holds."""
    record_file = record_path(npz)
    if not npz.exists() or not record_file.exists():
        raise DatasetError(f"OGBench data {npz} not found (with its record {record_file.name}): make it with "
                           f"`dmgdp ogbench-data {npz.stem}` (cache: {CACHE_ENV}, default {DEFAULT_CACHE})")
    record = json.loads(record_file.read_text())
    digest = file_sha256(npz)
    if digest != record.get("sha256"):
        raise DatasetError(f"OGBench data {npz}: sha256 {digest} differs from its record's "
                           f"{record.get('sha256')}: the file changed after it was made; make it again")
    return record


def locate(name: str, root: Path | None = None) -> Path:
    """The verified play file a singletask dataset name reads, or a DatasetError saying how to make it."""
    npz = data_path(split_name(name)[0], root)
    verified(npz)
    return npz


def load_ogbench(name: str, root: Path | None = None) -> tuple[Transitions, DatasetInfo]:
    try:
        import ogbench
    except ImportError:
        raise DatasetError(f"dataset {name!r} is an OGBench task: install the [ogbench] extra") from None
    from dmgdp_runtime.envs import make_env

    play_name, env_id = split_name(name)
    npz = data_path(play_name, root)
    record = verified(npz)
    env = make_env(env_id)
    try:
        train, _ = ogbench.make_env_and_datasets(name[len(PREFIX):], dataset_path=str(npz), cur_env=env,
                                                      dataset_only=True)
    except (KeyError, OSError, ValueError) as exc:
        raise DatasetError(f"dataset {name!r}: {npz} is malformed: {exc}") from None
    low, high = np.asarray(env.action_space.low, np.float64), np.asarray(env.action_space.high, np.float64)
    env.close()
    episodes = list(_episodes(train))
    transitions = transitions_from_episodes(episodes, low, high)
    info = DatasetInfo(
        dataset_id=name, env_id=env_id, max_episode_steps=None,  # the task's own limit, not the data's
        obs_dim=transitions.observations.shape[1], act_dim=transitions.actions.shape[1],
        action_low=low.tolist(), action_high=high.tolist(), ref_min_score=None, ref_max_score=None,
        episodes=len(episodes), transitions=len(transitions), sha256=record["sha256"])
    return transitions, info


def _episodes(d: dict):
    """OGBench's flat arrays (terminals: 1 at each episode's last transition) as episodes."""
    ends = np.flatnonzero(d["terminals"] > 0)
    start = 0
    for end in ends:
        sl = slice(start, end + 1)
        solved = d["masks"][sl] == 0
        truncated = np.zeros(end + 1 - start, bool)
        truncated[-1] = not solved[-1]
        yield Episode(np.concatenate([d["observations"][sl], d["next_observations"][end:end + 1]]),
                      d["actions"][sl], d["rewards"][sl], solved, truncated)
        start = end + 1
