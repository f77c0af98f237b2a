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
from .replay import Batch
from .networks import StackedDiscriminator, TwinCritic
from dmgdp_runtime.scores import auroc
from .policies import OneStepPolicy, make_policy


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
        # The update's reverse chains under torch.compile (TrainConfig.compile); acting stays eager. The
        # policy is an argument, not bound, so the one compiled function serves actor, EMA actor and copies.
        self._compiled_sample = torch.compile(type(self.actor).sample, dynamic=False) if config.compile else None
        self.critic = TwinCritic(obs_dim, act_dim, config.hidden_dim)
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        self.discriminator = StackedDiscriminator(obs_dim, act_dim, config.disc_hidden) if spec.use_discriminator else None
        # actor "onestep": the student that serves; self.actor is then its teacher
        self.student = OneStepPolicy(obs_dim, act_dim, config.hidden_dim) if config.actor == "onestep" else None

        self.actor_opt = _adam(self.actor.parameters(), config.actor_lr)
        self.critic_opt = _adam(self.critic.parameters(), config.critic_lr)
        self.disc_opt = _adam(self.discriminator.parameters(), config.disc_lr) if self.discriminator else None
        self.student_opt = _adam(self.student.parameters(), config.actor_lr) if self.student else None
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

        # pi(s) and pi(s_2) (s_2: the second pair's state) are sampled once: the discriminator step uses
        # them detached, the actor step with their graph. Sharing is exact: the actor's parameters do not
        # change in between. EDP's actor takes its actions from the BC pass instead, so the chain needs no
        # graph. With a one-step student, the student's pairs (one pass each) are what D judges.
        student = self._student_pairs(batch, update_actor) if self.student is not None else None
        fake = fake_pair = None
        if spec.use_discriminator:
            if student is not None and (cfg.student_disc or "discriminator" in cfg.frozen):
                fake, fake_pair = student[1].clamp(-1, 1), student[2].clamp(-1, 1)
            else:
                with torch.set_grad_enabled(update_actor and cfg.actor_update == "chain" and student is None):
                    fake, fake_pair = self._sample_pairs(batch)
            if "discriminator" not in cfg.frozen:
                metrics.update(self._update_discriminator(batch, fake.detach(), fake_pair.detach()))

        if "critic" in cfg.frozen:
            q_data = self.critic.q1_value(batch.obs, batch.act).detach()
        else:
            critic_metrics, q_data = self._update_critic(batch)
            metrics.update(critic_metrics)

        if update_actor and student is None:
            metrics.update(self._update_actor(batch, fake, fake_pair, q_data))
        elif update_actor:
            if "teacher" not in cfg.frozen:
                metrics.update(self._update_teacher(batch, fake, fake_pair))
            metrics.update(self._update_student(batch, student, q_data))

        self._update_targets()
        for scheduler in self.schedulers:
            scheduler.step()
        self.step += 1
        return metrics

    # ------------------------------------------------------------------ stages
    def _chain(self, state: torch.Tensor, policy: nn.Module | None = None) -> torch.Tensor:
        """policy.sample(state) (the actor by default), compiled or not; the noise is drawn here, eagerly,
        so a compiled run draws the same random numbers as an uncompiled one."""
        policy = policy or self.actor
        noise = torch.randn(policy.noise_shape(state.shape[0]), device=state.device)
        if self._compiled_sample is None:
            return policy.sample(state, noise)
        return self._compiled_sample(policy, state, noise)

    def _sample_pairs(self, b: Batch) -> tuple[torch.Tensor, torch.Tensor]:
        """pi(s), pi(s_2) for D's two pairs (s_2: b.pair_obs, the successor s' or a neighbour) by one chain
        over [s; s_2] (rows are independent: the same as two chains of B)."""
        return self._chain(torch.cat([b.obs, b.pair_obs])).chunk(2)

    def _target_actions(self, next_obs: torch.Tensor) -> torch.Tensor:
        """a' of the critic's target: the policy that serves, the student's one pass or the EMA actor's chain."""
        return self.student.sample(next_obs) if self.student is not None else self._chain(next_obs, self.actor_target)

    def _student_pairs(self, b: Batch, with_graph: bool) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(z, mu(s, z) unclipped, mu(s_2, z_2) unclipped): one student pass over [s; s_2]."""
        noise = torch.randn(self.student.noise_shape(2 * b.obs.shape[0]), device=b.obs.device)
        with torch.set_grad_enabled(with_graph):
            raw, raw_pair = self.student.raw(torch.cat([b.obs, b.pair_obs]), noise).chunk(2)
        return noise[: b.obs.shape[0]], raw, raw_pair

    @torch.no_grad()
    def _teacher_actions(self, b: Batch, z: torch.Tensor) -> torch.Tensor:
        """What the student copies (`distill_sampler`): the teacher's chain from a^N = z (noise slot 0),
        the deterministic DDIM map or the training sampler with fresh noise at each step; or the
        teacher's served action drawn once for the state (b.served_act). z: [B, 1, A] -> [B, A]."""
        obs = b.obs
        if self.config.distill_sampler == "served":
            if b.served_act is None:
                raise ValueError("distill_sampler 'served' needs batches with served_act (ReplayBuffer.set_served)")
            return b.served_act
        if self.config.distill_sampler == "ddim":
            return self.actor.sample_ddim(obs, z[:, 0])
        noise = torch.randn(self.actor.noise_shape(obs.shape[0]), device=obs.device)
        noise[:, 0] = z[:, 0]
        return self.actor.sample(obs, noise)

    def _update_discriminator(self, b: Batch, fake: torch.Tensor, fake_pair: torch.Tensor) -> dict[str, torch.Tensor]:
        """Eq. 18 on stacked neighbour pairs: real (s, a, s_2, a_2), fake (s, pi(s), s_2, pi(s_2)), `disc_steps`
        times on this batch (a fresh gradient-penalty interpolation each time)."""
        cfg = self.config
        for _ in range(cfg.disc_steps):
            d_real = self.discriminator(b.obs, b.act, b.pair_obs, b.pair_act)
            d_fake = self.discriminator(b.obs, fake, b.pair_obs, fake_pair)
            penalty = losses.gradient_penalty(self.discriminator, b.obs, b.act, b.pair_obs, b.pair_act, fake, fake_pair)
            loss = losses.wgan_discriminator_loss(d_fake, d_real, penalty, cfg.gp_weight, b.mask)
            self.disc_opt.zero_grad(set_to_none=True)
            loss.backward()
            self.disc_opt.step()
        d_real_mean, d_fake_mean = losses.masked_mean(d_real, b.mask).detach(), losses.masked_mean(d_fake, b.mask).detach()
        return {"losses/disc_loss": loss.detach(), "disc/d_real": d_real_mean, "disc/d_fake": d_fake_mean,
                "disc/gap": d_real_mean - d_fake_mean,
                "losses/disc_adversarial": d_fake_mean - d_real_mean,  # Eq. 18 without the penalty
                "losses/disc_penalty": losses.masked_mean(penalty, b.mask).detach()}

    def _update_critic(self, b: Batch) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
        """Eq. 16 with a' from the target (EMA) actor, or from the student that serves; optional max-Q
        backup over sampled a'.
        Also returns Q_1(s, a), taken before the critic step, for alpha in Eq. 17."""
        cfg = self.config
        with torch.no_grad():
            if cfg.max_q_backup:
                n = cfg.backup_samples
                next_obs_rpt = b.next_obs.repeat_interleave(n, dim=0)
                next_q1, next_q2 = self.critic_target(next_obs_rpt, self._target_actions(next_obs_rpt))
                next_q1, next_q2 = next_q1.view(-1, n).amax(1), next_q2.view(-1, n).amax(1)
            else:
                next_q1, next_q2 = self.critic_target(b.next_obs, self._target_actions(b.next_obs))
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

    def actor_objective(self, b: Batch, fake: torch.Tensor | None, fake_pair: torch.Tensor | None,
                        q_data: torch.Tensor) -> tuple[torch.Tensor, dict[str, torch.Tensor], torch.Tensor]:
        """Eq. 17, to minimise: -alpha Q(s, pi(s)) - S_D + lambda * [D(s, pi(s)) / D(s, a)] * L_d.
        fake, fake_pair: pi(s), pi(s_2) with their graph through the chain, or None to sample them here;
        with actor_update edp they are not used (the actor's actions come from its BC pass).
        Returns (loss, its terms, the confidence weight per sample)."""
        cfg, spec = self.config, self.config.spec
        if cfg.actor_update == "edp":  # EDP: pi(s) is a^0 predicted from the noised data action (same pass as L_d)
            bc, fake = self.actor.bc_loss_and_estimate(b.obs, b.act)
            if spec.use_discriminator:
                fake_pair = self.actor.bc_loss_and_estimate(b.pair_obs, b.pair_act)[1]
        else:
            if fake is None and spec.use_discriminator:
                fake, fake_pair = self._sample_pairs(b)
            elif fake is None:
                fake = self._chain(b.obs)
            bc = self.actor.bc_loss(b.obs, b.act)
        weight = torch.ones_like(bc)
        score = None
        if spec.use_discriminator:
            d_fake = self.discriminator(b.obs, fake, b.pair_obs, fake_pair)
            score = losses.policy_score(d_fake, cfg.score_c)  # Eq. 15
            if spec.use_confidence:
                with torch.no_grad():
                    d_real = self.discriminator(b.obs, b.act, b.pair_obs, b.pair_act)
                weight = losses.confidence_weight(d_fake, d_real, b.mask, cfg.d_min, cfg.confidence_min,
                                                  cfg.confidence_max, cfg.confidence)  # Eq. 14
        q_pi, q_scale = self._q_term(b, fake, q_data)
        loss, terms = losses.actor_loss(q_pi, q_scale, score, weight, bc, cfg.lam, cfg.score_weight, b.mask,
                                        use_q=spec.use_q, eta=cfg.eta)
        terms["bc_unweighted"] = bc.mean()
        return loss, terms, weight

    def _update_actor(self, b: Batch, fake: torch.Tensor | None, fake_pair: torch.Tensor | None,
                      q_data: torch.Tensor) -> dict[str, torch.Tensor]:
        cfg = self.config
        loss, terms, weight = self.actor_objective(b, fake, fake_pair, q_data)
        metrics = {"losses/actor_loss": loss.detach(), "losses/bc_loss_unweighted": terms.pop("bc_unweighted").detach(),
                   "disc/confidence": weight.mean()}
        if cfg.spec.use_confidence:
            p10, p50, p90 = torch.quantile(weight.float(), weight.new_tensor([0.1, 0.5, 0.9], dtype=torch.float32))
            metrics.update({"disc/confidence_p10": p10, "disc/confidence_p50": p50, "disc/confidence_p90": p90})
        metrics.update({f"losses/{k}": v.detach() for k, v in terms.items()})
        metrics.update(self._step(self.actor, self.actor_opt, loss, "actor"))
        return metrics

    def _update_teacher(self, b: Batch, fake: torch.Tensor | None, fake_pair: torch.Tensor | None) -> dict[str, torch.Tensor]:
        """The student's teacher: Eq. 17 without its Q and S_D terms, lambda * [D(s, pi(s)) / D(s, a)] * L_d,
        the ratio read on the generator D judges (detached). No gradient passes through a chain."""
        cfg, spec = self.config, self.config.spec
        bc = self.actor.bc_loss(b.obs, b.act)
        weight = torch.ones_like(bc)
        if spec.use_confidence:
            with torch.no_grad():
                d_fake = self.discriminator(b.obs, fake.detach(), b.pair_obs, fake_pair.detach())
                d_real = self.discriminator(b.obs, b.act, b.pair_obs, b.pair_act)
            weight = losses.confidence_weight(d_fake, d_real, b.mask, cfg.d_min, cfg.confidence_min,
                                              cfg.confidence_max, cfg.confidence)  # Eq. 14
        loss, _ = losses.actor_loss(None, None, None, weight, bc, cfg.lam, 0.0, b.mask, use_q=False)
        metrics = {"losses/actor_loss": loss.detach(), "losses/bc_loss_unweighted": bc.mean().detach(),
                   "disc/confidence": weight.mean()}
        metrics.update(self._step(self.actor, self.actor_opt, loss, "actor"))
        return metrics

    def _update_student(self, b: Batch, student: tuple[torch.Tensor, torch.Tensor, torch.Tensor],
                        q_data: torch.Tensor) -> dict[str, torch.Tensor]:
        """mu minimises -eta alpha Q(s, mu(s, z)) - S_D(s, mu) + beta ||mu(s, z) - chain(s, z)||^2: Eq. 17
        with the teacher's chain from the same z in the place of the data (no gradient into the teacher)."""
        cfg, spec = self.config, self.config.spec
        z, raw, raw_pair = student
        distill = losses.distill_loss(raw, self._teacher_actions(b, z))
        action = raw.clamp(-1.0, 1.0)
        score = None
        if spec.use_discriminator and cfg.student_disc:
            score = losses.policy_score(self.discriminator(b.obs, action, b.pair_obs, raw_pair.clamp(-1.0, 1.0)),
                                        cfg.score_c)  # Eq. 15
        q_pi, q_scale = self._q_term(b, action, q_data)
        loss, terms = losses.actor_loss(q_pi, q_scale, score, torch.ones_like(distill), distill, cfg.distill_weight,
                                        cfg.score_weight, b.mask, use_q=spec.use_q, eta=cfg.eta)
        metrics = {"losses/student_loss": loss.detach(), "losses/student_distill": distill.mean().detach()}
        metrics.update({f"losses/student_{k}": v.detach() for k, v in terms.items() if k != "bc_loss"})
        metrics.update(self._step(self.student, self.student_opt, loss, "student"))
        return metrics

    def _q_term(self, b: Batch, action: torch.Tensor, q_data: torch.Tensor) -> tuple[torch.Tensor | None, torch.Tensor]:
        """(the Q of Eq. 17's term, the scale of its alpha): Q_1(s, pi(s)) over E|Q_1(s, a)| (paper), or
        official Diffusion-QL's one critic at random over the other's |Q(s, pi(s))| (the coin from torch's
        generator, the training stream's)."""
        cfg = self.config
        if not cfg.spec.use_q:
            return None, q_data
        if cfg.q_term == "diffusion_ql":
            q1_pi, q2_pi = self.critic(b.obs, action)
            return (q1_pi, q2_pi.detach()) if torch.rand(()).item() > 0.5 else (q2_pi, q1_pi.detach())
        return self.critic.q1_value(b.obs, action), q_data

    def _step(self, module: nn.Module, opt: torch.optim.Optimizer, loss: torch.Tensor, name: str) -> dict[str, torch.Tensor]:
        """Gradients of `loss` for `module` only (the critic's and D's of this loss are never used), clipped, applied."""
        params = list(module.parameters())
        for p, g in zip(params, torch.autograd.grad(loss, params, allow_unused=True)):
            p.grad = g
        metrics = {}
        if self.config.grad_clip > 0:
            metrics[f"grad/{name}_norm"] = nn.utils.clip_grad_norm_(params, self.config.grad_clip, foreach=True)
        opt.step()
        return metrics

    def actor_term_grad_norms(self, b: Batch) -> dict[str, float]:
        """The actor-gradient norm of each term of Eq. 17 on its own (alpha Q, S_D, weighted BC), as the
        term enters the loss (with lambda and the S_D weight). A diagnostic: no parameter changes. With a
        one-step student there is no such actor (its teacher learns by BC alone): empty."""
        cfg = self.config
        if self.student is not None:
            return {}
        with torch.no_grad():
            q_data = self.critic.q1_value(b.obs, b.act)
        _, terms, _ = self.actor_objective(b, None, None, q_data)
        parts = {"bc": cfg.lam * terms["bc_loss"]}
        if "q_loss" in terms:
            parts["q"] = terms["q_loss"]
        if "score" in terms:
            parts["score"] = -cfg.score_weight * terms["score"]
        params = [p for p in self.actor.parameters() if p.requires_grad]
        norms = {}
        for name, term in parts.items():
            grads = torch.autograd.grad(term, params, retain_graph=True, allow_unused=True)
            norms[f"grad/actor_{name}_term"] = float(torch.linalg.vector_norm(
                torch.stack([torch.linalg.vector_norm(g) for g in grads if g is not None])))
        return norms

    @torch.no_grad()
    def discriminator_auroc(self, b: Batch) -> dict[str, float]:
        """How well D tells real stacked pairs from generated ones on `b` (a fixed held-out batch):
        AUROC = P(D(real) > D(fake)), ties counted half. 0.5: D cannot tell them apart."""
        real = self.discriminator(b.obs, b.act, b.pair_obs, b.pair_act)[b.mask > 0]
        judged = self.student if self.student is not None and self.config.student_disc else self.actor
        fake, fake_pair = judged.sample(torch.cat([b.obs, b.pair_obs])).chunk(2)
        fake = self.discriminator(b.obs, fake, b.pair_obs, fake_pair)[b.mask > 0]
        return {"disc/auroc_heldout": auroc(real.float().cpu().numpy(), fake.float().cpu().numpy())}

    def _update_targets(self) -> None:
        """Soft critic targets every step; the EMA actor every `ema_every` steps, a copy before `ema_start`."""
        cfg = self.config
        soft_update(self.critic_target, self.critic, cfg.tau)
        if self.step % cfg.ema_every == 0:
            soft_update(self.actor_target, self.actor, 1.0 if self.step < cfg.ema_start else 1.0 - cfg.ema_decay)

    # ------------------------------------------------------------------ acting and state
    @property
    def served(self) -> nn.Module:
        """The policy that acts and exports: the one-step student where there is one, else the actor."""
        return self.student if self.student is not None else self.actor

    @torch.no_grad()
    def act(self, obs: torch.Tensor, candidates: int, noise: torch.Tensor | None = None,
            policy: nn.Module | None = None) -> torch.Tensor:
        """The served policy (or `policy`, the teacher say, served the same way). obs: [B, S] normalised;
        noise: [B, K, *policy.noise_shape(1)[1:]] or None -> [B, A] in [-1, 1]: K samples per state, one
        taken by `select_candidate`."""
        policy = self.served if policy is None else policy
        batch = obs.shape[0]
        obs_k = obs.repeat_interleave(candidates, dim=0)
        if noise is not None:
            noise = noise.reshape(batch * candidates, *noise.shape[2:])
        actions = policy.sample(obs_k, noise)
        if candidates == 1:
            return actions
        q = self.critic_target.q_min(obs_k, actions).view(batch, candidates)
        return select_candidate(q, actions.view(batch, candidates, -1))[0]

    def training_state(self) -> dict:
        """Everything needed to continue training bit for bit."""
        state = {"modules": self.state_dict(), "step": self.step,
                 "actor_opt": self.actor_opt.state_dict(), "critic_opt": self.critic_opt.state_dict(),
                 "schedulers": [s.state_dict() for s in self.schedulers]}
        if self.disc_opt is not None:
            state["disc_opt"] = self.disc_opt.state_dict()
        if self.student_opt is not None:
            state["student_opt"] = self.student_opt.state_dict()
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
        if self.student_opt is not None:
            self.student_opt.load_state_dict(state["student_opt"])


def select_candidate(q: torch.Tensor, actions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The one selection rule among K candidates, argmax over min(Q'_1, Q'_2): training evaluation,
    the export's torch reference and (in ONNX ops) its graph. q: [B, K]; actions: [B, K, A] ->
    (action [B, A], its q [B])."""
    idx = q.argmax(dim=1)
    rows = torch.arange(q.shape[0], device=q.device)
    return actions[rows, idx], q[rows, idx]
