"""`dmgdp bench ood --model M`: the served model's OOD score as a detector, over closed-loop steps.

In-distribution: the (previous observation, previous action, observation, action) pairs of the
model's own closed-loop episodes in its environment, scored by the runtime exactly as the node
scores them. Against three out-of-distribution cases:
  noise          the same observations (and previous observations) with Gaussian noise of 2 dataset
                 standard deviations per dimension;
  random_policy  the states of a random-action roll-out, with the random action that led there;
  shuffled       in-distribution observations paired with the previous step of another time step
                 (temporally inconsistent pairs).
AUROC of each (in-distribution scores higher), and the false-alarm rate of the model's own threshold
(`dmgdp.ood_threshold`) on the in-distribution steps.
"""

from __future__ import annotations

import json

import numpy as np

from dmgdp_runtime.runtime import PolicyRuntime

from dmgdp_runtime.scores import auroc


def _roll_out(env, runtime, policy_actions: bool, seed: int, rng: np.random.Generator):
    """One episode: observations, the actions taken, and (with the policy acting) its OOD scores."""
    obs, _ = env.reset(seed=seed)
    runtime.reset()
    observations, actions, scores = [], [], []
    done = False
    while not done:
        out = runtime.act(obs) if policy_actions else None
        action = out.action if out is not None else rng.uniform(env.action_space.low, env.action_space.high)
        observations.append(obs.astype(np.float32))
        actions.append(np.asarray(action, np.float32))
        if out is not None:
            scores.append(out.ood_score)
        obs, _, terminated, truncated, _ = env.step(action)
        done = terminated or truncated
    return np.array(observations), np.array(actions), np.array(scores)


def _pair_scores(runtime, observations, prev_observations, prev_actions) -> np.ndarray:
    """The OOD score of each observation with the given previous step (one call per step, as served)."""
    return np.array([runtime.act(o, prev_observation=po, prev_action=pa).ood_score
                     for o, po, pa in zip(observations, prev_observations, prev_actions)])


def bench_ood(model: str, episodes: int = 3, seed: int = 0, env_id: str | None = None,
              max_episode_steps: int | None = None) -> dict:
    import gymnasium as gym  # the [sim] extra

    from dmgdp_core.data import load_dataset  # the [sim] extra (minari): the training data's spread

    runtime = PolicyRuntime(model, seed=seed, out_of_bounds="allow")  # the score itself, bounds included
    env_id = env_id or runtime.env_id
    if not env_id:
        raise ValueError(f"model {model} names no environment; pass --env")
    transitions, _ = load_dataset(runtime.metadata["dmgdp.dataset_id"])
    data_std = transitions.observations.std(axis=0).astype(np.float32)
    rng = np.random.default_rng(seed)
    env = gym.make(env_id, max_episode_steps=max_episode_steps or runtime.max_episode_steps)
    try:
        rolls = [_roll_out(env, runtime, True, seed + k, rng) for k in range(episodes)]
        random_rolls = [_roll_out(env, runtime, False, 10_000 + seed + k, rng) for k in range(episodes)]
    finally:
        env.close()

    # step t > 0 of each episode: (obs_{t-1}, a_{t-1}, obs_t), as the node sees a stream
    in_scores = np.concatenate([s[1:] for _, _, s in rolls])
    obs = np.concatenate([o[1:] for o, _, _ in rolls])
    prev_obs = np.concatenate([o[:-1] for o, _, _ in rolls])
    prev_act = np.concatenate([a[:-1] for _, a, _ in rolls])

    noisy = _pair_scores(runtime, obs + 2 * data_std * rng.standard_normal(obs.shape, dtype=np.float32),
                         prev_obs + 2 * data_std * rng.standard_normal(obs.shape, dtype=np.float32), prev_act)
    random_scores = np.concatenate([_pair_scores(runtime, o[1:], o[:-1], a[:-1]) for o, a, _ in random_rolls])
    shuffle = rng.permutation(len(obs))
    shuffled = _pair_scores(runtime, obs, prev_obs[shuffle], prev_act[shuffle])

    threshold = runtime.ood_threshold
    result = {"model": str(model), "env_id": env_id, "episodes": episodes, "in_distribution_steps": len(in_scores),
              "ood_threshold": threshold,
              "in_distribution_score_p01_p50": [float(np.quantile(in_scores, 0.01)), float(np.median(in_scores))],
              "auroc_noise": auroc(in_scores, noisy),
              "auroc_random_policy": auroc(in_scores, random_scores),
              "auroc_shuffled": auroc(in_scores, shuffled),
              "false_alarm_rate": float(np.mean(in_scores < threshold)) if threshold is not None else None}
    if threshold is not None:
        result["detected"] = {name: float(np.mean(s < threshold))
                              for name, s in (("noise", noisy), ("random_policy", random_scores), ("shuffled", shuffled))}
    return result


def print_bench_ood(r: dict, echo=print) -> None:
    echo(f"{r['model']} on {r['env_id']}: {r['in_distribution_steps']} in-distribution closed-loop steps "
         f"({r['episodes']} episodes); their OOD score p01 {r['in_distribution_score_p01_p50'][0]:.3f}, "
         f"median {r['in_distribution_score_p01_p50'][1]:.3f}")
    echo(f"AUROC against noise (2 dataset std) {r['auroc_noise']:.3f}, random-action states "
         f"{r['auroc_random_policy']:.3f}, shuffled pairs {r['auroc_shuffled']:.3f}")
    if r["false_alarm_rate"] is not None:
        d = r["detected"]
        echo(f"threshold {r['ood_threshold']:.4g}: false alarms {100 * r['false_alarm_rate']:.1f} % of in-distribution "
             f"steps; flags {100 * d['noise']:.0f} % (noise), {100 * d['random_policy']:.0f} % (random-action states), "
             f"{100 * d['shuffled']:.0f} % (shuffled)")
    echo(json.dumps(r))
