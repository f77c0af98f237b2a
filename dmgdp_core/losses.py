"""The losses of DMGDP, one pure function per term, named after the paper's equations.

Conventions: tensors are per sample, shape [B]. D sees a stacked pair (s, a, s_2, a_2), the second
pair the data's successor (s', a') or a neighbour from another episode (`TrainConfig.disc_pair`);
`mask` is 1.0 where the sample has a second pair and 0.0 where it has none (an episode's last step).
"""

from __future__ import annotations

import torch
from torch import nn


def masked_mean(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    return (x * mask).sum() / mask.sum().clamp_min(1.0)


def td_target(reward: torch.Tensor, not_done: torch.Tensor, next_q1: torch.Tensor, next_q2: torch.Tensor,
              discount: float) -> torch.Tensor:
    """Eq. 16 target: r + gamma * (1 - terminal) * min_j Q'_j(s', a'), a' from the target actor.
    Truncated (time-limit) transitions keep not_done = 1: only terminations stop bootstrapping."""
    return reward + discount * not_done * torch.minimum(next_q1, next_q2)


def critic_loss(q1: torch.Tensor, q2: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Eq. 16: sum over both critics of the mean squared TD error."""
    return (q1 - target).pow(2).mean() + (q2 - target).pow(2).mean()


def wgan_discriminator_loss(d_fake: torch.Tensor, d_real: torch.Tensor, penalty: torch.Tensor,
                            gp_weight: float, mask: torch.Tensor) -> torch.Tensor:
    """Eq. 18: E[f(s, pi(s))] - E[f(s, a)] + mu * E[(||grad f(s, a_hat)|| - 1)^2]."""
    return masked_mean(d_fake, mask) - masked_mean(d_real, mask) + gp_weight * masked_mean(penalty, mask)


def gradient_penalty(disc: nn.Module, state, action, pair_state, pair_action, fake_action, fake_pair_action,
                     generator: torch.Generator | None = None) -> torch.Tensor:
    """Per-sample (||grad_a f(s, a_hat, s_2, a_hat_2)|| - 1)^2 with a_hat = e a + (1 - e) pi(s), e ~ U(0, 1)
    per sample, the same e for both action slots of the stacked pair. -> [B]"""
    e = torch.rand(state.shape[0], 1, device=state.device, generator=generator)
    a_hat = (e * action + (1 - e) * fake_action).requires_grad_(True)
    a_hat_2 = (e * pair_action + (1 - e) * fake_pair_action).requires_grad_(True)
    d = disc(state, a_hat, pair_state, a_hat_2)
    grad_a, grad_a_2 = torch.autograd.grad(d.sum(), (a_hat, a_hat_2), create_graph=True)
    grad_norm = torch.cat([grad_a, grad_a_2], dim=-1).norm(dim=-1)
    return (grad_norm - 1.0).pow(2)


def policy_score(d_fake: torch.Tensor, c: float) -> torch.Tensor:
    """Eq. 15: S_D(s, pi(s)) = -log(c - D(s, pi(s))). D < 1 and c > 1 keep it finite. -> [B]"""
    return -torch.log(c - d_fake)


def confidence_weight(d_fake: torch.Tensor, d_real: torch.Tensor, mask: torch.Tensor, d_min: float,
                      min_weight: float, max_weight: float, form: str = "sample") -> torch.Tensor:
    """Eq. 14: D(s, pi(s)) / D(s, a), detached (a weight on L_d, not a path for gradients). -> [B]

    form "sample": the paper's per-sample ratio; "batch": one ratio of batch means (the authors'
    public code), E[D(s, pi(s))] / E[D(s, a)], the same for every sample. D is in (0, 1) by its
    Sigmoid; the denominator is floored at d_min and the ratio kept in [min_weight, max_weight], so
    that neither one rejected sample blows the BC term up nor a winning D switches it off.
    Samples without a neighbour pair (episode ends) get weight 1.
    """
    if form == "batch":
        ratio = (masked_mean(d_fake, mask) / masked_mean(d_real, mask).clamp_min(d_min)).expand_as(d_fake)
    else:
        ratio = d_fake / d_real.clamp_min(d_min)
    ratio = ratio.clamp(min_weight, max_weight)
    return torch.where(mask > 0, ratio, torch.ones_like(ratio)).detach()


def actor_loss(q_pi: torch.Tensor, q_scale: torch.Tensor, score: torch.Tensor | None, weight: torch.Tensor,
               bc: torch.Tensor, lam: float, score_weight: float, mask: torch.Tensor,
               use_q: bool = True, eta: float = 1.0) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """Eq. 17, to minimise: -eta alpha Q(s, pi(s)) - S_D(s, pi(s)) + lambda * w(s, a) * L_d(s, a),
    alpha = 1 / E|q_scale| over the batch (detached, as in TD3+BC). eta is Diffusion-QL's weight of
    the Q term (1 in the paper's Eq. 17); `terms["q_loss"]` is the term as it enters the loss."""
    terms: dict[str, torch.Tensor] = {"bc_loss": (weight * bc).mean()}
    loss = lam * terms["bc_loss"]
    if use_q:
        alpha = 1.0 / q_scale.abs().mean().clamp_min(1e-6).detach()
        terms["q_loss"] = -eta * alpha * q_pi.mean()
        loss = loss + terms["q_loss"]
    if score is not None:
        terms["score"] = masked_mean(score, mask)
        loss = loss - score_weight * terms["score"]
    return loss, terms


def distill_loss(student_action: torch.Tensor, teacher_action: torch.Tensor) -> torch.Tensor:
    """||mu(s, z) - chain(s, z)||^2 per sample, mean over action dims, the teacher's side detached. -> [B]"""
    return (student_action - teacher_action.detach()).pow(2).mean(dim=-1)
