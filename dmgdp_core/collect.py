"""Record a Minari dataset from a policy in a Gymnasium environment (random actions by default)."""

from __future__ import annotations

import os
from contextlib import contextmanager
from typing import Callable

import numpy as np

from export.runtime import PolicyRuntime

from .rollout import OnnxPolicy
from .scores import normalized_score, reference_scores


@contextmanager
def _datasets_root(root: str | os.PathLike | None):
    """Minari resolves dataset paths from MINARI_DATASETS_PATH at call time."""
    if root is None:
        yield
        return
    old = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(root)
    try:
        yield
    finally:
        if old is None:
            os.environ.pop("MINARI_DATASETS_PATH")
        else:
            os.environ["MINARI_DATASETS_PATH"] = old


def record_dataset(env_id: str, dataset_id: str, steps: int, policy: Callable[[np.ndarray], np.ndarray] | None = None,
                   seed: int = 0, root: str | os.PathLike | None = None, max_episode_steps: int | None = None,
                   description: str = "recorded by dmgdp", algorithm_name: str | None = None):
    """Whole episodes until at least `steps` transitions; terminations and truncations kept apart.
    Reference scores (D4RL random / expert) go into the metadata when the env is a known task."""
    import gymnasium as gym  # the [sim] extra, imported by the commands that simulate, not with the CLI
    import minari
    from minari.data_collector import EpisodeBuffer

    env = gym.make(env_id, max_episode_steps=max_episode_steps)
    env.action_space.seed(seed)
    act = policy or (lambda _obs: env.action_space.sample())
    buffers, total = [], 0
    while total < steps:
        obs, _ = env.reset(seed=seed + len(buffers))
        observations, actions, rewards, terms, truncs = [obs], [], [], [], []
        done = False
        while not done:
            action = np.asarray(act(obs), dtype=np.float32)
            obs, reward, terminated, truncated, _ = env.step(action)
            observations.append(obs)
            actions.append(action)
            rewards.append(float(reward))
            terms.append(bool(terminated))
            truncs.append(bool(truncated))
            done = terminated or truncated
        buffers.append(EpisodeBuffer(id=len(buffers), observations=np.asarray(observations), actions=np.asarray(actions),
                                     rewards=np.asarray(rewards), terminations=np.asarray(terms),
                                     truncations=np.asarray(truncs)))
        total += len(actions)
    ref = reference_scores(env_id)
    with _datasets_root(root):
        dataset = minari.create_dataset_from_buffers(
            dataset_id, buffers, env=env, eval_env=env, algorithm_name=algorithm_name or ("random" if policy is None else "policy"),
            ref_min_score=ref[0] if ref else None, ref_max_score=ref[1] if ref else None,
            description=description, author="dmgdp", author_email="dmgdp@localhost",
            code_permalink="https://localhost/dmgdp")
    env.close()
    return dataset


def collect(env_id: str, dataset_id: str, steps: int, model: str | None = None, seed: int = 0,
            root: str | os.PathLike | None = None, max_episode_steps: int | None = None) -> dict:
    """`dmgdp collect`: random actions, or an exported model through the torch-free runtime."""
    import gymnasium as gym  # the [sim] extra
    import minari

    policy, name = None, "random actions"
    if model is not None:
        env = gym.make(env_id)
        obs_dim, act_dim = int(np.prod(env.observation_space.shape)), int(np.prod(env.action_space.shape))
        env.close()
        runtime = PolicyRuntime(model, obs_dim=obs_dim, act_dim=act_dim, seed=seed)
        policy, name = OnnxPolicy(runtime), f"{runtime.provenance['algo']} model {os.path.basename(model)}"
    with _datasets_root(root):
        if dataset_id in minari.list_local_datasets():
            raise FileExistsError(f"dataset {dataset_id} already exists under {os.environ.get('MINARI_DATASETS_PATH')}")
    dataset = record_dataset(env_id, dataset_id, steps, policy, seed, root, max_episode_steps,
                             description=f"{env_id}, {name}, recorded by dmgdp collect", algorithm_name=name)
    returns = [float(np.sum(ep.rewards)) for ep in dataset.iterate_episodes()]
    ref = reference_scores(env_id)
    summary = {"dataset_id": dataset_id, "env_id": env_id, "policy": name, "episodes": len(returns),
               "transitions": int(dataset.total_steps), "return_mean": float(np.mean(returns)),
               "ref_scores": list(ref) if ref else None}
    if ref:
        summary["normalized_score_mean"] = normalized_score(summary["return_mean"], ref)
    return summary


def combine(dataset_id: str, sources: list[str], root: str | os.PathLike | None = None) -> dict:
    """`dmgdp combine-datasets`: one Minari dataset holding every episode of `sources` (same environment),
    e.g. a mixture of a good and a poor policy's data. Returns each source's share and return."""
    import minari

    if len(sources) < 2:
        raise ValueError("combine-datasets needs at least two source datasets")
    with _datasets_root(root):
        if dataset_id in minari.list_local_datasets():
            raise FileExistsError(f"dataset {dataset_id} already exists under {os.environ.get('MINARI_DATASETS_PATH')}")
        loaded = [minari.load_dataset(source) for source in sources]
        envs = {d.spec.env_spec.id if d.spec.env_spec else None for d in loaded}
        if len(envs) != 1:
            raise ValueError(f"the sources come from different environments: {sorted(map(str, envs))}")
        combined = minari.combine_datasets(loaded, new_dataset_id=dataset_id)
    parts = [{"dataset_id": d.spec.dataset_id, "episodes": d.total_episodes, "transitions": int(d.total_steps),
              "return_mean": float(np.mean([np.sum(ep.rewards) for ep in d.iterate_episodes()]))} for d in loaded]
    return {"dataset_id": dataset_id, "episodes": combined.total_episodes, "transitions": int(combined.total_steps),
            "sources": parts}
