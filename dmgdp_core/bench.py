"""`dmgdp bench train-step`: gradient steps per second on synthetic data of the given shapes."""

from __future__ import annotations

import json
import time

import numpy as np
import torch

from .agent import Agent
from .config import TrainConfig
from .data import Normalizer
from .transitions import Transitions
from .replay import ReplayBuffer


def synthetic_transitions(obs_dim: int, act_dim: int, size: int = 100_000, episode_len: int = 1000,
                          seed: int = 0) -> Transitions:
    """Random transitions with episode boundaries every `episode_len` steps (only the shapes matter here)."""
    rng = np.random.default_rng(seed)
    obs = rng.standard_normal((size, obs_dim), dtype=np.float32)
    act = rng.uniform(-1, 1, (size, act_dim)).astype(np.float32)
    has_next = (np.arange(size) % episode_len) != episode_len - 1
    return Transitions(obs, act, rng.standard_normal(size, dtype=np.float32), np.roll(obs, -1, 0),
                       np.roll(act, -1, 0), np.zeros(size, bool), ~has_next, has_next)


def bench_settings(precisions: tuple[str, ...] = ("fp32",), actor_updates: tuple[str, ...] = ("chain",),
                   compiles: tuple[bool, ...] = (False,), actors: tuple[str, ...] = ("chain",)) -> dict[str, dict]:
    """Each actor x precision x actor update x compile as a named setting: "fp32", "bf16+edp",
    "fp32+compile", "fp32+onestep", ... (a one-step student has no EDP form)."""
    settings = {}
    for actor in actors:
        for compiled in compiles:
            for update in actor_updates:
                if actor == "onestep" and update != "chain":
                    continue
                for precision in precisions:
                    name = (precision + ("" if update == "chain" else f"+{update}") + ("+compile" if compiled else "")
                            + ("" if actor == "chain" else f"+{actor}"))
                    settings[name] = {"precision": precision, "actor_update": update, "compile": compiled,
                                      "actor": actor}
    return settings


def bench_train_step(algo: str, obs_dim: int, act_dim: int, batch: int, steps: int = 200, warmup: int = 20,
                     device: str = "cpu", threads: int = 1, settings: dict[str, dict] | None = None,
                     rounds: int = 5, profile: bool = False, **overrides) -> dict:
    """Gradient steps/s of each setting (TrainConfig overrides by name, `bench_settings`). The settings
    take turns in `rounds` rounds of steps / rounds steps each and the median round counts, so that a
    load change on a shared machine hits all of them alike and their ratio is meaningful."""
    settings = settings or bench_settings()
    torch.set_num_threads(threads)
    transitions = synthetic_transitions(obs_dim, act_dim)
    buffer = ReplayBuffer(transitions, Normalizer.fit(transitions.observations), device)
    gen = torch.Generator(device=device).manual_seed(0)
    agents = {}
    for name, setting in settings.items():
        torch.manual_seed(0)
        config = TrainConfig(algo=algo, batch_size=batch, device=device, threads=threads,
                             steps=steps + warmup, **{**overrides, **setting})
        agents[name] = Agent(config, obs_dim, act_dim).to(device)
        _timed_steps(agents[name], buffer, batch, gen, warmup, device)
    per_round = max(1, steps // rounds)
    rates: dict[str, list[float]] = {name: [] for name in settings}
    for _ in range(rounds):
        for name, agent in agents.items():
            rates[name].append(per_round / _timed_steps(agent, buffer, batch, gen, per_round, device))
    result = {"algo": algo, "obs_dim": obs_dim, "act_dim": act_dim, "batch": batch, "device": device,
              "threads": threads, "steps": per_round * rounds, "rounds": rounds, "settings": settings,
              "policy_delay": next(iter(agents.values())).config.policy_delay,
              "steps_per_s": {name: float(np.median(r)) for name, r in rates.items()},
              "rounds_steps_per_s": rates}
    if profile:
        result["profile"] = {name: profile_train_step(agent, buffer, batch, gen) for name, agent in agents.items()}
    if "fp32" in settings:
        result["speedup_vs_fp32"] = {name: result["steps_per_s"][name] / result["steps_per_s"]["fp32"] for name in settings}
    return result


# Where a step's time goes, by aten op (self CPU time): the groups printed by --profile.
PROFILE_GROUPS = {
    "matmul": ("aten::mm", "aten::addmm", "aten::bmm"),
    "mish": ("_MishFunction", "_MishFunctionBackward"),
    "casts and copies": ("aten::copy_", "aten::_to_copy", "aten::to"),
    "optimiser and targets": ("Optimizer.step#Adam.step", "aten::_foreach_lerp_", "aten::lerp_", "aten::addcdiv_",
                              "aten::_foreach_addcdiv_", "aten::_foreach_mul_", "aten::_foreach_add_",
                              "aten::_foreach_sqrt", "aten::_foreach_addcmul_", "aten::_foreach_div_"),
}


def profile_train_step(agent: Agent, buffer: ReplayBuffer, batch: int, gen: torch.Generator, steps: int = 20) -> dict:
    """Self CPU time per step of each PROFILE_GROUPS group, the rest as 'other', and the top ops."""
    from torch.profiler import ProfilerActivity, profile  # only with --profile

    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for _ in range(steps):
            agent.update(buffer.sample(batch, gen))
    events = [(e.key, e.self_cpu_time_total / steps / 1e3) for e in prof.key_averages()]
    total = sum(ms for _, ms in events)
    groups = {name: sum(ms for key, ms in events if key in keys) for name, keys in PROFILE_GROUPS.items()}
    groups["other"] = total - sum(groups.values())
    top = sorted(events, key=lambda e: -e[1])[:8]
    gflop = matmul_gflop_per_step(agent, buffer, batch, gen)
    peak = matmul_peak_gflops(agent.config.hidden_dim, torch.bfloat16 if agent.config.precision == "bf16" else torch.float32,
                              agent.config.device)
    return {"ms_per_step": total, "groups_ms": groups, "top_ops_ms": dict(top), "matmul_gflop_per_step": gflop,
            "matmul_peak_gflops": peak, "matmul_bound_steps_per_s": peak / gflop}


def matmul_gflop_per_step(agent: Agent, buffer: ReplayBuffer, batch: int, gen: torch.Generator) -> float:
    """Multiply-add FLOPs of every mm / addmm / bmm in an actor step and a critic-only step, averaged
    (the actor is updated every other step), counted at the dispatcher."""
    from torch.utils._python_dispatch import TorchDispatchMode  # private torch API: only with --profile

    aten = torch.ops.aten

    class MatmulFlops(TorchDispatchMode):
        flops = 0

        def __torch_dispatch__(self, func, types, args=(), kwargs=None):
            if func in (aten.mm.default, aten.addmm.default, aten.bmm.default):
                a, b = args[-2], args[-1]
                self.flops += 2 * a.shape[-2] * a.shape[-1] * b.shape[-1] * (a.shape[0] if a.dim() == 3 else 1)
            return func(*args, **(kwargs or {}))

    counter = MatmulFlops()
    with counter:
        for _ in range(agent.config.policy_delay):
            agent.update(buffer.sample(batch, gen))
    return counter.flops / agent.config.policy_delay / 1e9


def matmul_peak_gflops(width: int, dtype: torch.dtype, device: str = "cpu", iters: int = 500) -> float:
    """This machine's rate for one width x width x width matmul, now: the ceiling for a step's matmuls."""
    x, w = (torch.randn(width, width, dtype=dtype, device=device) for _ in range(2))
    for _ in range(20):
        x @ w
    _sync(device)
    start = time.perf_counter()
    for _ in range(iters):
        x @ w
    _sync(device)
    return 2 * width ** 3 * iters / (time.perf_counter() - start) / 1e9


def _timed_steps(agent: Agent, buffer: ReplayBuffer, batch: int, gen: torch.Generator, n: int, device: str) -> float:
    _sync(device)
    start = time.perf_counter()
    for _ in range(n):
        agent.update(buffer.sample(batch, gen))
    _sync(device)
    return time.perf_counter() - start


def _sync(device: str) -> None:
    if str(device).startswith("cuda"):
        torch.cuda.synchronize()


def print_bench(result: dict) -> None:
    for name, rate in result["steps_per_s"].items():
        speedup = result.get("speedup_vs_fp32", {}).get(name)
        print(f"{result['algo']} {name}: {rate:.1f} gradient steps/s"
              + (f" ({speedup:.2f}x fp32)" if speedup is not None and name != "fp32" else "")
              + f" (batch {result['batch']}, obs {result['obs_dim']}, act {result['act_dim']}, "
              f"policy delay {result['policy_delay']}, {result['threads']} thread(s), {result['device']}, "
              f"median of {result['rounds']} rounds, {result['steps']} timed steps)")
    for name, prof in result.get("profile", {}).items():
        print(f"{name} profile, {prof['ms_per_step']:.1f} ms of op time per step (profiler on): "
              + ", ".join(f"{group} {ms:.1f} ms ({ms / prof['ms_per_step']:.0%})" for group, ms in prof["groups_ms"].items()))
        print("  top ops: " + ", ".join(f"{op} {ms:.2f} ms" for op, ms in prof["top_ops_ms"].items()))
        print(f"  matmuls: {prof['matmul_gflop_per_step']:.2f} GFLOP per step; at the {prof['matmul_peak_gflops']:.0f} GFLOP/s "
              f"of one {result['settings'][name]['precision']} 256^3 matmul here they alone allow at most {prof['matmul_bound_steps_per_s']:.0f} steps/s")
    print(json.dumps(result))
