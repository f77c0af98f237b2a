"""Network bodies: the Mish activation (a native kernel with a torch fallback), the MLP the critics
and ablation actors share, the denoiser with its time embedding, the twin critic, the stacked
discriminator."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from .native import mish_library


def _native_forward(lib, x: torch.Tensor) -> torch.Tensor:
    """mish(x) by the C kernel of `native/` for x's dtype (float32 or bfloat16)."""
    x, y = x.contiguous(), torch.empty_like(x)
    (lib.mish_forward_bf16 if x.dtype == torch.bfloat16 else lib.mish_forward)(x.data_ptr(), y.data_ptr(), x.numel())
    return y


def _native_backward(lib, x: torch.Tensor, grad: torch.Tensor) -> torch.Tensor:
    """grad * mish'(x) by the C kernel (it recomputes e^x from x)."""
    x, grad = x.contiguous(), grad.to(x.dtype).contiguous()
    out = torch.empty_like(x)
    (lib.mish_backward_bf16 if x.dtype == torch.bfloat16 else lib.mish_backward)(
        x.data_ptr(), grad.data_ptr(), out.data_ptr(), x.numel())
    return out


class _MishFunction(torch.autograd.Function):
    """mish(x) = x tanh(softplus(x)), its derivative written out.

    aten::mish and its backward were about 40 % of a training step on this CPU (300 us per
    256 x 256 call, slower than the matmul before it). On CPU float32 and bfloat16 tensors the fused
    C kernels of `native/` do each direction in one pass; elsewhere (CUDA, other dtypes, no compiler)
    the exp-form below runs, about a quarter of aten's cost on the CPU. With n = e^x (e^x + 2):
    tanh(softplus(x)) = n / (n + 2), and
    mish'(x) = tanh(softplus(x)) + x sigmoid(x) (1 - tanh(softplus(x))^2).
    Only once differentiable: no second derivative goes through a Mish (the gradient penalty
    differentiates the discriminator, which has none).
    """

    @staticmethod
    def forward(ctx, x: torch.Tensor) -> torch.Tensor:
        lib = mish_library() if x.device.type == "cpu" and x.dtype in _NATIVE_DTYPES else None
        ctx.native = lib is not None
        if lib is None:
            xf = x.float()  # bfloat16 / float16 in, float32 inside: one rounding, as in the C kernel
            e = xf.clamp(max=20.0).exp_()  # for x > 20, tanh(softplus(x)) is 1.0 in float32
            n = e.mul_(e + 2.0)
            tanh_softplus = n.div_(n + 2.0)
            ctx.save_for_backward(xf, tanh_softplus)
            return (xf * tanh_softplus).to(x.dtype)
        # Only x is kept: the backward recomputes e^x, cheaper than writing and reading a second array.
        ctx.save_for_backward(x)
        return _native_forward(lib, x)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad: torch.Tensor) -> torch.Tensor:
        if not ctx.native:
            x, tsp = ctx.saved_tensors
            x_sigmoid = torch.sigmoid(x).mul_(x)
            slope = torch.addcmul(torch.ones_like(tsp), tsp, tsp, value=-1.0).mul_(x_sigmoid).add_(tsp)
            return slope.mul_(grad).to(grad.dtype)
        (x,) = ctx.saved_tensors
        return _native_backward(mish_library(), x, grad)


_NATIVE_DTYPES = (torch.float32, torch.bfloat16)


# Under torch.compile the C kernels run as custom ops, opaque to inductor, so that the compiled graph
# keeps them: inductor's own Mish was slower than the C kernel here (reports/compile-cpu-small).
@torch.library.custom_op("dmgdp::mish", mutates_args=())
def _mish_op(x: torch.Tensor) -> torch.Tensor:
    return _native_forward(mish_library(), x)


@torch.library.custom_op("dmgdp::mish_backward", mutates_args=())
def _mish_backward_op(x: torch.Tensor, grad: torch.Tensor) -> torch.Tensor:
    return _native_backward(mish_library(), x, grad)


_mish_op.register_fake(lambda x: torch.empty_like(x))
_mish_backward_op.register_fake(lambda x, grad: torch.empty_like(x))
_mish_op.register_autograd(lambda ctx, grad: _mish_backward_op(ctx.saved_tensors[0], grad),
                           setup_context=lambda ctx, inputs, output: ctx.save_for_backward(inputs[0]))


def mish(x: torch.Tensor) -> torch.Tensor:
    if torch.compiler.is_compiling():
        native = x.device.type == "cpu" and x.dtype in _NATIVE_DTYPES and mish_library() is not None
        return _mish_op(x) if native else F.mish(x)
    return _MishFunction.apply(x)


class Mish(nn.Module):
    """Drop-in for nn.Mish (no parameters, so checkpoints are unchanged) with the faster kernel above."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return mish(x)


def mlp(in_dim: int, hidden: int, out_dim: int, layers: int = 3) -> nn.Sequential:
    """`layers` x (Linear hidden, Mish) -> Linear out: the Diffusion-QL body."""
    mods: list[nn.Module] = []
    width = in_dim
    for _ in range(layers):
        mods += [nn.Linear(width, hidden), Mish()]
        width = hidden
    mods.append(nn.Linear(width, out_dim))
    return nn.Sequential(*mods)


class SinusoidalEmbedding(nn.Module):
    """Transformer-style embedding of the diffusion step i. i: [B] -> [B, dim]."""

    def __init__(self, dim: int = 16):
        super().__init__()
        half = dim // 2
        freqs = torch.exp(-math.log(10000.0) * torch.arange(half, dtype=torch.float32) / (half - 1))
        self.register_buffer("freqs", freqs, persistent=False)

    def forward(self, i: torch.Tensor) -> torch.Tensor:
        angles = i.float()[:, None] * self.freqs[None, :]
        return torch.cat([angles.sin(), angles.cos()], dim=-1)


class Denoiser(nn.Module):
    """eps_theta(a^i, s, i): time embedding 16 -> 32 -> Mish -> 16; [a^i, t_emb, s] -> 3 x 256 Mish -> A.

    The first layer W [a; t; s] + b is evaluated as W_a a + (W_t t + W_s s + b): along a reverse
    chain the state term is the same at every step and the time term is one row per step, so
    `sample` computes them once (`state_term`, `time_terms`) and each step only multiplies W_a a.
    """

    def __init__(self, obs_dim: int, act_dim: int, hidden: int = 256, t_dim: int = 16):
        super().__init__()
        self.act_dim, self.t_dim = act_dim, t_dim
        self.time_mlp = nn.Sequential(SinusoidalEmbedding(t_dim), nn.Linear(t_dim, 2 * t_dim), Mish(),
                                      nn.Linear(2 * t_dim, t_dim))
        self.body = mlp(act_dim + t_dim + obs_dim, hidden, act_dim)

    def _first_layer_blocks(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        w = self.body[0].weight
        a, t = self.act_dim, self.t_dim
        return w[:, :a], w[:, a:a + t], w[:, a + t:]

    def state_term(self, state: torch.Tensor) -> torch.Tensor:
        """W_s s + b, [B, S] -> [B, H]."""
        return F.linear(state, self._first_layer_blocks()[2], self.body[0].bias)

    def time_terms(self, steps: torch.Tensor) -> torch.Tensor:
        """W_t t_emb(i) for each step index, [M] -> [M, H]."""
        return F.linear(self.time_mlp(steps), self._first_layer_blocks()[1])

    def forward_terms(self, a_i: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        """a_i: [B, A]; cond = time term + state term, [B, H] or broadcastable -> predicted noise [B, A]."""
        hidden = torch.addmm(cond, a_i, self._first_layer_blocks()[0].t())
        return self.body[2:](mish(hidden))

    def forward(self, a_i: torch.Tensor, i: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        """a_i: [B, A], i: [B] (step index 1..N), state: [B, S] -> predicted noise [B, A]."""
        return self.forward_terms(a_i, self.time_terms(i) + self.state_term(state))


class TwinCritic(nn.Module):
    """Q_1, Q_2 (s, a): two independent 3 x 256 Mish MLPs."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: int = 256):
        super().__init__()
        self.q1 = mlp(obs_dim + act_dim, hidden, 1)
        self.q2 = mlp(obs_dim + act_dim, hidden, 1)

    def forward(self, state: torch.Tensor, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """[B, S], [B, A] -> ([B], [B])."""
        x = torch.cat([state, action], dim=-1)
        return self.q1(x).squeeze(-1), self.q2(x).squeeze(-1)

    def q1_value(self, state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Q_1 alone, [B]: the actor's objective needs only the first critic."""
        return self.q1(torch.cat([state, action], dim=-1)).squeeze(-1)

    def q_min(self, state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return torch.minimum(*self(state, action))


class StackedDiscriminator(nn.Module):
    """D_neb(s, a, s', a') in (0, 1): the discriminator on a neighbouring pair (Prop. 3).

    D ends with a Sigmoid, as in the authors' public code, so that the confidence ratio (Eq. 14)
    and the score -log(c - D) (Eq. 15) are defined; the WGAN-GP loss (Eq. 18) is applied to
    this bounded output. LeakyReLU(0.01) hidden layers keep gradients alive for the generator.
    """

    def __init__(self, obs_dim: int, act_dim: int, hidden: tuple[int, int] = (400, 300)):
        super().__init__()
        self.act_dim = act_dim
        self.obs_dim = obs_dim
        self.net = nn.Sequential(
            nn.Linear(2 * (obs_dim + act_dim), hidden[0]), nn.LeakyReLU(0.01),
            nn.Linear(hidden[0], hidden[1]), nn.LeakyReLU(0.01),
            nn.Linear(hidden[1], 1), nn.Sigmoid(),
        )

    def forward(self, state: torch.Tensor, action: torch.Tensor, next_state: torch.Tensor,
                next_action: torch.Tensor) -> torch.Tensor:
        """[B, S], [B, A], [B, S], [B, A] -> D [B]."""
        return self.net(torch.cat([state, action, next_state, next_action], dim=-1)).squeeze(-1)
