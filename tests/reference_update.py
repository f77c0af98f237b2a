"""A plain implementation of one DMGDP / Diffusion-QL gradient step, for checking the fast one.

Written the straightforward way, as the public implementations do it: aten's Mish, the
denoiser's first layer on the concatenation [a^i, t_emb(i), s] at every step of the chain,
pi(s) and pi(s') from two chains, both critics evaluated for the actor's Q term, and
`loss.backward()` through every network. It draws random numbers in the same order and shapes
as `Agent.update`, so both see the same noise and differ only by float rounding.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from dmgdp_core import losses


def _plain_mlp(seq: nn.Sequential, x: torch.Tensor) -> torch.Tensor:
    for layer in seq:
        x = F.linear(x, layer.weight, layer.bias) if isinstance(layer, nn.Linear) else F.mish(x)
    return x


def _plain_eps(denoiser, a_i: torch.Tensor, i: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
    embedding, first, _, second = denoiser.time_mlp
    t = F.linear(F.mish(F.linear(embedding(i), first.weight, first.bias)), second.weight, second.bias)
    return _plain_mlp(denoiser.body, torch.cat([a_i, t, state], dim=-1))


def _plain_sample(policy, state: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
    s = policy.schedule
    a = noise[:, 0]
    for k, i in enumerate(range(s.n_timesteps, 0, -1), start=1):
        steps = torch.full((state.shape[0],), i, dtype=torch.long)
        eps = _plain_eps(policy.denoiser, a, steps, state)
        if s.sampler == "literal":  # Eq. 10
            a = s.reverse_x_coef[i - 1] * a - s.reverse_eps_coef[i - 1] * eps + s.reverse_sigma[i - 1] * noise[:, k]
            continue
        # DDPM posterior from the clipped a^0 prediction, written from its textbook form
        abar, beta = s.alphas_cumprod[i - 1], s.betas[i - 1]
        abar_prev = s.alphas_cumprod[i - 2] if i > 1 else torch.tensor(1.0)
        a0 = ((a - (1 - abar).sqrt() * eps) / abar.sqrt()).clamp(-1.0, 1.0)
        mean = (abar_prev.sqrt() * beta * a0 + (1 - beta).sqrt() * (1 - abar_prev) * a) / (1 - abar)
        a = mean + (beta * (1 - abar_prev) / (1 - abar)).sqrt() * noise[:, k]
    return a.clamp(-1.0, 1.0)


def _plain_bc(policy, state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
    i = torch.randint(1, policy.n_timesteps + 1, (state.shape[0],))
    eps = torch.randn_like(action)
    s = policy.schedule
    a_i = s.sqrt_alphas_cumprod[i - 1, None] * action + s.sqrt_one_minus_alphas_cumprod[i - 1, None] * eps
    return (eps - _plain_eps(policy.denoiser, a_i, i, state)).pow(2).mean(dim=-1)


def _plain_q(critic, state: torch.Tensor, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    x = torch.cat([state, action], dim=-1)
    return _plain_mlp(critic.q1, x).squeeze(-1), _plain_mlp(critic.q2, x).squeeze(-1)


def _plain_soft_update(target: nn.Module, source: nn.Module, tau: float) -> None:
    with torch.no_grad():
        for t, s in zip(target.parameters(), source.parameters()):
            t.mul_(1.0 - tau).add_(tau * s)


def reference_update(agent, b) -> dict[str, torch.Tensor]:
    cfg, spec = agent.config, agent.config.spec
    actor, critic, disc = agent.actor, agent.critic, agent.discriminator
    noise_shape = actor.noise_shape
    update_actor = agent.step % cfg.policy_delay == 0
    out = {}

    fake = fake_next = None
    if spec.use_discriminator:
        noise = torch.randn(noise_shape(2 * b.obs.shape[0]))
        with torch.set_grad_enabled(update_actor):
            fake = _plain_sample(actor, b.obs, noise[: b.obs.shape[0]])
            fake_next = _plain_sample(actor, b.next_obs, noise[b.obs.shape[0]:])
        d_real = disc(b.obs, b.act, b.next_obs, b.next_act)
        d_fake = disc(b.obs, fake.detach(), b.next_obs, fake_next.detach())
        gp = losses.gradient_penalty(disc, b.obs, b.act, b.next_obs, b.next_act, fake.detach(), fake_next.detach())
        d_loss = losses.wgan_discriminator_loss(d_fake, d_real, gp, cfg.gp_weight, b.mask)
        agent.disc_opt.zero_grad()
        d_loss.backward()
        agent.disc_opt.step()
        out["losses/disc_loss"] = d_loss.detach()

    with torch.no_grad():
        next_action = _plain_sample(agent.actor_target, b.next_obs, torch.randn(noise_shape(b.next_obs.shape[0])))
        target = losses.td_target(b.reward, b.not_done, *_plain_q(agent.critic_target, b.next_obs, next_action),
                                  cfg.discount)
    q1, q2 = _plain_q(critic, b.obs, b.act)
    c_loss = losses.critic_loss(q1, q2, target)
    agent.critic_opt.zero_grad()
    c_loss.backward()
    nn.utils.clip_grad_norm_(critic.parameters(), cfg.grad_clip)
    agent.critic_opt.step()
    out["losses/critic_loss"] = c_loss.detach()

    if update_actor:
        if fake is None:
            fake = _plain_sample(actor, b.obs, torch.randn(noise_shape(b.obs.shape[0])))
        bc = _plain_bc(actor, b.obs, b.act)
        weight, score = torch.ones_like(bc), None
        if spec.use_discriminator:
            d_fake = disc(b.obs, fake, b.next_obs, fake_next)
            score = losses.policy_score(d_fake, cfg.score_c)
            if spec.use_confidence:
                weight = losses.confidence_weight(d_fake, disc(b.obs, b.act, b.next_obs, b.next_act).detach(),
                                                  b.mask, cfg.d_min, cfg.confidence_min, cfg.confidence_max,
                                                  cfg.confidence)
        q_pi = _plain_q(critic, b.obs, fake)[0]
        a_loss, _ = losses.actor_loss(q_pi, q1.detach(), score, weight, bc, cfg.lam, cfg.score_weight, b.mask)
        agent.actor_opt.zero_grad()
        a_loss.backward()
        nn.utils.clip_grad_norm_(actor.parameters(), cfg.grad_clip)
        agent.actor_opt.step()
        out["losses/actor_loss"] = a_loss.detach()

    _plain_soft_update(agent.critic_target, critic, cfg.tau)
    if agent.step % cfg.ema_every == 0:
        _plain_soft_update(agent.actor_target, actor, 1.0 if agent.step < cfg.ema_start else 1.0 - cfg.ema_decay)
    for scheduler in agent.schedulers:
        scheduler.step()
    agent.step += 1
    return out
