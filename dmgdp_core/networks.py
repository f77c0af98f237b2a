"""Network bodies: the denoiser, the twin critic, the discriminator, and the two ablation actors' parts."""

from __future__ import annotations

import math

import torch
from torch import nn


def mlp(in_dim: int, hidden: int, out_dim: int, layers: int = 3) -> nn.Sequential:
    """`layers` x (Linear hidden, Mish) -> Linear out: the Diffusion-QL body."""
    mods: list[nn.Module] = []
    width = in_dim
    for _ in range(layers):
        mods += [nn.Linear(width, hidden), nn.Mish()]
        width = hidden
    mods.append(nn.Linear(width, out_dim))
    return nn.Sequential(*mods)


class SinusoidalEmbedding(nn.Module):
    """Transformer-style embedding of the diffusion step i. i: [B] -> [B, dim]."""

    def __init__(self, dim: int = 16):
        super().__init__()
        half = dim // 2
        freqs = torch.exp(-math.log(10000.0) * torch.arange(half, dtype=torch.float32) / (half - 1))
        self.register_buffer("freqs", freqs, persistent=False)

    def forward(self, i: torch.Tensor) -> torch.Tensor:
        angles = i.float()[:, None] * self.freqs[None, :]
        return torch.cat([angles.sin(), angles.cos()], dim=-1)


class Denoiser(nn.Module):
    """eps_theta(a^i, s, i): time embedding 16 -> 32 -> Mish -> 16; [a^i, t_emb, s] -> 3 x 256 Mish -> A."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: int = 256, t_dim: int = 16):
        super().__init__()
        self.time_mlp = nn.Sequential(SinusoidalEmbedding(t_dim), nn.Linear(t_dim, 2 * t_dim), nn.Mish(),
                                      nn.Linear(2 * t_dim, t_dim))
        self.body = mlp(act_dim + t_dim + obs_dim, hidden, act_dim)

    def forward(self, a_i: torch.Tensor, i: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        """a_i: [B, A], i: [B] (step index 1..N), state: [B, S] -> predicted noise [B, A]."""
        return self.body(torch.cat([a_i, self.time_mlp(i), state], dim=-1))


class TwinCritic(nn.Module):
    """Q_1, Q_2 (s, a): two independent 3 x 256 Mish MLPs."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: int = 256):
        super().__init__()
        self.q1 = mlp(obs_dim + act_dim, hidden, 1)
        self.q2 = mlp(obs_dim + act_dim, hidden, 1)

    def forward(self, state: torch.Tensor, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """[B, S], [B, A] -> ([B], [B])."""
        x = torch.cat([state, action], dim=-1)
        return self.q1(x).squeeze(-1), self.q2(x).squeeze(-1)

    def q_min(self, state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return torch.minimum(*self(state, action))


class StackedDiscriminator(nn.Module):
    """D_neb(s, a, s', a') in (0, 1): the discriminator on a neighbouring pair (Prop. 3).

    D ends with a Sigmoid, as in the authors' public code, so that the confidence ratio (Eq. 14)
    and the score -log(c - D) (Eq. 15) are defined; the WGAN-GP loss (Eq. 18) is applied to
    this bounded output. LeakyReLU(0.01) hidden layers keep gradients alive for the generator.
    """

    def __init__(self, obs_dim: int, act_dim: int, hidden: tuple[int, int] = (400, 300)):
        super().__init__()
        self.act_dim = act_dim
        self.obs_dim = obs_dim
        self.net = nn.Sequential(
            nn.Linear(2 * (obs_dim + act_dim), hidden[0]), nn.LeakyReLU(0.01),
            nn.Linear(hidden[0], hidden[1]), nn.LeakyReLU(0.01),
            nn.Linear(hidden[1], 1), nn.Sigmoid(),
        )

    def forward(self, state: torch.Tensor, action: torch.Tensor, next_state: torch.Tensor,
                next_action: torch.Tensor) -> torch.Tensor:
        """[B, S], [B, A], [B, S], [B, A] -> D [B]."""
        return self.net(torch.cat([state, action, next_state, next_action], dim=-1)).squeeze(-1)
