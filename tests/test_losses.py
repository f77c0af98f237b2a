"""Each loss term against its equation, on hand-made tensors."""

import math

import pytest
import torch

from dmgdp_core import losses
from dmgdp_core.config import TrainConfig
from dmgdp_core.networks import StackedDiscriminator


def test_td_target_bootstraps_through_truncation_but_not_termination():  # Eq. 16
    r = torch.tensor([1.0, 1.0])
    not_done = torch.tensor([1.0, 0.0])  # a truncated step keeps not_done = 1
    q1, q2 = torch.tensor([5.0, 5.0]), torch.tensor([3.0, 7.0])
    torch.testing.assert_close(losses.td_target(r, not_done, q1, q2, 0.9), torch.tensor([1 + 0.9 * 3.0, 1.0]))


def test_critic_loss_sums_both_critics():
    target = torch.zeros(3)
    assert losses.critic_loss(torch.ones(3), 2 * torch.ones(3), target).item() == pytest.approx(5.0)


def test_wgan_loss_is_fake_minus_real_plus_penalty_over_valid_pairs():  # Eq. 18
    d_fake, d_real = torch.tensor([0.2, 0.4, 0.9]), torch.tensor([0.8, 0.6, 0.1])
    penalty = torch.tensor([1.0, 0.0, 5.0])
    mask = torch.tensor([1.0, 1.0, 0.0])  # the last sample is an episode end: no stacked pair
    loss = losses.wgan_discriminator_loss(d_fake, d_real, penalty, 10.0, mask)
    assert loss.item() == pytest.approx((0.3 - 0.7) + 10 * 0.5)


class LinearCritic(torch.nn.Module):
    def __init__(self, w_a, w_an):
        super().__init__()
        self.w_a, self.w_an = w_a, w_an

    def forward(self, s, a, s2, a2):
        return a @ self.w_a + a2 @ self.w_an


def test_gradient_penalty_uses_the_gradient_over_both_action_slots():
    w_a, w_an = torch.tensor([3.0, 0.0]), torch.tensor([0.0, 4.0])  # ||grad|| = 5 everywhere
    disc = LinearCritic(w_a, w_an)
    s, a = torch.zeros(4, 1), torch.randn(4, 2)
    penalty = losses.gradient_penalty(disc, s, a, s, a, torch.randn(4, 2), torch.randn(4, 2))
    torch.testing.assert_close(penalty, torch.full((4,), 16.0))


def test_gradient_penalty_interpolates_between_real_and_fake():
    """With e ~ U(0, 1), the penalty's gradients are taken on points between a and pi(s)."""
    seen = []

    class Recorder(torch.nn.Module):
        def forward(self, s, a, s2, a2):
            seen.append(a.detach())
            return a.sum(-1) + a2.sum(-1)

    real, fake = torch.zeros(1000, 1), torch.ones(1000, 1)
    losses.gradient_penalty(Recorder(), real, real, real, real, fake, fake)
    points = seen[0]
    assert points.min() >= 0 and points.max() <= 1
    assert 0.45 < points.mean().item() < 0.55  # uniform, not normal as in the public code


def test_policy_score_is_finite_and_grows_with_d():  # Eq. 15, with the default c
    c = TrainConfig().score_c
    d = torch.tensor([0.0, 0.5, 1.0])
    score = losses.policy_score(d, c)
    assert torch.isfinite(score).all()
    assert score[0] < score[1] < score[2]
    torch.testing.assert_close(score, -torch.log(c - d))
    assert score[2].item() == pytest.approx(-math.log(c - 1.0))  # finite at D = 1 because c > 1


def test_confidence_weight_is_the_per_sample_ratio_floored_capped_and_detached():  # Eq. 14
    d_fake = torch.tensor([0.2, 0.9, 0.5, 0.5], requires_grad=True)
    d_real = torch.tensor([0.4, 0.3, 0.0, 0.5])
    mask = torch.tensor([1.0, 1.0, 1.0, 0.0])
    w = losses.confidence_weight(d_fake, d_real, mask, d_min=1e-3, min_weight=0.0, max_weight=10.0)
    torch.testing.assert_close(w, torch.tensor([0.5, 3.0, 10.0, 1.0]))
    assert not w.requires_grad
    floored = losses.confidence_weight(d_fake, d_real, mask, d_min=1e-3, min_weight=0.8, max_weight=2.0)
    torch.testing.assert_close(floored, torch.tensor([0.8, 2.0, 2.0, 1.0]))


def test_batch_confidence_is_one_ratio_of_masked_means():  # the authors' public code's form of Eq. 14
    d_fake = torch.tensor([0.2, 0.4, 0.9])
    d_real = torch.tensor([0.5, 0.7, 0.1])
    mask = torch.tensor([1.0, 1.0, 0.0])  # the last sample has no pair: out of the means, weight 1
    w = losses.confidence_weight(d_fake, d_real, mask, d_min=1e-3, min_weight=0.0, max_weight=10.0, form="batch")
    torch.testing.assert_close(w, torch.tensor([0.5, 0.5, 1.0]))  # (0.2 + 0.4) / (0.5 + 0.7)
    w = losses.confidence_weight(d_fake, d_real, mask, d_min=1e-3, min_weight=0.6, max_weight=10.0, form="batch")
    torch.testing.assert_close(w, torch.tensor([0.6, 0.6, 1.0]))


def test_actor_loss_combines_the_eq17_terms():
    q_pi = torch.tensor([2.0, 4.0], requires_grad=True)
    q_data = torch.tensor([-2.0, 2.0])  # alpha = 1 / E|Q| = 0.5
    score = torch.tensor([1.0, 3.0])
    weight, bc = torch.tensor([0.5, 2.0]), torch.tensor([1.0, 1.0])
    mask = torch.ones(2)
    loss, terms = losses.actor_loss(q_pi, q_data, score, weight, bc, lam=2.0, score_weight=1.0, mask=mask)
    assert terms["q_loss"].item() == pytest.approx(-0.5 * 3.0)
    assert terms["bc_loss"].item() == pytest.approx(1.25)
    assert loss.item() == pytest.approx(-1.5 - 2.0 + 2.0 * 1.25)
    loss.backward()
    torch.testing.assert_close(q_pi.grad, torch.tensor([-0.25, -0.25]))  # alpha is not differentiated
    loss, terms = losses.actor_loss(q_pi, q_data, score, weight, bc, lam=2.0, score_weight=1.0, mask=mask, eta=3.0)
    assert terms["q_loss"].item() == pytest.approx(-3.0 * 0.5 * 3.0)  # eta scales the Q term only
    assert loss.item() == pytest.approx(-4.5 - 2.0 + 2.0 * 1.25)


def test_the_discriminator_is_a_probability_and_its_score_stays_finite_where_it_saturates():
    """D is in (0, 1) on ordinary inputs; on huge ones float32's sigmoid reaches 0 or 1 exactly, and
    S_D = -log(c - D) with c > 1 is still finite there (why c must exceed 1)."""
    torch.manual_seed(0)
    disc = StackedDiscriminator(3, 2)
    d = disc(torch.randn(64, 3), torch.randn(64, 2), torch.randn(64, 3), torch.randn(64, 2))
    assert d.shape == (64,) and (d > 0).all() and (d < 1).all()
    big = 1e3 * torch.randn(64, 3)
    saturated = disc(big, torch.randn(64, 2), big, torch.randn(64, 2))
    assert ((saturated == 0) | (saturated == 1)).any() and (saturated >= 0).all() and (saturated <= 1).all()
    assert torch.isfinite(losses.policy_score(saturated, 1.01)).all()
    assert not torch.isfinite(losses.policy_score(torch.ones(1), 1.0)).all()  # c = 1 would not be
