"""The Figure 1 task: a 2-D action, sparse-reward offline problem.

The behaviour data hold many low-reward actions along a triangle's edges and a few high-reward
actions in a small central disk. A good offline policy samples the central disk and stays on the
data's support; a policy that only clones the data samples the triangle; a policy that follows a
critic off the data lands in between. The state is constant (a contextual bandit written as
10-step episodes, so the stacked discriminator has neighbour pairs) and discount is 0, so Q = r.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from .config import TrainConfig
from .transitions import DatasetInfo, Episode, transitions_from_episodes
from .plots import pyplot
from .train import Trainer

TRIANGLE = np.array([[0.0, 0.9], [-0.85, -0.6], [0.85, -0.6]])
CENTER = TRIANGLE.mean(axis=0)  # (0, -0.1)
CENTER_RADIUS = 0.12  # the high-reward region
EDGE_WIDTH = 0.05  # half-width of the low-reward band along each edge
HIGH_REWARD, LOW_REWARD = 1.0, 0.3
SUPPORT_RADIUS = 0.05  # an action farther than this from every data action is off the support

TOY_ALGOS = ("dmgdp", "dql", "td3bc-gan")
TOY_TITLES = {"dmgdp": "DMGDP", "dql": "DQL", "td3bc-gan": "TD3-BC-GAN"}


def _edge_distance(a: np.ndarray) -> np.ndarray:
    """Distance of each action [M, 2] to the nearest triangle edge."""
    dists = []
    for p, q in zip(TRIANGLE, np.roll(TRIANGLE, -1, axis=0)):
        t = np.clip(((a - p) @ (q - p)) / np.dot(q - p, q - p), 0.0, 1.0)
        dists.append(np.linalg.norm(a - (p + t[:, None] * (q - p)), axis=1))
    return np.min(dists, axis=0)


def reward(a: np.ndarray) -> np.ndarray:
    """Ground-truth reward: 1 in the central disk, 0.3 on the triangle's band, 0 elsewhere."""
    in_center = np.linalg.norm(a - CENTER, axis=1) <= CENTER_RADIUS
    on_edge = _edge_distance(a) <= EDGE_WIDTH
    return np.where(in_center, HIGH_REWARD, np.where(on_edge, LOW_REWARD, 0.0))


def behaviour_actions(n_edge: int, n_center: int, rng: np.random.Generator) -> np.ndarray:
    """n_edge actions spread along the triangle's edges, n_center in the central disk."""
    edge = rng.integers(0, 3, n_edge)
    t = rng.uniform(0, 1, n_edge)[:, None]
    p, q = TRIANGLE[edge], TRIANGLE[(edge + 1) % 3]
    normal = np.stack([-(q - p)[:, 1], (q - p)[:, 0]], axis=1)
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    on_edge = p + t * (q - p) + rng.uniform(-EDGE_WIDTH, EDGE_WIDTH, (n_edge, 1)) * 0.9 * normal
    radius = CENTER_RADIUS * 0.95 * np.sqrt(rng.uniform(0, 1, n_center))
    angle = rng.uniform(0, 2 * np.pi, n_center)
    center = CENTER + np.stack([radius * np.cos(angle), radius * np.sin(angle)], axis=1)
    actions = np.concatenate([on_edge, center])
    return actions[rng.permutation(len(actions))].clip(-1, 1)


def toy_dataset(n_edge: int = 9000, n_center: int = 1000, episode_len: int = 10, seed: int = 0):
    rng = np.random.default_rng(seed)
    actions = behaviour_actions(n_edge, n_center, rng).astype(np.float32)
    rewards = reward(actions).astype(np.float32)
    episodes = []
    for start in range(0, len(actions), episode_len):
        acts = actions[start:start + episode_len]
        steps = len(acts)
        episodes.append(Episode(np.zeros((steps + 1, 1), np.float32), acts, rewards[start:start + episode_len],
                                np.zeros(steps, bool), np.eye(1, steps, steps - 1, dtype=bool)[0]))
    low, high = -np.ones(2), np.ones(2)
    transitions = transitions_from_episodes(episodes, low, high)
    info = DatasetInfo(dataset_id="toy/figure1", env_id=None, max_episode_steps=None, obs_dim=1, act_dim=2, action_low=low.tolist(),
                       action_high=high.tolist(), ref_min_score=None, ref_max_score=None, episodes=len(episodes),
                       transitions=len(transitions),
                       sha256=hashlib.sha256(actions.tobytes() + rewards.tobytes()).hexdigest())
    return transitions, info


def toy_config(algo: str, steps: int, seed: int) -> TrainConfig:
    """Smaller networks than the locomotion defaults so that the three runs take minutes on a CPU."""
    return TrainConfig(dataset="toy/figure1", algo=algo, seed=seed, steps=steps, hidden_dim=128,
                       disc_hidden=(128, 128), discount=0.0, disc_lr=1e-4, eval_every=0,
                       log_every=max(steps // 20, 1), checkpoint_every=steps, ema_start=200)


@dataclass
class ToyFigures:
    high_reward_fraction: float  # sampled actions in the central disk
    mean_reward: float  # ground-truth reward of the sampled actions
    off_support_fraction: float  # sampled actions farther than SUPPORT_RADIUS from every data action
    center_coverage: float  # high-reward data actions with a sample within SUPPORT_RADIUS: does the
    # policy represent the high-reward part of the distribution, or collapse onto one point of it?


def measure(samples: np.ndarray, data_actions: np.ndarray) -> ToyFigures:
    dist = np.sqrt(((samples[:, None, :] - data_actions[None, :, :]) ** 2).sum(-1))  # [samples, data]
    high = np.linalg.norm(data_actions - CENTER, axis=1) <= CENTER_RADIUS
    return ToyFigures(
        high_reward_fraction=float((np.linalg.norm(samples - CENTER, axis=1) <= CENTER_RADIUS).mean()),
        mean_reward=float(reward(samples).mean()),
        off_support_fraction=float((dist.min(axis=1) > SUPPORT_RADIUS).mean()),
        center_coverage=float((dist[:, high].min(axis=0) <= SUPPORT_RADIUS).mean()),
    )


def run_toy(out_dir: str | Path, steps: int = 3000, seed: int = 0, samples: int = 2000,
            algos: tuple[str, ...] = TOY_ALGOS, progress: bool = True) -> dict:
    """Train each algorithm on the same toy data; write figure1.png and figure1.json."""
    out_dir = Path(out_dir)
    transitions, info = toy_dataset(seed=seed)
    data_actions = transitions.actions
    results: dict[str, dict] = {"behaviour": vars(measure(data_actions[:samples], data_actions))}
    sampled: dict[str, np.ndarray] = {}
    for algo in algos:
        run_dir = out_dir / algo
        for old in run_dir.glob("*"):
            if old.is_file():
                old.unlink()
        trainer = Trainer(toy_config(algo, steps, seed), run_dir, data=(transitions, info), progress=progress)
        trainer.run()
        with torch.no_grad():
            torch.manual_seed(seed)
            obs = torch.zeros(samples, 1)
            sampled[algo] = trainer.agent.actor.sample(obs).numpy()  # raw policy samples, as in Figure 1
        results[algo] = vars(measure(sampled[algo], data_actions))
    summary = {"task": "figure1", "steps": steps, "seed": seed, "samples": samples,
               "center": CENTER.tolist(), "center_radius": CENTER_RADIUS, "figures": results}
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "figure1.json").write_text(json.dumps(summary, indent=2))
    plot_figure1(out_dir / "figure1.png", data_actions, transitions.rewards, sampled, results)
    return summary


def plot_figure1(path: Path, data_actions: np.ndarray, rewards: np.ndarray, sampled: dict[str, np.ndarray],
                 results: dict[str, dict]) -> None:
    plt = pyplot()

    panels = [("Ground truth (behaviour data)", data_actions, rewards)] + [
        (TOY_TITLES.get(k, k), v, reward(v)) for k, v in sampled.items()]
    fig, axes = plt.subplots(1, len(panels), figsize=(3.4 * len(panels), 3.6))
    for ax, (title, acts, r), key in zip(axes, panels, ["behaviour", *sampled]):
        ax.scatter(acts[:, 0], acts[:, 1], c=r, cmap="viridis", vmin=0, vmax=1, s=2, alpha=0.5)
        ax.add_patch(plt.Circle(CENTER, CENTER_RADIUS, fill=False, color="red", lw=1))
        ax.plot(*np.vstack([TRIANGLE, TRIANGLE[:1]]).T, color="grey", lw=0.5)
        f = results[key]
        ax.set_title(f"{title}\nhigh-reward {f['high_reward_fraction']:.0%}, off-support "
                     f"{f['off_support_fraction']:.0%}\ncentre coverage {f['center_coverage']:.0%}", fontsize=9)
        ax.set_xlim(-1, 1)
        ax.set_ylim(-1, 1)
        ax.set_aspect("equal")
        ax.set_xlabel("a[0]")
    axes[0].set_ylabel("a[1]")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
