"""The VP schedule and the reverse chain (Eq. 10), checked against closed forms."""

import math

import pytest
import torch

from dmgdp_core.policies import DiffusionPolicy
from dmgdp_core.schedule import VPSchedule, vp_betas


def test_vp_betas_match_the_diffusion_ql_formula():
    betas = vp_betas(5, 0.1, 10.0)
    for i in range(1, 6):
        alpha = math.exp(-0.1 / 5 - 0.5 * 9.9 * (2 * i - 1) / 25)
        assert betas[i - 1].item() == pytest.approx(1 - alpha, rel=1e-12)
    assert torch.all(betas[1:] > betas[:-1])  # noise grows along the forward process


def test_schedule_coefficients_and_forward_process():
    s = VPSchedule(5)
    abar = torch.cumprod(1 - s.betas.double(), 0)
    torch.testing.assert_close(s.alphas_cumprod.double(), abar, rtol=1e-6, atol=1e-7)
    assert s.reverse_sigma[0] == 0 and torch.all(s.reverse_sigma[1:] > 0)
    a0, eps = torch.randn(4, 3), torch.randn(4, 3)
    i = torch.tensor([1, 2, 3, 5])
    a_i = s.q_sample(a0, i, eps)
    expected = abar[i - 1, None].sqrt().float() * a0 + (1 - abar[i - 1, None]).sqrt().float() * eps
    torch.testing.assert_close(a_i, expected)


class OracleDenoiser(torch.nn.Module):
    """The exact noise predictor for a point-mass action distribution at `target`.

    It speaks the denoiser's chain interface; its conditioning carries only the step index i."""

    def __init__(self, schedule, target):
        super().__init__()
        self.schedule, self.target = schedule, target

    def state_term(self, state):
        return torch.zeros(state.shape[0], 1)

    def time_terms(self, steps):
        return steps.float()[:, None]

    def forward_terms(self, a_i, cond):
        abar = self.schedule.alphas_cumprod[cond[:, 0].long() - 1, None]
        return (a_i - abar.sqrt() * self.target) / (1 - abar).sqrt()


def test_reverse_chain_with_the_exact_denoiser_returns_the_data_point():
    """With the true eps, Eq. 10's last step (sigma_1 = 0) lands exactly on a^0, whatever the noise."""
    policy = DiffusionPolicy(obs_dim=2, act_dim=3)
    target = torch.tensor([0.3, -0.5, 0.9])
    policy.denoiser = OracleDenoiser(policy.schedule, target)
    actions = policy.sample(torch.zeros(64, 2))
    torch.testing.assert_close(actions, target.expand(64, 3), atol=1e-5, rtol=0)


def test_reverse_chain_follows_eq10_step_by_step():
    torch.manual_seed(0)
    policy = DiffusionPolicy(obs_dim=4, act_dim=2, hidden=32)
    state = torch.randn(8, 4)
    noise = torch.randn(policy.noise_shape(8))
    s = policy.schedule
    a = noise[:, 0]
    for k, i in enumerate(range(5, 0, -1), start=1):
        eps = policy.denoiser(a, torch.full((8,), i), state)
        alpha = 1 - s.betas[i - 1]
        a = a / alpha.sqrt() - s.betas[i - 1] / (alpha * (1 - s.alphas_cumprod[i - 1])).sqrt() * eps
        if i > 1:
            a = a + s.betas[i - 1].sqrt() * noise[:, k]
    torch.testing.assert_close(policy.sample(state, noise), a.clamp(-1, 1), atol=1e-5, rtol=1e-5)


def test_sampling_is_reproducible_from_explicit_noise_and_bounded():
    torch.manual_seed(1)
    policy = DiffusionPolicy(obs_dim=3, act_dim=2, hidden=32)
    state, noise = torch.randn(16, 3), 5 * torch.randn(policy.noise_shape(16))
    first = policy.sample(state, noise)
    torch.testing.assert_close(first, policy.sample(state, noise))
    assert first.abs().max() <= 1.0
    changed = noise.clone()
    changed[:, -1] += 1.0  # the z of the last step is unused: sigma_1 = 0
    torch.testing.assert_close(first, policy.sample(state, changed))


def test_diffusion_loss_is_per_sample_and_falls_for_a_fitting_denoiser():
    torch.manual_seed(0)
    policy = DiffusionPolicy(obs_dim=2, act_dim=2, hidden=64)
    state = torch.randn(256, 2)
    action = torch.tanh(state)  # a deterministic behaviour policy
    loss = policy.bc_loss(state, action)
    assert loss.shape == (256,)
    opt = torch.optim.Adam(policy.parameters(), 1e-3)
    start = loss.mean().item()
    for _ in range(300):
        opt.zero_grad()
        policy.bc_loss(state, action).mean().backward()
        opt.step()
    assert policy.bc_loss(state, action).mean().item() < 0.5 * start
