"""The replay buffer: the dataset's transitions as one tensor on the device, sampled in batches."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch

from .config import DISC_PAIRS
from .data import Normalizer


from .transitions import Transitions
class Batch(NamedTuple):
    obs: torch.Tensor  # [B, S] normalised
    act: torch.Tensor  # [B, A]
    reward: torch.Tensor  # [B]
    next_obs: torch.Tensor  # [B, S]
    next_act: torch.Tensor  # [B, A]
    not_done: torch.Tensor  # [B] 0.0 at terminations only
    mask: torch.Tensor  # [B] 1.0 where the stacked neighbour pair exists
    pair_obs: torch.Tensor  # [B, S] the second pair of D's input (TrainConfig.disc_pair): s' or s_n
    pair_act: torch.Tensor  # [B, A] a' or a_n
    served_act: torch.Tensor | None = None  # [B, A] the frozen teacher's served action (ReplayBuffer.served)


def episode_ids(has_next: np.ndarray) -> np.ndarray:
    """Each row's episode number: rows come episode after episode, each ending with has_next False."""
    return np.concatenate([[0], np.cumsum(~has_next[:-1])]).astype(np.int64)


# Neighbours are searched among this many candidate rows (a fixed draw): brute force over all 200k
# states of a D4RL dataset took about 10 min of one core here, over 20k it is a tenth of that.
NEIGHBOUR_POOL = 20_000


def neighbour_rows(states: np.ndarray, episode: np.ndarray, candidates: np.ndarray, chunk: int = 256,
                   pool_size: int = NEIGHBOUR_POOL) -> np.ndarray:
    """For each row, the candidate row (`candidates`: a bool mask; at most `pool_size` of them, drawn
    with a fixed seed) whose state is nearest in Euclidean distance among those of other episodes."""
    pool = np.flatnonzero(candidates)
    if len(pool) > pool_size:
        pool = np.sort(np.random.default_rng(0).choice(pool, size=pool_size, replace=False))
    if len(np.unique(episode[pool])) < 2:
        raise ValueError("neighbour pairs need the data's states from at least two episodes")
    x = torch.from_numpy(np.ascontiguousarray(states, np.float32))
    y, y_episode = x[pool], torch.from_numpy(episode[pool])
    y_sq = (y * y).sum(1)
    nearest = np.empty(len(x), np.int64)
    for start in range(0, len(x), chunk):
        q = x[start:start + chunk]
        dist = y_sq[None, :] - 2.0 * q @ y.T  # |q - y|^2 less |q|^2, which does not change the argmin
        dist.masked_fill_(y_episode[None, :] == torch.from_numpy(episode[start:start + chunk])[:, None], float("inf"))
        nearest[start:start + chunk] = pool[dist.argmin(1).numpy()]
    return nearest


class ReplayBuffer:
    """The whole dataset as one contiguous float tensor on the device; a batch is one gather."""

    def __init__(self, transitions: Transitions, normalizer: Normalizer, device: str | torch.device = "cpu",
                 reward_scale: float = 1.0, reward_shift: float = 0.0, holdout: int = 0, pair: str = "successor"):
        """`pair`: TrainConfig.disc_pair, the second pair of D's input: "successor" (s', a'), or
        "neighbour" (s_n, a_n), the nearest training state from another episode (every row has one)."""
        if pair not in DISC_PAIRS:
            raise ValueError(f"unknown pair {pair!r}; choose one of {DISC_PAIRS}")
        t = transitions
        # Held-out rows, the same for every run on a dataset (a fixed seed, not the run's): diagnostics
        # such as D's AUROC are measured on pairs that no network trained on.
        heldout = np.zeros(len(t), bool)
        heldout[np.random.default_rng(0).choice(len(t), size=holdout, replace=False)] = True
        obs = normalizer.normalize(t.observations)
        has_pair = t.has_next if pair == "successor" else np.ones(len(t), bool)  # the batch's mask
        columns = [
            obs, t.actions,
            ((t.rewards + reward_shift) * reward_scale)[:, None],
            normalizer.normalize(t.next_observations), t.next_actions,
            (~t.terminals).astype(np.float32)[:, None], has_pair.astype(np.float32)[:, None],
        ]
        if pair == "neighbour":  # two more columns; with the successor, the pair is (s', a') itself
            nearest = neighbour_rows(obs, episode_ids(t.has_next), ~heldout)
            columns += [obs[nearest], t.actions[nearest]]
        self._widths = [c.shape[1] for c in columns]
        data = np.concatenate(columns, axis=1).astype(np.float32)
        self.heldout = torch.from_numpy(data[heldout]).to(device)
        self.data = torch.from_numpy(data[~heldout]).to(device).contiguous()
        self.size = len(self.data)
        self.served: torch.Tensor | None = None  # [size, A], a batch's served_act (set_served)

    def training_states(self) -> torch.Tensor:
        """[size, S]: the normalised state of every training row, in row order."""
        return self.data[:, :self._widths[0]]

    def set_served(self, actions: torch.Tensor) -> None:
        """One action per training row (in the order of training_states) that batches carry as served_act."""
        if actions.shape != (self.size, self._widths[1]):
            raise ValueError(f"served actions of shape {list(actions.shape)} for {self.size} rows of "
                             f"{self._widths[1]} action dims")
        self.served = actions.to(self.data.device).contiguous()

    def sample(self, batch_size: int, generator: torch.Generator) -> Batch:
        idx = torch.randint(self.size, (batch_size,), device=self.data.device, generator=generator)
        batch = self._batch(self.data[idx])
        return batch if self.served is None else batch._replace(served_act=self.served[idx])

    def heldout_batch(self) -> Batch | None:
        return self._batch(self.heldout) if len(self.heldout) else None

    def _batch(self, rows: torch.Tensor) -> Batch:
        obs, act, rew, next_obs, next_act, not_done, mask, *pair = rows.split(self._widths, dim=1)
        pair_obs, pair_act = pair or (next_obs, next_act)
        return Batch(obs, act, rew.squeeze(1), next_obs, next_act, not_done.squeeze(1), mask.squeeze(1),
                     pair_obs, pair_act)
