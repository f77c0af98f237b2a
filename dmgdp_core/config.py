"""Typed training configuration, per-task presets and the algorithm variants (torch-free).

The resolved `TrainConfig` is serialised into every checkpoint (and later every exported
model), so a file always says how it was made.
"""

from __future__ import annotations

import dataclasses
import re
from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class AlgoSpec:
    """Which terms of Eq. 17 a variant keeps. All variants share one update code path."""

    policy: str  # "diffusion" (conditional DDPM), "vae" (Gaussian via a VAE), "mlp" (noise-fed generator)
    use_q: bool  # alpha * Q(s, pi(s)) in the actor objective
    use_discriminator: bool  # WGAN-GP discriminator (Eq. 18) and the score S_D (Eq. 15)
    use_confidence: bool  # per-sample confidence D(s, pi(s)) / D(s, a) on the BC loss (Eq. 14)
    description: str


ALGORITHMS: dict[str, AlgoSpec] = {
    "dmgdp": AlgoSpec("diffusion", True, True, True, "DMGDP, the paper's method (Eq. 16-18)"),
    "dql": AlgoSpec("diffusion", True, False, False, "Diffusion-QL: no discriminator terms"),
    "dmgdp-noconf": AlgoSpec("diffusion", True, True, False, "DMGDP without the confidence ratio (Table 3)"),
    "gaussian": AlgoSpec("vae", True, True, True, "DMGDP with a VAE (Gaussian) policy (Table 2)"),
    "td3bc-gan": AlgoSpec("mlp", True, True, True, "DMGDP with an MLP generator (Figure 1)"),
    "bc": AlgoSpec("diffusion", False, False, False, "diffusion behaviour cloning (Eq. 3 only)"),
}


PRECISIONS = ("fp32", "bf16")
SAMPLERS = ("literal", "posterior")  # the reverse step of schedule.VPSchedule
CONFIDENCE_FORMS = ("sample", "batch")
Q_TERMS = ("paper", "diffusion_ql")
ACTOR_UPDATES = ("chain", "edp")
DISC_PAIRS = ("successor", "neighbour")  # replay.ReplayBuffer
ACTORS = ("chain", "onestep")
FREEZABLE = ("teacher", "discriminator", "critic")  # what serves: the diffusion chain, or a one-step student distilled from it
DISTILL_SAMPLERS = ("ddim", "stochastic", "served")
RENAMED = {"eval_candidates": "candidates"}  # config keys of files written under an older name


@dataclass
class TrainConfig:
    """Everything that defines a training run. Defaults follow official Diffusion-QL where the paper is
    silent; where they differ, docs/results.md says what was measured."""

    # --- run ---
    dataset: str = "d4rlgen/halfcheetah/medium-v0"  # Minari id (MINARI_DATASETS_PATH) or a dataset folder
    algo: str = "dmgdp"  # one of ALGORITHMS
    seed: int = 0
    device: str = "cpu"
    threads: int = 1  # torch intra-op threads: side-by-side jobs (a sweep) share the cores best at 1
    # bf16: the update under torch.autocast(bfloat16); weights, optimiser state and losses stay float32
    precision: str = "fp32"
    # torch.compile over the actor's reverse chain (the part where it pays); its noise is drawn
    # eagerly, so a compiled run draws the same random numbers as an eager one
    compile: bool = False
    steps: int = 1_000_000  # gradient steps
    batch_size: int = 256

    # --- networks and the noise schedule ---
    hidden_dim: int = 256  # width of the 3-layer Mish MLPs (denoiser, critics)
    n_timesteps: int = 5  # N, reverse diffusion steps
    beta_min: float = 0.1  # VP schedule
    beta_max: float = 10.0
    disc_hidden: tuple[int, int] = (400, 300)  # discriminator widths
    # The reverse step (schedule.VPSchedule), shared by training, evaluation and the exported model:
    # "literal" is Eq. 10; "posterior" is DDPM's posterior with a^0 clipped to the action box
    # (official Diffusion-QL), which falls closer to the data's actions
    sampler: str = "posterior"

    # --- optimisation ---
    actor_lr: float = 3e-4
    critic_lr: float = 3e-4
    disc_lr: float = 3e-4  # D at the actor's pace: slower, D is fooled (D(fake) > D(real))
    # cosine decay of actor and critic lr over `steps`; off, since a cosine ending at the run's
    # length stops a short run's learning early
    lr_decay: bool = False
    grad_clip: float = 9.0  # max gradient norm of actor and critics; 0 disables
    discount: float = 0.99
    tau: float = 0.005  # soft target update of the critics (rho = 1 - tau in Alg. 1)
    ema_decay: float = 0.995  # target (EMA) actor
    ema_start: int = 1000  # before this step the target actor copies the actor
    ema_every: int = 5
    policy_delay: int = 1  # d: the actor is updated every d steps (Alg. 1: 2; official Diffusion-QL: 1)
    # The Q term of Eq. 17: "paper", -Q_1(s, pi(s)) / E|Q_1(s, a)| (alpha over the data's pairs, as
    # TD3+BC); "diffusion_ql", the official code's -Q_i(s, pi(s)) / E|Q_j(s, pi(s))|, i random, j the other
    q_term: str = "paper"
    # How pi(s) enters the actor's Q (and S_D) terms: "chain" back-propagates through the whole
    # N-step reverse chain (Diffusion-QL, the paper); "edp" is the action approximation of EDP (Kang
    # et al. 2023): a^0 predicted in one denoiser pass from the data action noised to a^i, the same
    # pass as the BC loss. The discriminator still trains on chain samples, and evaluation and the
    # exported model always sample the full chain.
    actor_update: str = "chain"
    # What serves. "chain": the diffusion actor's reverse chain (the paper). "onestep": a one-step
    # student mu(s, z) (policies.OneStepPolicy, as in Flow Q-Learning) takes the Q term, the critic's
    # target and, for dmgdp, the discriminator; the diffusion actor becomes its teacher, trained by its
    # (confidence-weighted) BC loss alone, so nothing back-propagates through a chain.
    actor: str = "chain"
    # beta: weight of the student's distillation loss ||mu(s, z) - chain(s, z)||^2 (mean over action dims)
    distill_weight: float = 1.0
    # what the student copies: the teacher's chain from the same z, "ddim" (deterministic, a map of z) or
    # "stochastic" (the training sampler with fresh noise at each step: the student learns its average);
    # or "served", the teacher as the chain model serves it, the best of `teacher_candidates` chain
    # samples by min(Q'_1, Q'_2), drawn once per training state when the run starts (a frozen teacher:
    # `dmgdp distill`), so that one pass learns what the critic's choice among K samples adds
    distill_sampler: str = "ddim"
    teacher_candidates: int = 50
    # dmgdp with a student: D judges the student's pairs and S_D enters the student's loss (the
    # teacher's confidence ratio then reads D on the student's actions); false: D judges the teacher's
    student_disc: bool = True
    # networks that keep the weights they start with: "teacher", "discriminator", "critic" (`dmgdp
    # distill` freezes the teacher and D of a finished checkpoint and trains a student beside them)
    frozen: tuple[str, ...] = ()
    # the sha256 of the checkpoint whose networks this run started from ("": trained from scratch)
    init_sha256: str = ""
    max_q_backup: bool = False  # antmaze: target from the max over `backup_samples` actions
    backup_samples: int = 10
    reward_scale: float = 1.0  # r <- (r + reward_shift) * reward_scale (antmaze: shift -0.5, scale 4)
    reward_shift: float = 0.0

    # --- DMGDP terms ---
    lam: float = 1.0  # lambda: weight of the BC / diffusion loss in Eq. 17
    eta: float = 1.0  # Diffusion-QL's eta: weight of the Q term (its per-task presets set this, not lam)
    # mu, the WGAN-GP gradient penalty (Eq. 18): through D's Sigmoid the adversarial gradient is
    # scaled by at most 0.25 and the penalty is not, so WGAN-GP's 10 would stop D learning
    gp_weight: float = 1.0
    # weight of S_D in Eq. 17: at 1 the actor fools D; small, S_D stays a regulariser
    score_weight: float = 0.1
    # c in S_D = -log(c - D) (Eq. 15; the paper gives no value): the slope 1 / (c - D) is at most
    # 1 / (c - 1), so c = 2 keeps it at the scale of the normalised Q term
    score_c: float = 2.0
    disc_steps: int = 1  # D updates per iteration on the iteration's batch (WGAN-GP uses 5)
    # The second pair of D's stacked input (Prop. 3: a neighbouring pair): "successor", (s', a'), the
    # data's next step; "neighbour", the nearest data state of another episode and its action, which
    # carry no dynamics about a (replay.neighbour_rows)
    disc_pair: str = "successor"
    d_min: float = 1e-3  # D(s, a) floor in the confidence ratio's denominator
    # Eq. 14: "sample", the paper's per-sample ratio, or "batch", a ratio of batch means (public code),
    # kept in [confidence_min, confidence_max]: a D that wins cannot switch the BC term off, one that
    # is fooled cannot more than double it
    confidence: str = "batch"
    confidence_min: float = 0.5
    confidence_max: float = 2.0

    # --- evaluation, logging, checkpoints ---
    eval_every: int = 50_000  # 0 disables periodic evaluation
    eval_episodes: int = 10
    # K: actions sampled per served action, the one of highest min(Q'_1, Q'_2) taken
    # (agent.select_candidate). Training evaluation, `dmgdp eval` and `dmgdp export` read it here.
    # Unset: 50 for the chain (Diffusion-QL's), 1 for a one-step student (one pass, no critic).
    candidates: int | None = None
    log_every: int = 1_000
    checkpoint_every: int = 10_000

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):  # integer fields take integers only (1.0 from YAML is 1; 1.9 is refused)
            value = getattr(self, f.name)
            if f.type in ("int", "int | None") and value is not None and not isinstance(value, bool):
                if isinstance(value, float) and value.is_integer():
                    setattr(self, f.name, int(value))
                elif not isinstance(value, int):
                    raise ValueError(f"{f.name} must be an integer, got {value!r}")
        if self.candidates is None:
            self.candidates = 1 if self.actor == "onestep" else 50
        if self.precision not in PRECISIONS:
            raise ValueError(f"unknown precision {self.precision!r}; choose one of {PRECISIONS}")
        if self.sampler not in SAMPLERS:
            raise ValueError(f"unknown sampler {self.sampler!r}; choose one of {SAMPLERS}")
        if self.algo not in ALGORITHMS:
            raise ValueError(f"unknown algo {self.algo!r}; choose one of {sorted(ALGORITHMS)}")
        positive = ("steps", "batch_size", "hidden_dim", "n_timesteps", "policy_delay", "disc_steps",
                    "ema_every", "backup_samples", "candidates", "teacher_candidates", "log_every",
                    "checkpoint_every", "threads")
        for name in positive:
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {self.__dict__[name]!r}")
        if not 0.0 <= self.discount <= 1.0:
            raise ValueError(f"discount must be in [0, 1], got {self.discount=}")
        if not 0.0 < self.tau <= 1.0 or not 0.0 <= self.ema_decay < 1.0:
            raise ValueError(f"need 0 < tau <= 1 and 0 <= ema_decay < 1, got {self.tau=}, {self.ema_decay=}")
        if self.score_c <= 1.0:
            raise ValueError(f"score_c must be > 1 so that -log(c - D) stays finite for D in (0, 1), got {self.score_c=}")
        if not 0.0 < self.d_min < 1.0 or not 0.0 <= self.confidence_min <= self.confidence_max:
            raise ValueError(f"need 0 < d_min < 1 and 0 <= confidence_min <= confidence_max, got {self.d_min=}, "
                             f"{self.confidence_min=}, {self.confidence_max=}")
        if self.q_term not in Q_TERMS:
            raise ValueError(f"unknown q_term {self.q_term!r}; choose one of {Q_TERMS}")
        if self.actor_update not in ACTOR_UPDATES:
            raise ValueError(f"unknown actor_update {self.actor_update!r}; choose one of {ACTOR_UPDATES}")
        if self.actor_update == "edp" and self.spec.policy != "diffusion":
            raise ValueError(f"actor_update 'edp' needs a diffusion policy; {self.algo!r} has a {self.spec.policy!r} policy")
        if self.actor not in ACTORS:
            raise ValueError(f"unknown actor {self.actor!r}; choose one of {ACTORS}")
        if self.actor == "onestep" and (self.spec.policy != "diffusion" or self.actor_update != "chain"):
            raise ValueError(f"actor 'onestep' needs a diffusion teacher and actor_update 'chain'; {self.algo!r} has a "
                             f"{self.spec.policy!r} policy, actor_update {self.actor_update!r}")
        self.frozen = tuple(str(name) for name in self.frozen)
        if not set(self.frozen) <= set(FREEZABLE) or (self.frozen and self.actor != "onestep"):
            raise ValueError(f"frozen takes {FREEZABLE} with actor 'onestep' (something must learn), got "
                             f"{self.frozen!r} with actor {self.actor!r}")
        if self.distill_sampler not in DISTILL_SAMPLERS:
            raise ValueError(f"unknown distill_sampler {self.distill_sampler!r}; choose one of {DISTILL_SAMPLERS}")
        if self.distill_sampler == "served" and "teacher" not in self.frozen:
            raise ValueError("distill_sampler 'served' draws the teacher's served actions once, so it needs a frozen "
                             "teacher (frozen=teacher, as `dmgdp distill` sets)")
        if not self.distill_weight >= 0.0:
            raise ValueError(f"distill_weight must be >= 0, got {self.distill_weight=}")
        if self.disc_pair not in DISC_PAIRS:
            raise ValueError(f"unknown disc_pair {self.disc_pair!r}; choose one of {DISC_PAIRS}")
        if self.confidence not in CONFIDENCE_FORMS:
            raise ValueError(f"unknown confidence {self.confidence!r}; choose one of {CONFIDENCE_FORMS}")
        self.disc_hidden = tuple(int(w) for w in self.disc_hidden)

    @property
    def spec(self) -> AlgoSpec:
        return ALGORITHMS[self.algo]

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> "TrainConfig":
        values = {RENAMED.get(k, k): v for k, v in values.items()}
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ValueError(f"unknown config keys {unknown}")
        return cls(**values)

    @classmethod
    def for_task(cls, dataset: str, algo: str = "dmgdp", **overrides: Any) -> "TrainConfig":
        """Defaults, then the task's preset (TASK_PRESETS, Diffusion-QL's per-task table), then explicit overrides."""
        values: dict[str, Any] = {"dataset": dataset, "algo": algo}
        values.update(task_preset(dataset))
        values.update(overrides)
        return cls.from_dict(values)


# Per-task hyperparameters of the base method (Diffusion-QL): its eta weighs the Q term
# (actor_loss = bc_loss + eta * q_loss), so the presets set eta, and lambda keeps the paper's role.
TASK_PRESETS: dict[tuple[str, str], dict[str, Any]] = {
    ("halfcheetah", "medium"): dict(eta=1.0, grad_clip=9.0),
    ("halfcheetah", "medium-replay"): dict(eta=1.0, grad_clip=2.0),
    ("halfcheetah", "medium-expert"): dict(eta=1.0, grad_clip=7.0),
    ("hopper", "medium"): dict(eta=1.0, grad_clip=9.0),
    ("hopper", "medium-replay"): dict(eta=1.0, grad_clip=4.0),
    ("hopper", "medium-expert"): dict(eta=1.0, grad_clip=5.0),
    ("walker2d", "medium"): dict(eta=1.0, grad_clip=1.0),
    ("walker2d", "medium-replay"): dict(eta=1.0, grad_clip=4.0),
    ("walker2d", "medium-expert"): dict(eta=1.0, grad_clip=5.0),
}
_ANTMAZE = dict(reward_scale=4.0, reward_shift=-0.5, lr_decay=False)
TASK_PRESETS.update({
    ("antmaze", "umaze"): dict(_ANTMAZE, eta=0.5, grad_clip=2.0, max_q_backup=False),
    ("antmaze", "umaze-diverse"): dict(_ANTMAZE, eta=2.0, grad_clip=3.0, max_q_backup=True),
    ("antmaze", "medium-play"): dict(_ANTMAZE, eta=2.0, grad_clip=2.0, max_q_backup=True, actor_lr=1e-3, critic_lr=1e-3),
    ("antmaze", "medium-diverse"): dict(_ANTMAZE, eta=3.0, grad_clip=1.0, max_q_backup=True),
    ("antmaze", "large-play"): dict(_ANTMAZE, eta=4.5, grad_clip=10.0, max_q_backup=True),
    ("antmaze", "large-diverse"): dict(_ANTMAZE, eta=3.5, grad_clip=7.0, max_q_backup=True),
})

_ENVS = ("halfcheetah", "hopper", "walker2d", "antmaze")
_LEVELS = sorted({level for _, level in TASK_PRESETS}, key=len, reverse=True)


def parse_task(dataset: str) -> tuple[str, str] | None:
    """('halfcheetah', 'medium-replay') from ids like d4rlgen/halfcheetah/medium-replay-v0 or
    halfcheetah-medium-replay-v2; None when the id names no known task."""
    name = dataset.lower().replace("_", "-")
    env = next((e for e in _ENVS if e in name), None)
    if env is None:
        return None
    rest = name.split(env, 1)[1]
    rest = re.sub(r"-v\d+$", "", rest.strip("/-")).replace("/", "-")
    level = next((lv for lv in _LEVELS if rest == lv or rest.startswith(lv + "-")), None)
    return (env, level) if level else None


def task_preset(dataset: str) -> dict[str, Any]:
    task = parse_task(dataset)
    return dict(TASK_PRESETS.get(task, {})) if task else {}


def parse_overrides(pairs: list[str]) -> dict[str, Any]:
    """`key=value` strings from the command line, typed by the TrainConfig field they name."""
    fields = {f.name: f for f in dataclasses.fields(TrainConfig)}
    out: dict[str, Any] = {}
    for pair in pairs:
        key, sep, raw = pair.partition("=")
        if not sep or key not in fields:
            raise ValueError(f"bad override {pair!r}: expected key=value with key in {sorted(fields)}")
        default = getattr(TrainConfig, key, None)
        if default is None and "int" in str(fields[key].type):  # an optional integer (candidates)
            default = 0
        out[key] = _parse_value(raw, default, key)
    return out


def _parse_value(raw: str, default: Any, key: str) -> Any:
    try:
        if isinstance(default, bool):
            if raw.lower() not in ("true", "false", "1", "0"):
                raise ValueError(raw)
            return raw.lower() in ("true", "1")
        if isinstance(default, int):
            number = float(raw)  # 1e5 and 100000 alike; 1.9 is no integer
            if not number.is_integer():
                raise ValueError(raw)
            return int(number)
        if isinstance(default, float):
            return float(raw)
        if isinstance(default, tuple) and key == "disc_hidden":
            return tuple(int(v) for v in raw.split(","))
        if isinstance(default, tuple):
            return tuple(v.strip() for v in raw.split(",") if v.strip())
    except ValueError:
        raise ValueError(f"bad value for {key}: {raw!r} (expected {type(default).__name__})") from None
    return raw
