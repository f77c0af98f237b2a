"""Issue 14, item 1: does torch.compile (inductor, CPU) speed up the networks' forward + backward here?

Four forms of the same computation, timed in alternating rounds of one run (median of the rounds),
one thread, batch 256, HalfCheetah shapes (obs 17, act 6):
  eager-native     this project's eager path: the C Mish kernel of dmgdp_core/native (autograd.Function)
  eager-aten       eager with torch's nn.Mish
  compiled-aten    torch.compile(default inductor) with nn.Mish: inductor generates the Mish code itself
  compiled-native  torch.compile with the C kernel registered as torch.library.custom_op (with its backward)
on two blocks: the critic MLP (3 x 256 Mish) and the actor's 5-step reverse chain (sample + backward).

    .venv/bin/python reports/compile-cpu-small/compile_bench.py
"""

from __future__ import annotations

import json
import statistics
import sys
import time
from pathlib import Path

import torch
from torch import nn

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
from dmgdp_core import networks  # noqa: E402
from dmgdp_core.native import mish_library  # noqa: E402
from dmgdp_core.policies import DiffusionPolicy  # noqa: E402

torch.set_num_threads(1)
LIB = mish_library()


@torch.library.custom_op("dmgdp_bench::mish", mutates_args=())
def mish_op(x: torch.Tensor) -> torch.Tensor:
    x, y = x.contiguous(), torch.empty_like(x)
    LIB.mish_forward(x.data_ptr(), y.data_ptr(), x.numel())
    return y


@mish_op.register_fake
def _(x):
    return torch.empty_like(x)


@torch.library.custom_op("dmgdp_bench::mish_backward", mutates_args=())
def mish_backward_op(x: torch.Tensor, grad: torch.Tensor) -> torch.Tensor:
    x, grad, out = x.contiguous(), grad.contiguous(), torch.empty_like(x)
    LIB.mish_backward(x.data_ptr(), grad.data_ptr(), out.data_ptr(), x.numel())
    return out


@mish_backward_op.register_fake
def _(x, grad):
    return torch.empty_like(x)


mish_op.register_autograd(lambda ctx, grad: mish_backward_op(ctx.saved_tensors[0], grad),
                          setup_context=lambda ctx, inputs, output: ctx.save_for_backward(inputs[0]))

MISH = {"native": networks.mish, "aten": torch.nn.functional.mish, "custom_op": mish_op}


def with_mish(kind: str):
    """Point the networks module's Mish at one implementation (both the Mish modules and the chain use it)."""
    networks.mish = MISH[kind]
    networks.Mish.forward = lambda self, x: networks.mish(x)


def critic_block(kind: str):
    """The critic's 3 x 256 Mish MLP on [s, a]: (function, its input)."""
    torch.manual_seed(0)
    return networks.mlp(23, 256, 1), (torch.randn(256, 23),)


def chain_block(kind: str):
    """The actor's 5-step reverse chain (posterior sampler) with fixed noise: (function, its inputs)."""
    torch.manual_seed(0)
    policy = DiffusionPolicy(17, 6, sampler="posterior")
    return policy.sample, (torch.randn(256, 17), torch.randn(policy.noise_shape(256)))


def forms(block):
    """Each form's step (forward + backward of the summed output) and its first call's time (compile)."""
    out = {}
    for name, kind, compiled in (("eager-native", "native", False), ("eager-aten", "aten", False),
                                 ("compiled-aten", "aten", True), ("compiled-native", "custom_op", True)):
        fn, args = block(kind)
        fn = torch.compile(fn) if compiled else fn

        def step(fn=fn, args=args, kind=kind):
            with_mish(kind)  # the Mish is looked up at call time: set it for this form
            fn(*args).sum().backward()

        start = time.perf_counter()
        step()
        out[name] = (step, time.perf_counter() - start)
    with_mish("native")
    return out


def timed(step, n: int) -> float:
    for _ in range(3):
        step()
    start = time.perf_counter()
    for _ in range(n):
        step()
    return n / (time.perf_counter() - start)


def main(rounds: int = 5, n: int = 40) -> dict:
    result = {}
    for block_name, block in (("critic_mlp", critic_block), ("reverse_chain_5", chain_block)):
        steps = forms(block)
        rates = {name: [] for name in steps}
        for _ in range(rounds):
            for name, (step, _) in steps.items():
                rates[name].append(timed(step, n))
        medians = {name: statistics.median(r) for name, r in rates.items()}
        result[block_name] = {"fwd_bwd_per_s": medians,
                              "vs_eager_native": {k: v / medians["eager-native"] for k, v in medians.items()},
                              "first_call_s": {name: t for name, (_, t) in steps.items()}}
        print(f"{block_name}: " + ", ".join(f"{k} {v:.0f}/s ({v / medians['eager-native']:.2f}x)" for k, v in medians.items())
              + "; first call (compile) " + ", ".join(f"{k} {t:.1f} s" for k, (_, t) in steps.items()))
    print(json.dumps(result))
    return result


if __name__ == "__main__":
    main()
