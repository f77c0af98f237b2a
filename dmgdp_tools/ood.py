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

Then the faults a robot meets (`FAULTS`), each injected FAULT_START_S into a closed-loop episode of its
own (same seed as the first clean one): sensor faults change what the policy observes, actuator faults
what the simulator applies. For each: the AUROC of the steps after the fault against the clean steps,
the time from the fault to the first step under the threshold (`first_alarm_s_<fault>`, None: never),
and the share of its steps flagged; beside them, alarms per minute of clean running. The same numbers
for the windowed score the model serves, a CUSUM of -log(score) with the drift and threshold its export
set on the data (`dmgdp.ood_cusum`; for a model without them, set on every other clean episode), as
`cusum_*`: where the per-step score misses a persistent fault, the sum may not.
"""

from __future__ import annotations

import json

import numpy as np

from dmgdp_runtime.runtime import PolicyRuntime
from dmgdp_runtime.windowed import cusum_constants, cusum_path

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
              max_episode_steps: int | None = None, with_faults: bool = True) -> dict:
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
        faults = fault_figures(runtime, env, [s for _, _, s in rolls], seed, data_std, rng) if with_faults else {}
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
    result.update(faults)
    return result


FAULT_START_S = 2.0  # into the episode: the policy has settled into its gait
FAULT_EPISODE_S = 10.0  # each faulted episode's length after the start (or until it ends)
# name: (what it changes, how). Dimensions: a position (0) and a velocity (the first one past the middle).
FAULTS = {
    "noise_0.1": ("obs", lambda o, t, k, std, ctx: o + 0.1 * std * ctx["rng"].standard_normal(o.shape, dtype=np.float32)),
    "noise_0.25": ("obs", lambda o, t, k, std, ctx: o + 0.25 * std * ctx["rng"].standard_normal(o.shape, dtype=np.float32)),
    "bias_1sd_position": ("obs", lambda o, t, k, std, ctx: _shift(o, 0, 1.0 * std[0])),
    "bias_2sd_position": ("obs", lambda o, t, k, std, ctx: _shift(o, 0, 2.0 * std[0])),
    "bias_1sd_velocity": ("obs", lambda o, t, k, std, ctx: _shift(o, ctx["vel"], 1.0 * std[ctx["vel"]])),
    "bias_2sd_velocity": ("obs", lambda o, t, k, std, ctx: _shift(o, ctx["vel"], 2.0 * std[ctx["vel"]])),
    "drift": ("obs", lambda o, t, k, std, ctx: _shift(o, ctx["vel"], 0.5 * std[ctx["vel"]] * t)),  # 0.5 sd per second
    "frozen": ("obs", lambda o, t, k, std, ctx: ctx.setdefault("frozen", o.copy())),
    "dropped_frames": ("obs", lambda o, t, k, std, ctx: ctx["last"] if k % 3 else o),  # 2 of every 3 frames repeat
    "actuator_half": ("act", lambda a, t, k, std, ctx: _scale(a, 0, 0.5)),
    "actuator_stuck": ("act", lambda a, t, k, std, ctx: ctx.setdefault("stuck", a.copy())),
}


def _shift(o: np.ndarray, dim: int, by: float) -> np.ndarray:
    o = o.copy()
    o[dim] += by
    return o


def _scale(a: np.ndarray, dim: int, by: float) -> np.ndarray:
    a = np.array(a, copy=True)
    a[dim] *= by
    return a


def _faulted_roll_out(env, runtime, fault: str, seed: int, std: np.ndarray, dt: float, rng) -> tuple[np.ndarray, int]:
    """One closed-loop episode with `fault` from FAULT_START_S on: the served OOD score of each step, and
    the index of the fault's first step."""
    where, change = FAULTS[fault]
    obs, _ = env.reset(seed=seed)
    runtime.reset()
    start, end = int(FAULT_START_S / dt), int((FAULT_START_S + FAULT_EPISODE_S) / dt)
    ctx = {"rng": rng, "vel": len(obs) // 2 + 1, "last": obs.astype(np.float32)}
    scores, done, k = [], False, 0
    while not done and k < end:
        seen = obs.astype(np.float32)
        if where == "obs" and k >= start:
            seen = np.asarray(change(seen, (k - start) * dt, k - start, std, ctx), np.float32)
        ctx["last"] = seen
        out = runtime.act(seen)
        action = out.action
        if where == "act" and k >= start:
            action = change(action, (k - start) * dt, k - start, std, ctx)
        scores.append(out.ood_score)
        obs, _, terminated, truncated, _ = env.step(action)
        done = terminated or truncated
        k += 1
    return np.asarray(scores), start


def fault_figures(runtime, env, episodes_scores: list[np.ndarray], seed: int, std: np.ndarray, rng) -> dict:
    """Per fault: AUROC against the clean steps, first alarm after the fault (s), share flagged; for the
    per-step threshold and for the CUSUM (drift: the clean -log score's 90 % point; threshold: above every
    clean value). Clean alarms per minute for both."""
    dt = float(env.unwrapped.dt)
    clean = np.concatenate([s[1:] for s in episodes_scores])
    threshold = runtime.ood_threshold
    if runtime.ood_cusum is not None:  # the windowed score the model serves, set at export on the data
        drift, h = runtime.ood_cusum
        held_out, source = episodes_scores, "served"
    else:  # a model exported without it: set on every other clean episode, counted on the others (on the
        # same one where there is only one: then its false-alarm figure is no measurement)
        calibration, held_out = episodes_scores[0::2], episodes_scores[1::2] or episodes_scores
        constants = cusum_constants(np.concatenate([s[1:] for s in calibration]), [s[1:] for s in calibration])
        drift, h = constants["drift"], constants["threshold"]
        source = "clean episodes"
    held_paths = [cusum_path(s[1:], drift) for s in held_out]
    held_cusum = np.concatenate(held_paths)
    minutes = len(clean) * dt / 60.0
    out = {"fault_start_s": FAULT_START_S, "cusum_drift": drift, "cusum_threshold": h, "cusum_source": source,
           "clean_minutes": minutes,
           "cusum_false_alarms_per_min": float(np.sum(held_cusum > h)) / (len(held_cusum) * dt / 60.0),
           "cusum_false_alarm_episodes": int(sum(bool((path > h).any()) for path in held_paths)),
           "cusum_held_out_episodes": len(held_out)}
    if threshold is not None:
        out["false_alarms_per_min"] = float(np.sum(clean < threshold)) / minutes
    for fault in FAULTS:
        scores, start = _faulted_roll_out(env, runtime, fault, seed, std, dt, rng)
        after = scores[start:]
        out[f"auroc_{fault}"] = auroc(clean, after) if len(after) else None
        if threshold is not None:
            alarms = np.flatnonzero(after < threshold)
            out[f"first_alarm_s_{fault}"] = float(alarms[0] * dt) if len(alarms) else None
            out[f"flagged_{fault}"] = float(np.mean(after < threshold)) if len(after) else None
        sums = cusum_path(scores[1:], drift)[max(start - 1, 0):]
        hits = np.flatnonzero(sums > h)
        out[f"cusum_first_alarm_s_{fault}"] = float(hits[0] * dt) if len(hits) else None
    return out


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
    if "fault_start_s" in r:
        fa = r.get("false_alarms_per_min")
        echo(f"faults from {r['fault_start_s']:g} s into an episode; clean running: "
             + (f"{fa:.2f} alarms/min at the threshold, " if fa is not None else "")
             + f"{r['cusum_false_alarms_per_min']:.2f} alarms/min of the CUSUM ({r['cusum_source']} constants; "
             f"{r['cusum_false_alarm_episodes']} of {r['cusum_held_out_episodes']} episodes alarmed, "
             f"{r['clean_minutes']:.1f} min)")
        echo(f"{'fault':<20} {'AUROC':>6} {'first alarm':>12} {'flagged':>8} {'CUSUM alarm':>12}")
        fmt = lambda v, unit="s": "never" if v is None else f"{v:.2f} {unit}"  # noqa: E731
        for fault in FAULTS:
            flagged = r.get(f"flagged_{fault}")
            a = r[f"auroc_{fault}"]
            echo(f"{fault:<20} {'n/a' if a is None else f'{a:.3f}':>6} {fmt(r.get(f'first_alarm_s_{fault}')):>12} "
                 f"{'' if flagged is None else f'{100 * flagged:.0f} %':>8} {fmt(r[f'cusum_first_alarm_s_{fault}']):>12}")
    echo(json.dumps(r))
