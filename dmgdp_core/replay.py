"""The replay buffer: the dataset's transitions as one tensor on the device, sampled in batches."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch

from .data import Normalizer, Transitions


class Batch(NamedTuple):
    obs: torch.Tensor  # [B, S] normalised
    act: torch.Tensor  # [B, A]
    reward: torch.Tensor  # [B]
    next_obs: torch.Tensor  # [B, S]
    next_act: torch.Tensor  # [B, A]
    not_done: torch.Tensor  # [B] 0.0 at terminations only
    mask: torch.Tensor  # [B] 1.0 where the stacked neighbour pair exists


class ReplayBuffer:
    """The whole dataset as one contiguous float tensor on the device; a batch is one gather."""

    def __init__(self, transitions: Transitions, normalizer: Normalizer, device: str | torch.device = "cpu",
                 reward_scale: float = 1.0, reward_shift: float = 0.0, holdout: int = 0):
        t = transitions
        columns = [
            normalizer.normalize(t.observations), t.actions,
            ((t.rewards + reward_shift) * reward_scale)[:, None],
            normalizer.normalize(t.next_observations), t.next_actions,
            (~t.terminals).astype(np.float32)[:, None], t.has_next.astype(np.float32)[:, None],
        ]
        self._widths = [c.shape[1] for c in columns]
        data = np.concatenate(columns, axis=1).astype(np.float32)
        # Held-out rows, the same for every run on a dataset (a fixed seed, not the run's): diagnostics
        # such as D's AUROC are measured on pairs that no network trained on.
        heldout = np.zeros(len(t), bool)
        heldout[np.random.default_rng(0).choice(len(t), size=holdout, replace=False)] = True
        self.heldout = torch.from_numpy(data[heldout]).to(device)
        self.data = torch.from_numpy(data[~heldout]).to(device).contiguous()
        self.size = len(self.data)

    def sample(self, batch_size: int, generator: torch.Generator) -> Batch:
        idx = torch.randint(self.size, (batch_size,), device=self.data.device, generator=generator)
        return self._batch(self.data[idx])

    def heldout_batch(self) -> Batch | None:
        return self._batch(self.heldout) if len(self.heldout) else None

    def _batch(self, rows: torch.Tensor) -> Batch:
        obs, act, rew, next_obs, next_act, not_done, mask = rows.split(self._widths, dim=1)
        return Batch(obs, act, rew.squeeze(1), next_obs, next_act, not_done.squeeze(1), mask.squeeze(1))
