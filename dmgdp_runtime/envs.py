"""Every environment the project rolls out, made by id in one place: Gymnasium's MuJoCo tasks, the
gymnasium-robotics mazes (goals.py) and OGBench's manipulation tasks (the [ogbench] extra). Torch-free:
the evaluator, the collector and the bridge all build their environments here.

OGBench's singletask environments report `info["success"]` and end the episode at success. Since
ogbench 1.2.0 they score success before the step by default; the published tables (FQL, ICML 2025)
were made with ogbench 1.1.0, which scored it after the step, so evaluation here asks for that.
"""

from __future__ import annotations

import importlib

import numpy as np

from .goals import register_envs as register_maze_envs

OGBENCH_SUCCESS_TIMING = "post"


def is_ogbench(env_id: str | None) -> bool:
    """OGBench's manipulation ids: cube-*, scene-*, puzzle-* (e.g. cube-single-singletask-task1-v0)."""
    return bool(env_id) and env_id.split("-", 1)[0] in ("cube", "scene", "puzzle")


def make_env(env_id: str, max_episode_steps: int | None = None, **kwargs):
    """gym.make with the ids of the mazes and of OGBench registered, and OGBench's success timing set."""
    import gymnasium as gym  # the [sim] extra: a runtime-only install imports this module without it

    register_maze_envs()
    if is_ogbench(env_id):
        try:
            importlib.import_module("ogbench.manipspace")  # registers OGBench's ids with gymnasium
        except ImportError:
            raise ValueError(f"environment {env_id!r} is an OGBench task: install the [ogbench] extra "
                             "(pip install 'dmgdp[ogbench]')") from None
        if "singletask" in env_id:
            kwargs.setdefault("success_timing", OGBENCH_SUCCESS_TIMING)
    return gym.make(env_id, max_episode_steps=max_episode_steps, **kwargs)


def reset(env, seed: int):
    """env.reset(seed=seed), with NumPy's global generator seeded too: OGBench's environments draw
    part of their initial state from it, so the same seed gives the same episode in any process."""
    if is_ogbench(getattr(env.spec, "id", None)):
        np.random.seed(seed)
    return env.reset(seed=seed)
