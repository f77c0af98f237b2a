"""Record a Minari dataset from a policy in a Gymnasium environment (random actions by default)."""

from __future__ import annotations

import os
import shutil
import tempfile
from contextlib import contextmanager
from pathlib import Path
from typing import Callable

import numpy as np

from dmgdp_runtime.runtime import PolicyRuntime

from dmgdp_runtime.goals import WaypointController, is_goal_env, register_envs
from dmgdp_runtime.rollout import OnnxPolicy
from dmgdp_runtime.scores import normalized_score, reference_scores


@contextmanager
def _datasets_root(root: str | os.PathLike | None):
    """Minari resolves dataset paths from MINARI_DATASETS_PATH at call time."""
    if root is None:
        yield
        return
    old = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(Path(root).resolve())  # Minari joins a relative one twice
    try:
        yield
    finally:
        if old is None:
            os.environ.pop("MINARI_DATASETS_PATH")
        else:
            os.environ["MINARI_DATASETS_PATH"] = old


@contextmanager
def written_whole(dataset_id: str, root: str | os.PathLike | None):
    """Minari writes a dataset in place, file by file, so a failure halfway left a folder that the next
    run took for an existing dataset. Here it writes into a hidden staging root inside the datasets
    folder (Minari lists no hidden folders), and the finished dataset moves into place in one rename."""
    final_root = Path(root or os.environ.get("MINARI_DATASETS_PATH") or Path.home() / ".minari" / "datasets").resolve()
    final_root.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=".staging-", dir=final_root))
    (staging / dataset_id).parent.mkdir(parents=True, exist_ok=True)  # combine_datasets makes only the last
    try:
        with _datasets_root(staging):
            yield
        target = final_root / dataset_id
        target.parent.mkdir(parents=True, exist_ok=True)
        for namespace in Path(dataset_id).parents:  # Minari's namespace metadata, where it is new
            made, kept = staging / namespace / "namespace_metadata.json", final_root / namespace / "namespace_metadata.json"
            if str(namespace) != "." and made.exists() and not kept.exists():
                shutil.copyfile(made, kept)
        os.rename(staging / dataset_id, target)
    finally:
        shutil.rmtree(staging, ignore_errors=True)


def record_dataset(env_id: str, dataset_id: str, steps: int, policy: Callable[[np.ndarray], np.ndarray] | None = None,
                   seed: int = 0, root: str | os.PathLike | None = None, max_episode_steps: int | None = None,
                   description: str = "recorded by dmgdp", algorithm_name: str | None = None,
                   env_kwargs: dict | None = None, ref: tuple[float, float] | None = None):
    """Whole episodes until at least `steps` transitions; terminations and truncations kept apart.
    Reference scores (D4RL random / expert, or `ref`) go into the metadata when the env has them.
    `env_kwargs` shape the recording env only (e.g. a maze's goals re-sampled when reached); the
    dataset's evaluation env is the plain `env_id`. Dict observations are kept as dicts."""
    import gymnasium as gym  # the [sim] extra, imported by the commands that simulate, not with the CLI
    import minari
    from minari.data_collector import EpisodeBuffer

    register_envs()
    env = gym.make(env_id, max_episode_steps=max_episode_steps, **(env_kwargs or {}))
    eval_env = gym.make(env_id, max_episode_steps=max_episode_steps) if env_kwargs else env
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
        stacked = ({k: np.asarray([o[k] for o in observations]) for k in observations[0]}
                   if isinstance(observations[0], dict) else np.asarray(observations))
        buffers.append(EpisodeBuffer(id=len(buffers), observations=stacked, actions=np.asarray(actions),
                                     rewards=np.asarray(rewards), terminations=np.asarray(terms),
                                     truncations=np.asarray(truncs)))
        total += len(actions)
    ref = ref or reference_scores(env_id)
    try:
        with written_whole(dataset_id, root):
            minari.create_dataset_from_buffers(
                dataset_id, buffers, env=env, eval_env=eval_env,
                algorithm_name=algorithm_name or ("random" if policy is None else "policy"),
                ref_min_score=ref[0] if ref else None, ref_max_score=ref[1] if ref else None,
                description=description, author="dmgdp", author_email="dmgdp@localhost",
                code_permalink="https://localhost/dmgdp")
    finally:
        env.close()
        eval_env.close()
    with _datasets_root(root):
        return minari.load_dataset(dataset_id)


def controller_reference_scores(env_id: str, episodes: int = 20, seed: int = 10_000) -> tuple[float, float]:
    """A maze's (random, expert) mean returns per episode, the D4RL way: random actions, and the
    waypoint controller without noise, in the plain evaluation env."""
    import gymnasium as gym

    register_envs()
    env = gym.make(env_id)
    env.action_space.seed(seed)
    expert = WaypointController(env, noise_std=0.0)
    scores = []
    for policy in (lambda _obs: env.action_space.sample(), expert):
        total = 0.0
        for k in range(episodes):
            obs, _ = env.reset(seed=seed + k)
            done = False
            while not done:
                obs, reward, terminated, truncated, _ = env.step(policy(obs))
                total += float(reward)
                done = terminated or truncated
        scores.append(total / episodes)
    env.close()
    return scores[0], scores[1]


CONTROLLERS = ("model", "waypoint")  # model: --model, or random actions without one


def collect(env_id: str, dataset_id: str, steps: int, model: str | None = None, seed: int = 0,
            root: str | os.PathLike | None = None, max_episode_steps: int | None = None,
            controller: str = "model", noise_std: float = 0.5) -> dict:
    """`dmgdp collect`: random actions, an exported model through the torch-free runtime, or (mazes)
    the waypoint controller with action noise, its goals re-sampled when reached as in D4RL."""
    import gymnasium as gym  # the [sim] extra
    import minari

    register_envs()
    policy, name, env_kwargs, ref = None, "random actions", None, None
    if controller not in CONTROLLERS:
        raise ValueError(f"--controller must be one of {list(CONTROLLERS)}, got {controller!r}")
    if controller == "waypoint":
        if not env_id.startswith("PointMaze"):
            raise ValueError(f"the waypoint controller drives a PointMaze point mass, not {env_id}")
        env_kwargs = {"continuing_task": True, "reset_target": True}
        env = gym.make(env_id, **env_kwargs)  # only for its maze: record_dataset makes the env it records in
        policy = WaypointController(env, noise_std=noise_std, seed=seed)
        env.close()
        name = f"waypoint controller, action noise {noise_std:g}"
        ref = controller_reference_scores(env_id)
    elif model is not None:
        env = gym.make(env_id)
        act_dim = int(np.prod(env.action_space.shape))
        obs_dim = None if is_goal_env(env_id) else int(np.prod(env.observation_space.shape))
        env.close()
        runtime = PolicyRuntime(model, obs_dim=obs_dim, act_dim=act_dim, seed=seed)
        policy, name = OnnxPolicy(runtime), f"{runtime.provenance['algo']} model {os.path.basename(model)}"
    with _datasets_root(root):
        if dataset_id in minari.list_local_datasets():
            raise FileExistsError(f"dataset {dataset_id} already exists under {os.environ.get('MINARI_DATASETS_PATH')}")
    dataset = record_dataset(env_id, dataset_id, steps, policy, seed, root, max_episode_steps,
                             description=f"{env_id}, {name}, recorded by dmgdp collect", algorithm_name=name,
                             env_kwargs=env_kwargs, ref=ref)
    returns = [float(np.sum(ep.rewards)) for ep in dataset.iterate_episodes()]
    ref = ref or reference_scores(env_id)
    summary = {"dataset_id": dataset_id, "env_id": env_id, "policy": name, "episodes": len(returns),
               "transitions": int(dataset.total_steps), "return_mean": float(np.mean(returns)),
               "ref_scores": list(ref) if ref else None}
    if ref and not env_kwargs:  # a continuing maze stream's returns are not evaluation episodes' returns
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
    with written_whole(dataset_id, root):
        minari.combine_datasets(loaded, new_dataset_id=dataset_id)
    with _datasets_root(root):
        combined = minari.load_dataset(dataset_id)
    parts = [{"dataset_id": d.spec.dataset_id, "episodes": d.total_episodes, "transitions": int(d.total_steps),
              "return_mean": float(np.mean([np.sum(ep.rewards) for ep in d.iterate_episodes()]))} for d in loaded]
    return {"dataset_id": dataset_id, "episodes": combined.total_episodes, "transitions": int(combined.total_steps),
            "sources": parts}
