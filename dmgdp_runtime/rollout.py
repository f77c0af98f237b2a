"""Roll-outs in Gymnasium and the D4RL-normalised score, for any policy: torch-free, so that a robot
install (no torch) evaluates exported models, and `evaluate` adds the torch policies on top."""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from .runtime import PolicyRuntime

from . import envs
from .goals import flatten, observation_parts, space_sizes
from .scores import normalized_score, sample_std


@dataclass
class EvalResult:
    returns: list[float]
    lengths: list[int]
    normalized: list[float] | None
    seconds: float = 0.0  # wall time of the rollouts
    successes: list[bool] | None = None  # goal-reaching tasks: the goal reached within the episode

    def summary(self) -> dict:
        out = {"return_mean": float(np.mean(self.returns)), "return_std": sample_std(self.returns),
               "returns": self.returns, "lengths": self.lengths,
               "steps_per_s": sum(self.lengths) / self.seconds if self.seconds > 0 else None}
        if self.normalized is not None:
            out["normalized_score_mean"] = float(np.mean(self.normalized))
            out["normalized_score_std"] = sample_std(self.normalized)
        if self.successes is not None:
            out["success_rate"] = float(np.mean(self.successes))
        return out


def run_episodes(policy, env_id: str, episodes: int, seed: int = 0,
                 ref: tuple[float, float] | None = None, max_episode_steps: int | None = None) -> EvalResult:
    """Roll out `episodes` episodes, seeds seed, seed + 1, ..., in a fresh Gymnasium env. A goal-reaching
    env's dict observation reaches the policy flattened (goals.py); an env that reports
    `info["success"]` (mazes, OGBench) has its success counted."""
    env = envs.make_env(env_id, max_episode_steps)
    parts = (observation_parts(env_id, space_sizes(env.observation_space))
             if hasattr(env.observation_space, "spaces") else None)
    returns, lengths, successes, reports_success = [], [], [], False
    start = time.perf_counter()
    try:
        for k in range(episodes):
            obs, _ = envs.reset(env, seed + k)
            if hasattr(policy, "reset"):  # a new episode: e.g. the runtime's OOD pair starts again
                policy.reset()
            total, steps, done, success = 0.0, 0, False, False
            while not done:
                obs, reward, terminated, truncated, info = env.step(policy(flatten(obs, parts) if parts else obs))
                total += float(reward)
                steps += 1
                reports_success = reports_success or "success" in info
                success = success or bool(info.get("success", False))
                done = terminated or truncated
            returns.append(total)
            lengths.append(steps)
            successes.append(success)
    finally:
        env.close()
    normalized = [normalized_score(r, ref) for r in returns] if ref else None
    return EvalResult(returns, lengths, normalized, time.perf_counter() - start, successes if reports_success else None)


class OnnxPolicy:
    """An exported model through the torch-free runtime: the very computation the ROS node serves."""

    def __init__(self, runtime):
        self.runtime = runtime

    def __call__(self, obs) -> np.ndarray:
        return self.runtime.act(self.runtime.flatten(obs)).action.astype(np.float64)

    def reset(self) -> None:
        self.runtime.reset()


def evaluate_model(path: str, episodes: int = 10, seed: int = 100, env_id: str | None = None,
                   max_episode_steps: int | None = None, expect_sha256: str | None = None) -> EvalResult:
    """Episodes seed, seed + 1, ... with the runtime's noise seeded by `seed`: what `dmgdp closed-loop
    --seed` does over topics, so both give the same returns."""
    runtime = PolicyRuntime(path, seed=seed, expect_sha256=expect_sha256)
    env_id = env_id or runtime.env_id
    if not env_id:
        raise ValueError(f"model {path} names no environment; pass --env")
    return run_episodes(OnnxPolicy(runtime), env_id, episodes, seed, runtime.ref_scores,
                        max_episode_steps or runtime.max_episode_steps)


def actuated_joint_names(env_id: str | None) -> list[str] | None:
    """The joint each action dimension of a MuJoCo env drives, in action order (None where the env
    cannot be made here or has no MuJoCo model): stamped into exported models for the node's check."""
    if not env_id:
        return None
    try:
        import mujoco

        env = envs.make_env(env_id)
    except Exception:  # not installed, not registered: the model simply carries no joint names
        return None
    try:
        model = getattr(env.unwrapped, "model", None)
        if not isinstance(model, mujoco.MjModel) or (model.actuator_trntype != mujoco.mjtTrn.mjTRN_JOINT).any():
            return None  # a tendon or site actuator drives no single joint
        joints = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, int(model.actuator_trnid[i, 0]))
                  for i in range(model.nu)]
        return joints if all(joints) else None
    finally:
        env.close()
