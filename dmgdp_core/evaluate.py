"""Evaluation of checkpoints (torch) in the dataset's Gymnasium environment; the roll-outs and
exported-model evaluation are torch-free, in `rollout`."""

from __future__ import annotations

import numpy as np
import torch

from dmgdp_runtime.runtime import draw_noise, env_units

from .checkpoint import CheckpointError, agent_from_checkpoint
from .config import SAMPLERS
from .data import Normalizer, load_dataset
from dmgdp_runtime.rollout import EvalResult, run_episodes
from dmgdp_runtime.scores import reference_scores


class TorchPolicy:
    """Maps raw environment observations to environment actions with an agent (normalisation in,
    action bounds out), drawing its noise as the runtime does (`draw_noise`): with the same seed it
    computes what the exported model serves, up to float differences."""

    def __init__(self, agent, normalizer: Normalizer, action_low, action_high, candidates: int,
                 seed: int | None = None, device: str = "cpu"):
        self.agent, self.normalizer, self.candidates, self.device = agent, normalizer, candidates, device
        self.action_low, self.action_high = action_low, action_high
        self.rng = np.random.default_rng(seed)

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        x = torch.as_tensor(self.normalizer.normalize(np.asarray(obs)[None]), device=self.device)
        noise = draw_noise(self.rng, 1, self.candidates, self.agent.served.noise_shape(1)[1:])
        a = self.agent.act(x, self.candidates, torch.as_tensor(noise, device=self.device))
        return env_units(a[0].cpu().numpy(), self.action_low, self.action_high)


def load_for_eval(path: str, sampler: str | None = None):
    """(agent, payload) in eval mode; `sampler` swaps the reverse step of a diffusion actor (same
    weights), to compare samplers on one trained denoiser."""
    agent, payload = agent_from_checkpoint(path)
    agent.eval()
    if sampler is not None:
        if sampler not in SAMPLERS or not hasattr(agent.actor, "schedule"):
            raise ValueError(f"--sampler {sampler!r}: needs a diffusion actor and one of {SAMPLERS}")
        agent.actor.schedule.sampler = sampler
    return agent, payload


def evaluate_checkpoint(path: str, episodes: int = 10, candidates: int | None = None, seed: int = 100,
                        env_id: str | None = None, max_episode_steps: int | None = None,
                        sampler: str | None = None) -> EvalResult:
    agent, payload = load_for_eval(path, sampler)
    info = payload["dataset"]
    env_id = env_id or info.get("env_id")
    if not env_id:
        raise CheckpointError(f"checkpoint {path} names no environment; pass --env")
    policy = TorchPolicy(agent, Normalizer.from_dict(payload["normalizer"]), info["action_low"],
                         info["action_high"], candidates or agent.config.candidates, seed)
    ref = reference_scores(env_id, info.get("ref_min_score"), info.get("ref_max_score"))
    return run_episodes(policy, env_id, episodes, seed, ref, max_episode_steps or info.get("max_episode_steps"))


@torch.no_grad()
def sample_fit(path: str, samples: int = 10_000, seed: int = 0, sampler: str | None = None) -> dict:
    """How far the actor's samples (K = 1) fall from the data's actions, on `samples` states of the
    training data: mean squared distance to the state's own data action, the per-dimension
    Wasserstein-1 distance between sampled and data action marginals, and the share of saturated
    components (|a| > 0.99) in each."""
    agent, payload = load_for_eval(path, sampler)
    transitions, _ = load_dataset(payload["config"]["dataset"])
    rng = np.random.default_rng(seed)
    idx = rng.choice(len(transitions), size=min(samples, len(transitions)), replace=False)
    data = transitions.actions[idx]  # already in the actor's [-1, 1] box (data.transitions_from_episodes)
    obs = torch.from_numpy(Normalizer.from_dict(payload["normalizer"]).normalize(transitions.observations[idx]))
    torch.manual_seed(seed)
    sampled = agent.actor.sample(obs).numpy()
    w1 = [float(np.mean(np.abs(np.sort(sampled[:, j]) - np.sort(data[:, j])))) for j in range(data.shape[1])]
    return {"sampler": sampler or getattr(getattr(agent.actor, "schedule", None), "sampler", None),
            "states": len(idx), "mse_to_data_action": float(np.mean((sampled - data) ** 2)),
            "wasserstein1_marginal_mean": float(np.mean(w1)),
            "saturated_fraction": float(np.mean(np.abs(sampled) > 0.99)),
            "data_saturated_fraction": float(np.mean(np.abs(data) > 0.99))}
