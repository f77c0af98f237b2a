"""Actors. All act in the normalised action box [-1, 1]^A and share one interface:

    sample(state, noise=None) -> action            a ~ pi_theta(. | s), differentiable in theta
    bc_loss(state, action)   -> per-sample loss    the MLE surrogate L_d of Eq. 8 (or its ablation)
    noise_shape(batch)       -> shape of the explicit noise `sample` consumes

`diffusion` is the paper's policy; `vae` (Table 2) and `mlp` (Figure 1) are its ablations.
"""

from __future__ import annotations

import torch
from torch import nn

from .config import TrainConfig
from .networks import Denoiser, mlp
from .schedule import VPSchedule


class DiffusionPolicy(nn.Module):
    """Conditional DDPM over actions with the VP schedule (Eq. 9, 10; loss Eq. 3)."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: int = 256, n_timesteps: int = 5,
                 beta_min: float = 0.1, beta_max: float = 10.0, sampler: str = TrainConfig.sampler):
        super().__init__()
        self.act_dim = act_dim
        self.schedule = VPSchedule(n_timesteps, beta_min, beta_max, sampler)
        self.denoiser = Denoiser(obs_dim, act_dim, hidden)

    @property
    def n_timesteps(self) -> int:
        return self.schedule.n_timesteps

    def noise_shape(self, batch: int) -> tuple[int, int, int]:
        # slot 0 is a^N, slot k (1..N) the z of reverse step i = N - k + 1 (the last one is unused: sigma_1 = 0)
        return (batch, self.n_timesteps + 1, self.act_dim)

    def sample(self, state: torch.Tensor, noise: torch.Tensor | None = None) -> torch.Tensor:
        """Reverse chain (Eq. 10, or its posterior form: `VPSchedule`). state: [B, S]; noise: [B, N + 1, A] or None -> action [B, A] in [-1, 1]."""
        if noise is None:
            noise = torch.randn(self.noise_shape(state.shape[0]), device=state.device)
        n = self.n_timesteps
        # The state's and each step's share of the first layer, computed once for the whole chain.
        state_term = self.denoiser.state_term(state)
        time_terms = self.denoiser.time_terms(torch.arange(1, n + 1, device=state.device))
        a = noise[:, 0]
        for k, i in enumerate(range(n, 0, -1), start=1):
            eps = self.denoiser.forward_terms(a, state_term + time_terms[i - 1])
            a = self.schedule.reverse_step(a, eps, i, noise[:, k])
        return a.clamp(-1.0, 1.0)

    def sample_ddim(self, state: torch.Tensor, a_n: torch.Tensor) -> torch.Tensor:
        """The deterministic chain from a^N = a_n (DDIM, eta = 0): the map a one-step student distils.
        state: [B, S]; a_n: [B, A] -> action [B, A] in [-1, 1]."""
        n = self.n_timesteps
        state_term = self.denoiser.state_term(state)
        time_terms = self.denoiser.time_terms(torch.arange(1, n + 1, device=state.device))
        a = a_n
        for i in range(n, 0, -1):
            a = self.schedule.ddim_step(a, self.denoiser.forward_terms(a, state_term + time_terms[i - 1]), i)
        return a.clamp(-1.0, 1.0)

    def bc_loss(self, state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Eq. 3 per sample: || eps - eps_theta(a^i, s, i) ||^2 (mean over action dims), i ~ U{1..N}. -> [B]"""
        return self.bc_loss_and_estimate(state, action)[0]

    def bc_loss_and_estimate(self, state: torch.Tensor, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Eq. 3's per-sample loss [B], and from the same denoiser pass EDP's one-step action estimate
        a^0 = (a^i - sqrt(1 - abar_i) eps_theta(a^i, s, i)) / sqrt(abar_i), clipped to the box [B, A]."""
        i = torch.randint(1, self.n_timesteps + 1, (state.shape[0],), device=state.device)
        eps = torch.randn_like(action)
        a_i = self.schedule.q_sample(action, i, eps)
        time_terms = self.denoiser.time_terms(torch.arange(1, self.n_timesteps + 1, device=state.device))
        cond = time_terms[i - 1] + self.denoiser.state_term(state)
        eps_pred = self.denoiser.forward_terms(a_i, cond)
        return (eps - eps_pred).pow(2).mean(dim=-1), self.schedule.predict_a0(a_i, eps_pred, i).clamp(-1.0, 1.0)


class VAEPolicy(nn.Module):
    """Gaussian policy learned by a conditional VAE (BCQ-style); the ELBO stands in for the MLE (Table 2)."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: int = 256):
        super().__init__()
        self.act_dim = act_dim
        self.latent_dim = 2 * act_dim
        self.encoder = mlp(obs_dim + act_dim, hidden, 2 * self.latent_dim, layers=2)
        self.decoder = mlp(obs_dim + self.latent_dim, hidden, act_dim, layers=2)

    def noise_shape(self, batch: int) -> tuple[int, int]:
        return (batch, self.latent_dim)

    def decode(self, state: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.decoder(torch.cat([state, z], dim=-1)))

    def sample(self, state: torch.Tensor, noise: torch.Tensor | None = None) -> torch.Tensor:
        """[B, S] -> [B, A]; the prior sample is clipped to [-0.5, 0.5] as in BCQ, to stay near the data."""
        if noise is None:
            noise = torch.randn(self.noise_shape(state.shape[0]), device=state.device)
        return self.decode(state, noise.clamp(-0.5, 0.5))

    def bc_loss(self, state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Negative ELBO per sample: reconstruction MSE + 0.5 KL(q(z|s,a) || N(0, I)). -> [B]"""
        mean, log_std = self.encoder(torch.cat([state, action], dim=-1)).chunk(2, dim=-1)
        log_std = log_std.clamp(-4.0, 15.0)
        z = mean + log_std.exp() * torch.randn_like(mean)
        recon = (self.decode(state, z) - action).pow(2).mean(dim=-1)
        kl = 0.5 * (mean.pow(2) + (2 * log_std).exp() - 2 * log_std - 1).mean(dim=-1)
        return recon + 0.5 * kl


class GeneratorPolicy(nn.Module):
    """MLP generator G(s, z), z ~ N(0, I): the 'TD3-BC-GAN' of Figure 1. Its BC term is TD3+BC's MSE."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: int = 256):
        super().__init__()
        self.act_dim = act_dim
        self.net = mlp(obs_dim + act_dim, hidden, act_dim)

    def noise_shape(self, batch: int) -> tuple[int, int]:
        return (batch, self.act_dim)

    def sample(self, state: torch.Tensor, noise: torch.Tensor | None = None) -> torch.Tensor:
        if noise is None:
            noise = torch.randn(self.noise_shape(state.shape[0]), device=state.device)
        return torch.tanh(self.net(torch.cat([state, noise], dim=-1)))

    def bc_loss(self, state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return (self.sample(state) - action).pow(2).mean(dim=-1)


class OneStepPolicy(nn.Module):
    """mu(s, z), z ~ N(0, I) of the action's size: the denoiser's MLP without the step input, one pass
    per action. Trained by distilling a diffusion teacher's chain from the same z (agent.py)."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: int = 256):
        super().__init__()
        self.act_dim = act_dim
        self.net = mlp(act_dim + obs_dim, hidden, act_dim)

    def noise_shape(self, batch: int) -> tuple[int, int, int]:
        # one slot: the exported contract's noise [B, K, N + 1, A] with N = 0
        return (batch, 1, self.act_dim)

    def raw(self, state: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        """The unclipped output, what the distillation loss compares. state: [B, S]; noise: [B, 1, A] -> [B, A]."""
        return self.net(torch.cat([noise[:, 0], state], dim=-1))

    def sample(self, state: torch.Tensor, noise: torch.Tensor | None = None) -> torch.Tensor:
        """[B, S] -> action [B, A] in [-1, 1]."""
        if noise is None:
            noise = torch.randn(self.noise_shape(state.shape[0]), device=state.device)
        return self.raw(state, noise).clamp(-1.0, 1.0)


def make_policy(kind: str, obs_dim: int, act_dim: int, hidden: int, n_timesteps: int,
                beta_min: float, beta_max: float, sampler: str) -> nn.Module:
    if kind == "diffusion":
        return DiffusionPolicy(obs_dim, act_dim, hidden, n_timesteps, beta_min, beta_max, sampler)
    if kind == "vae":
        return VAEPolicy(obs_dim, act_dim, hidden)
    if kind == "mlp":
        return GeneratorPolicy(obs_dim, act_dim, hidden)
    raise ValueError(f"unknown policy kind {kind!r}")
