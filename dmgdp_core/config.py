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


@dataclass
class TrainConfig:
    """Everything that defines a training run. Defaults follow official Diffusion-QL (README, "dql against official Diffusion-QL")."""

    # --- run ---
    dataset: str = "d4rlgen/halfcheetah/medium-v0"  # Minari id (MINARI_DATASETS_PATH) or a dataset folder
    algo: str = "dmgdp"  # one of ALGORITHMS
    seed: int = 0
    device: str = "cpu"
    # torch intra-op threads: 1 by default, so that side-by-side jobs (a sweep) share the cores well;
    # what more threads buy is measured in the README, "Training speed and bf16".
    threads: int = 1
    # fp32, or bf16: the update under torch.autocast(bfloat16), so matmuls run in bfloat16 (AMX tiles
    # on this CPU, tensor cores on a GPU) while weights, optimiser state and losses stay float32.
    precision: str = "fp32"
    # torch.compile (inductor) over the actor's reverse chain, the one part where it paid here:
    # 1.2x on the chain's forward + backward, 0.9x on a plain MLP (reports/compile-cpu-small). The
    # chain's noise is drawn eagerly, so a compiled run draws the same random numbers as an eager one.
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
    # "literal" is Eq. 10 with sigma_i = sqrt(beta_i); "posterior" is DDPM's posterior with a^0
    # clipped to the action box (official Diffusion-QL). The same bc weights sampled both ways scored
    # higher and fell closer to each state's data action with "posterior" (reports/samplers-bc).
    sampler: str = "posterior"

    # --- optimisation ---
    actor_lr: float = 3e-4
    critic_lr: float = 3e-4
    # D at the actor's pace (the public code's 3e-5 left D(fake) above D(real) with the paper's
    # other terms; reports/tuning-cpu-small, tuning rounds 1-3)
    disc_lr: float = 3e-4
    # Cosine decay of actor and critic lr over `steps`, or constant: constant scored higher for both
    # algorithms (+12 and +17 on halfcheetah-medium, reports/tuning-3-cpu-small). A cosine whose
    # T_max is the run length stops learning over a short run's last quarter.
    lr_decay: bool = False
    grad_clip: float = 9.0  # max gradient norm of actor and critics; 0 disables
    discount: float = 0.99
    tau: float = 0.005  # soft target update of the critics (rho = 1 - tau in Alg. 1)
    ema_decay: float = 0.995  # target (EMA) actor
    ema_start: int = 1000  # before this step the target actor copies the actor
    ema_every: int = 5
    # d: actor updated every d steps (Alg. 1 uses 2); official Diffusion-QL updates it every step,
    # which gained 5-7 points for both algorithms at equal steps (reports/tuning-cpu-small)
    policy_delay: int = 1
    # The Q term of Eq. 17: "paper", -Q_1(s, pi(s)) / E|Q_1(s, a)| (alpha over the data's pairs, as
    # TD3+BC); "diffusion_ql", the official code's -Q_i(s, pi(s)) / E|Q_j(s, pi(s))|, i random, j the other
    q_term: str = "paper"
    # How pi(s) enters the actor's Q (and S_D) terms: "chain" back-propagates through the whole
    # N-step reverse chain (Diffusion-QL, the paper); "edp" is the action approximation of EDP (Kang
    # et al. 2023): a^0 predicted in one denoiser pass from the data action noised to a^i, the same
    # pass as the BC loss. The discriminator still trains on chain samples, and evaluation and the
    # exported model always sample the full chain.
    actor_update: str = "chain"
    max_q_backup: bool = False  # antmaze: target from the max over `backup_samples` actions
    backup_samples: int = 10
    reward_scale: float = 1.0  # r <- (r + reward_shift) * reward_scale (antmaze: shift -0.5, scale 4)
    reward_shift: float = 0.0

    # --- DMGDP terms ---
    lam: float = 1.0  # lambda: weight of the BC / diffusion loss in Eq. 17
    eta: float = 1.0  # Diffusion-QL's eta: weight of the Q term (its per-task presets set this, not lam)
    # mu, WGAN-GP gradient penalty (Eq. 18): 10 in WGAN-GP, 0.5 in the public code. Through D's Sigmoid
    # the adversarial gradient is scaled by at most 0.25 and the penalty is not: 1 keeps D learning.
    gp_weight: float = 1.0
    # weight of S_D in Eq. 17: 1 in the paper (the actor then fooled D, D(fake) > D(real)), 0.01 in
    # the public code (D won, the ratio switched BC off); 0.1 keeps S_D a regulariser
    score_weight: float = 0.1
    # c in S_D = -log(c - D) (Eq. 15; the paper gives no value). dS_D/dD = 1 / (c - D) is at most
    # 1 / (c - 1): with c = 1.01 that is 100, the score's gradient swamped alpha * Q, the actor fooled
    # D (D(fake) > D(real) throughout) and halfcheetah-medium collapsed to a score of -0.5 at 25k steps
    # (the model card). c = 2 bounds it by 1, the scale of the normalised Q term.
    score_c: float = 2.0
    disc_steps: int = 1  # D updates per iteration on the iteration's batch (WGAN-GP uses 5)
    # The second pair of D's stacked input (Prop. 3: a neighbouring pair, ||s - s_n|| <= delta).
    # "successor": (s', a'), the data's next step. D then judges a by inverse dynamics from (s, s') and
    # S_D pulls pi(s) towards the logged action, a second BC (reports/disc-probe). "neighbour": the
    # nearest data state from another episode and its action, which carry no dynamics about a, and are
    # nearer (halfcheetah-medium, normalised: median |s - s_n| 0.90 against |s - s'| 4.65).
    disc_pair: str = "successor"
    d_min: float = 1e-3  # D(s, a) floor in the confidence ratio's denominator
    # Eq. 14: "sample", the paper's per-sample ratio, or "batch", a ratio of batch means (public code).
    # Bounded to [0.5, 2]: a D that wins cannot switch the BC term off, one that is fooled cannot
    # more than double it (reports/tuning-3-cpu-small: the ratio sat at its floor; read its notes).
    confidence: str = "batch"
    confidence_min: float = 0.5
    confidence_max: float = 2.0

    # --- evaluation, logging, checkpoints ---
    eval_every: int = 50_000  # 0 disables periodic evaluation
    eval_episodes: int = 10
    eval_candidates: int = 50  # K actions sampled, one picked by softmax over min-Q (Diffusion-QL)
    log_every: int = 1_000
    checkpoint_every: int = 10_000

    def __post_init__(self) -> None:
        if self.precision not in PRECISIONS:
            raise ValueError(f"unknown precision {self.precision!r}; choose one of {PRECISIONS}")
        if self.sampler not in SAMPLERS:
            raise ValueError(f"unknown sampler {self.sampler!r}; choose one of {SAMPLERS}")
        if self.algo not in ALGORITHMS:
            raise ValueError(f"unknown algo {self.algo!r}; choose one of {sorted(ALGORITHMS)}")
        positive = ("steps", "batch_size", "hidden_dim", "n_timesteps", "policy_delay", "disc_steps",
                    "ema_every", "backup_samples", "eval_candidates", "log_every",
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
        out[key] = _parse_value(raw, default, key)
    return out


def _parse_value(raw: str, default: Any, key: str) -> Any:
    try:
        if isinstance(default, bool):
            if raw.lower() not in ("true", "false", "1", "0"):
                raise ValueError(raw)
            return raw.lower() in ("true", "1")
        if isinstance(default, int):
            return int(float(raw)) if re.fullmatch(r"[\d.e+]+", raw) else int(raw)
        if isinstance(default, float):
            return float(raw)
        if isinstance(default, tuple):
            return tuple(int(v) for v in raw.split(","))
    except ValueError:
        raise ValueError(f"bad value for {key}: {raw!r} (expected {type(default).__name__})") from None
    return raw
