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
    policy = DiffusionPolicy(obs_dim=4, act_dim=2, hidden=32, sampler="literal")  # Eq. 10 as written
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


def test_posterior_sampler_sigmas_are_ddpm_posterior_ones():
    s = VPSchedule(5, sampler="posterior")
    # sigma_i = sqrt(beta_i (1 - abar_{i-1}) / (1 - abar_i)), by hand at i = 2..5
    assert s.posterior_sigma[0] == 0
    torch.testing.assert_close(s.posterior_sigma[1:], torch.tensor([0.40, 0.65, 0.81, 0.90]), atol=6e-3, rtol=0)
    torch.testing.assert_close(s.reverse_sigma[1:], torch.tensor([0.68, 0.80, 0.87, 0.91]), atol=6e-3, rtol=0)
    with pytest.raises(ValueError, match="sampler"):
        VPSchedule(5, sampler="ddim")


def test_posterior_step_clips_the_predicted_a0_and_equals_eq10_without_the_clip():
    s = VPSchedule(5, sampler="posterior")
    literal = VPSchedule(5)
    torch.manual_seed(0)
    a_i, z = torch.randn(64, 3), torch.zeros(64, 3)
    for i in range(1, 6):
        k = i - 1
        abar = s.alphas_cumprod[k].double()
        abar_prev = s.alphas_cumprod[k - 1].double() if i > 1 else torch.tensor(1.0, dtype=torch.float64)
        beta = s.betas[k].double()
        # an eps whose a^0 lies inside the box: the posterior mean is exactly Eq. 10's mean
        a0_inside = 0.5 * torch.tanh(torch.randn(64, 3)).double()
        eps = ((a_i.double() - abar.sqrt() * a0_inside) / (1 - abar).sqrt()).float()
        torch.testing.assert_close(s.reverse_step(a_i, eps, i, z), literal.reverse_step(a_i, eps, i, z),
                                   atol=1e-5, rtol=1e-5)
        # an eps whose a^0 lies far outside: the mean uses the clipped a^0
        a0_out = torch.full((64, 3), 3.0, dtype=torch.float64)
        eps = ((a_i.double() - abar.sqrt() * a0_out) / (1 - abar).sqrt()).float()
        mean = (beta * abar_prev.sqrt() / (1 - abar) * 1.0
                + (1 - abar_prev) * (1 - beta).sqrt() / (1 - abar) * a_i.double())
        torch.testing.assert_close(s.reverse_step(a_i, eps, i, z).double(), mean, atol=1e-4, rtol=1e-4)
