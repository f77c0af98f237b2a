"""The DMGDP agent: networks, optimisers, and one gradient step of Algorithm 1.

`update(batch)` only orchestrates; each stage is a short method and each loss a pure function
in `losses.py`. Variants (`config.ALGORITHMS`) switch terms on and off in this same code path.
"""

from __future__ import annotations

import copy

import torch
from torch import nn

from . import losses
from .config import TrainConfig
from .data import Batch
from .networks import StackedDiscriminator, TwinCritic
from .policies import make_policy


def soft_update(target: nn.Module, source: nn.Module, tau: float) -> None:
    """target <- tau * source + (1 - tau) * target."""
    with torch.no_grad():
        torch._foreach_lerp_(list(target.parameters()), list(source.parameters()), tau)


def _adam(params, lr: float) -> torch.optim.Adam:
    return torch.optim.Adam(params, lr=lr, foreach=True)


class Agent(nn.Module):
    def __init__(self, config: TrainConfig, obs_dim: int, act_dim: int):
        super().__init__()
        self.config = config
        spec = config.spec
        self.obs_dim, self.act_dim = obs_dim, act_dim
        self.actor = make_policy(spec.policy, obs_dim, act_dim, config.hidden_dim, config.n_timesteps,
                                 config.beta_min, config.beta_max, config.sampler)
        self.actor_target = copy.deepcopy(self.actor).requires_grad_(False)  # the EMA actor of Eq. 16
        self.critic = TwinCritic(obs_dim, act_dim, config.hidden_dim)
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        self.discriminator = StackedDiscriminator(obs_dim, act_dim, config.disc_hidden) if spec.use_discriminator else None

        self.actor_opt = _adam(self.actor.parameters(), config.actor_lr)
        self.critic_opt = _adam(self.critic.parameters(), config.critic_lr)
        self.disc_opt = _adam(self.discriminator.parameters(), config.disc_lr) if self.discriminator else None
        self.schedulers = []
        if config.lr_decay:
            self.schedulers = [torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=config.steps, eta_min=0.0)
                               for opt in (self.actor_opt, self.critic_opt)]
        self.step = 0

    # ------------------------------------------------------------------ Algorithm 1, one iteration
    def update(self, batch: Batch) -> dict[str, torch.Tensor]:
        """One gradient step. Returns detached scalar tensors (no host sync here)."""
        device_type = batch.obs.device.type
        with torch.autocast(device_type, dtype=torch.bfloat16, enabled=self.config.precision == "bf16"):
            return self._update(batch)

    def _update(self, batch: Batch) -> dict[str, torch.Tensor]:
        cfg, spec = self.config, self.config.spec
        update_actor = self.step % cfg.policy_delay == 0
        metrics: dict[str, torch.Tensor] = {}

        # pi(s) and pi(s') are sampled once: the discriminator step uses them detached, the actor step
        # with their graph. Sharing is exact: the actor's parameters do not change in between.
        fake = fake_next = None
        if spec.use_discriminator:
            with torch.set_grad_enabled(update_actor):
                # One chain over [s; s'] (rows are independent, so this equals two chains of B).
                fake, fake_next = self.actor.sample(torch.cat([batch.obs, batch.next_obs])).chunk(2)
            metrics.update(self._update_discriminator(batch, fake.detach(), fake_next.detach()))

        critic_metrics, q_data = self._update_critic(batch)
        metrics.update(critic_metrics)

        if update_actor:
            if fake is None:
                fake = self.actor.sample(batch.obs)
            metrics.update(self._update_actor(batch, fake, fake_next, q_data))

        self._update_targets()
        for scheduler in self.schedulers:
            scheduler.step()
        self.step += 1
        return metrics

    # ------------------------------------------------------------------ stages
    def _update_discriminator(self, b: Batch, fake: torch.Tensor, fake_next: torch.Tensor) -> dict[str, torch.Tensor]:
        """Eq. 18 on stacked neighbour pairs: real (s, a, s', a'), fake (s, pi(s), s', pi(s'))."""
        d_real = self.discriminator(b.obs, b.act, b.next_obs, b.next_act)
        d_fake = self.discriminator(b.obs, fake, b.next_obs, fake_next)
        penalty = losses.gradient_penalty(self.discriminator, b.obs, b.act, b.next_obs, b.next_act, fake, fake_next)
        loss = losses.wgan_discriminator_loss(d_fake, d_real, penalty, self.config.gp_weight, b.mask)
        self.disc_opt.zero_grad(set_to_none=True)
        loss.backward()
        self.disc_opt.step()
        return {"losses/disc_loss": loss.detach(), "disc/d_real": losses.masked_mean(d_real, b.mask).detach(),
                "disc/d_fake": losses.masked_mean(d_fake, b.mask).detach()}

    def _update_critic(self, b: Batch) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
        """Eq. 16 with a' from the target (EMA) actor; optional max-Q backup over sampled a'.
        Also returns Q_1(s, a), taken before the critic step, for alpha in Eq. 17."""
        cfg = self.config
        with torch.no_grad():
            if cfg.max_q_backup:
                n = cfg.backup_samples
                next_obs_rpt = b.next_obs.repeat_interleave(n, dim=0)
                next_q1, next_q2 = self.critic_target(next_obs_rpt, self.actor_target.sample(next_obs_rpt))
                next_q1, next_q2 = next_q1.view(-1, n).amax(1), next_q2.view(-1, n).amax(1)
            else:
                next_q1, next_q2 = self.critic_target(b.next_obs, self.actor_target.sample(b.next_obs))
            target = losses.td_target(b.reward, b.not_done, next_q1, next_q2, cfg.discount)
        q1, q2 = self.critic(b.obs, b.act)
        loss = losses.critic_loss(q1, q2, target)
        self.critic_opt.zero_grad(set_to_none=True)
        loss.backward()
        metrics = {"losses/critic_loss": loss.detach(), "q/q_data": q1.mean().detach()}
        if cfg.grad_clip > 0:
            metrics["grad/critic_norm"] = nn.utils.clip_grad_norm_(self.critic.parameters(), cfg.grad_clip, foreach=True)
        self.critic_opt.step()
        return metrics, q1.detach()

    def _update_actor(self, b: Batch, fake: torch.Tensor, fake_next: torch.Tensor | None,
                      q_data: torch.Tensor) -> dict[str, torch.Tensor]:
        """Eq. 17: -alpha Q(s, pi(s)) - S_D + lambda * [D(s, pi(s)) / D(s, a)] * L_d."""
        cfg, spec = self.config, self.config.spec
        bc = self.actor.bc_loss(b.obs, b.act)
        weight = torch.ones_like(bc)
        score = None
        if spec.use_discriminator:
            d_fake = self.discriminator(b.obs, fake, b.next_obs, fake_next)
            score = losses.policy_score(d_fake, cfg.score_c)  # Eq. 15
            if spec.use_confidence:
                with torch.no_grad():
                    d_real = self.discriminator(b.obs, b.act, b.next_obs, b.next_act)
                weight = losses.confidence_weight(d_fake, d_real, b.mask, cfg.d_min, cfg.confidence_max)  # Eq. 14
        q_pi = self.critic.q1_value(b.obs, fake) if spec.use_q else None  # Q_1 only, as in Diffusion-QL
        loss, terms = losses.actor_loss(q_pi, q_data, score, weight, bc, cfg.lam, cfg.score_weight, b.mask,
                                        use_q=spec.use_q)
        # Gradients for the actor only: the critic's and D's weight gradients of this loss are never used.
        params = list(self.actor.parameters())
        for p, g in zip(params, torch.autograd.grad(loss, params, allow_unused=True)):
            p.grad = g
        metrics = {"losses/actor_loss": loss.detach(), "losses/bc_loss_unweighted": bc.mean().detach(),
                   "disc/confidence": weight.mean()}
        metrics.update({f"losses/{k}": v.detach() for k, v in terms.items()})
        if cfg.grad_clip > 0:
            metrics["grad/actor_norm"] = nn.utils.clip_grad_norm_(self.actor.parameters(), cfg.grad_clip, foreach=True)
        self.actor_opt.step()
        return metrics

    def _update_targets(self) -> None:
        """Soft critic targets every step; the EMA actor every `ema_every` steps, a copy before `ema_start`."""
        cfg = self.config
        soft_update(self.critic_target, self.critic, cfg.tau)
        if self.step % cfg.ema_every == 0:
            soft_update(self.actor_target, self.actor, 1.0 if self.step < cfg.ema_start else 1.0 - cfg.ema_decay)

    # ------------------------------------------------------------------ acting and state
    @torch.no_grad()
    def act(self, obs: torch.Tensor, candidates: int = 50, generator: torch.Generator | None = None) -> torch.Tensor:
        """Action selection of the base method. obs: [B, S] normalised -> [B, A] in [-1, 1].

        K = 1: a single sample. K > 1: K samples per state, one picked by softmax over
        min(Q'_1, Q'_2) (temperature 1), as in Diffusion-QL's evaluation."""
        if candidates == 1:
            return self.actor.sample(obs)
        batch = obs.shape[0]
        obs_rpt = obs.repeat_interleave(candidates, dim=0)
        actions = self.actor.sample(obs_rpt)
        q = self.critic_target.q_min(obs_rpt, actions).view(batch, candidates)
        idx = torch.multinomial(torch.softmax(q, dim=1), 1, generator=generator).squeeze(1)
        return actions.view(batch, candidates, -1)[torch.arange(batch, device=obs.device), idx]

    def training_state(self) -> dict:
        """Everything needed to continue training bit for bit."""
        state = {"modules": self.state_dict(), "step": self.step,
                 "actor_opt": self.actor_opt.state_dict(), "critic_opt": self.critic_opt.state_dict(),
                 "schedulers": [s.state_dict() for s in self.schedulers]}
        if self.disc_opt is not None:
            state["disc_opt"] = self.disc_opt.state_dict()
        return state

    def load_training_state(self, state: dict) -> None:
        self.load_state_dict(state["modules"])
        self.step = int(state["step"])
        self.actor_opt.load_state_dict(state["actor_opt"])
        self.critic_opt.load_state_dict(state["critic_opt"])
        for scheduler, s in zip(self.schedulers, state["schedulers"]):
            scheduler.load_state_dict(s)
        if self.disc_opt is not None:
            self.disc_opt.load_state_dict(state["disc_opt"])
