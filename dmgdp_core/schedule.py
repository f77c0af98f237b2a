"""The VP noise schedule of Diffusion-QL and the coefficients of the reverse chain (Eq. 10)."""

from __future__ import annotations

import torch
from torch import nn

from .config import SAMPLERS, TrainConfig


def vp_betas(n_timesteps: int, beta_min: float = 0.1, beta_max: float = 10.0) -> torch.Tensor:
    """beta_i for i = 1..N: alpha_i = exp(-b_min/N - 0.5 (b_max - b_min)(2i - 1)/N^2)."""
    i = torch.arange(1, n_timesteps + 1, dtype=torch.float64)
    n = float(n_timesteps)
    alphas = torch.exp(-beta_min / n - 0.5 * (beta_max - beta_min) * (2 * i - 1) / n**2)
    return 1.0 - alphas


class VPSchedule(nn.Module):
    """Buffers indexed by step i - 1 (i = 1..N), computed once in float64, stored in float32.

    Forward process:  a^i = sqrt(abar_i) a^0 + sqrt(1 - abar_i) eps                 (Eq. 3)

    Reverse step, `sampler="literal"` (Eq. 10 as written):
        a^{i-1} = a^i / sqrt(alpha_i) - beta_i / sqrt(alpha_i (1 - abar_i)) eps_theta(a^i, s, i) + sigma_i z
        with sigma_i = sqrt(beta_i) for i > 1 and sigma_1 = 0: like DDPM (Ho et al., Alg. 2), the
        last step adds no noise (otherwise the action would carry sqrt(beta_1) ~ 0.44 of fresh noise).

    Reverse step, `sampler="posterior"` (DDPM's posterior q(a^{i-1} | a^i, a^0), as official
    Diffusion-QL samples): predict a^0 = (a^i - sqrt(1 - abar_i) eps_theta) / sqrt(abar_i), clip it
    to the action box [-1, 1], then
        a^{i-1} = c0_i a^0 + ci_i a^i + sigma_i z,   sigma_i^2 = beta_i (1 - abar_{i-1}) / (1 - abar_i).
    Unclipped, its mean equals Eq. 10's; the clip and the smaller variance are the difference
    (sigma at i = 2..5 with N = 5: 0.40 0.65 0.81 0.90, against 0.68 0.80 0.87 0.91 literal).
    """

    def __init__(self, n_timesteps: int = 5, beta_min: float = 0.1, beta_max: float = 10.0,
                 sampler: str = TrainConfig.sampler):
        super().__init__()
        if sampler not in SAMPLERS:
            raise ValueError(f"unknown sampler {sampler!r}; choose one of {SAMPLERS}")
        betas = vp_betas(n_timesteps, beta_min, beta_max)
        alphas = 1.0 - betas
        alphas_cumprod = torch.cumprod(alphas, dim=0)
        alphas_cumprod_prev = torch.cat([torch.ones(1, dtype=torch.float64), alphas_cumprod[:-1]])
        sigmas = betas.sqrt()
        sigmas[0] = 0.0
        posterior_var = betas * (1.0 - alphas_cumprod_prev) / (1.0 - alphas_cumprod)
        self.n_timesteps, self.sampler = n_timesteps, sampler
        buffers = {
            "betas": betas,
            "alphas_cumprod": alphas_cumprod,
            "sqrt_alphas_cumprod": alphas_cumprod.sqrt(),
            "sqrt_one_minus_alphas_cumprod": (1.0 - alphas_cumprod).sqrt(),
            "reverse_x_coef": 1.0 / alphas.sqrt(),
            "reverse_eps_coef": betas / (alphas * (1.0 - alphas_cumprod)).sqrt(),
            "reverse_sigma": sigmas,
            # posterior form: a^0 = x0_a_coef a^i - x0_eps_coef eps; mean = post_x0_coef a^0 + post_a_coef a^i
            "x0_a_coef": (1.0 / alphas_cumprod).sqrt(),
            "x0_eps_coef": (1.0 / alphas_cumprod - 1.0).sqrt(),
            "post_x0_coef": betas * alphas_cumprod_prev.sqrt() / (1.0 - alphas_cumprod),
            "post_a_coef": (1.0 - alphas_cumprod_prev) * alphas.sqrt() / (1.0 - alphas_cumprod),
            "posterior_sigma": posterior_var.sqrt(),
            # deterministic DDIM (eta = 0): a^{i-1} = sqrt(abar_{i-1}) a^0 + sqrt(1 - abar_{i-1}) eps
            "ddim_a0_coef": alphas_cumprod_prev.sqrt(),
            "ddim_eps_coef": (1.0 - alphas_cumprod_prev).sqrt(),
        }
        for name, value in buffers.items():
            self.register_buffer(name, value.float(), persistent=False)

    def q_sample(self, a0: torch.Tensor, i: torch.Tensor, eps: torch.Tensor) -> torch.Tensor:
        """Forward noising a^i from a^0. a0, eps: [B, A]; i: [B] long in 1..N."""
        idx = i - 1
        return self.sqrt_alphas_cumprod[idx, None] * a0 + self.sqrt_one_minus_alphas_cumprod[idx, None] * eps

    def predict_a0(self, a_i: torch.Tensor, eps_pred: torch.Tensor, i: torch.Tensor) -> torch.Tensor:
        """a^0 = (a^i - sqrt(1 - abar_i) eps) / sqrt(abar_i), unclipped. a_i, eps_pred: [B, A]; i: [B] long in 1..N."""
        idx = i - 1
        return self.x0_a_coef[idx, None] * a_i - self.x0_eps_coef[idx, None] * eps_pred

    def ddim_step(self, a_i: torch.Tensor, eps_pred: torch.Tensor, i: int) -> torch.Tensor:
        """The deterministic DDIM step (Song et al. 2021, eta = 0) from a^i to a^{i-1}, a^0 clipped to
        the action box: a map of a^N alone, so that a student can learn it. i is a Python int in 1..N."""
        k = i - 1
        a0 = (self.x0_a_coef[k] * a_i - self.x0_eps_coef[k] * eps_pred).clamp(-1.0, 1.0)
        return self.ddim_a0_coef[k] * a0 + self.ddim_eps_coef[k] * eps_pred

    def reverse_step(self, a_i: torch.Tensor, eps_pred: torch.Tensor, i: int, z: torch.Tensor) -> torch.Tensor:
        """One reverse step from a^i to a^{i-1} with this schedule's sampler; i is a Python int in 1..N."""
        k = i - 1
        if self.sampler == "literal":  # Eq. 10
            return self.reverse_x_coef[k] * a_i - self.reverse_eps_coef[k] * eps_pred + self.reverse_sigma[k] * z
        a0 = (self.x0_a_coef[k] * a_i - self.x0_eps_coef[k] * eps_pred).clamp(-1.0, 1.0)
        return self.post_x0_coef[k] * a0 + self.post_a_coef[k] * a_i + self.posterior_sigma[k] * z
