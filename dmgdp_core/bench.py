"""`dmgdp bench train-step`: gradient steps per second on synthetic data of the given shapes."""

from __future__ import annotations

import json
import time

import numpy as np
import torch

from .agent import Agent
from .config import TrainConfig
from .data import Normalizer, ReplayBuffer, Transitions


def synthetic_transitions(obs_dim: int, act_dim: int, size: int = 100_000, episode_len: int = 1000,
                          seed: int = 0) -> Transitions:
    """Random transitions with episode boundaries every `episode_len` steps (only the shapes matter here)."""
    rng = np.random.default_rng(seed)
    obs = rng.standard_normal((size, obs_dim), dtype=np.float32)
    act = rng.uniform(-1, 1, (size, act_dim)).astype(np.float32)
    has_next = (np.arange(size) % episode_len) != episode_len - 1
    return Transitions(obs, act, rng.standard_normal(size, dtype=np.float32), np.roll(obs, -1, 0),
                       np.roll(act, -1, 0), np.zeros(size, bool), ~has_next, has_next)


def bench_train_step(algo: str, obs_dim: int, act_dim: int, batch: int, steps: int = 200, warmup: int = 20,
                     device: str = "cpu", threads: int = 1, precisions: tuple[str, ...] = ("fp32",),
                     rounds: int = 5, **overrides) -> dict:
    """Gradient steps/s of each precision. The precisions take turns in `rounds` rounds of
    steps / rounds steps each and the median round counts, so that a load change on a shared machine
    hits all of them alike and their ratio is meaningful."""
    torch.set_num_threads(threads)
    transitions = synthetic_transitions(obs_dim, act_dim)
    buffer = ReplayBuffer(transitions, Normalizer.fit(transitions.observations), device)
    gen = torch.Generator(device=device).manual_seed(0)
    agents = {}
    for precision in precisions:
        torch.manual_seed(0)
        config = TrainConfig(algo=algo, batch_size=batch, device=device, threads=threads,
                             steps=steps + warmup, precision=precision, **overrides)
        agents[precision] = Agent(config, obs_dim, act_dim).to(device)
        _timed_steps(agents[precision], buffer, batch, gen, warmup, device)
    per_round = max(1, steps // rounds)
    rates: dict[str, list[float]] = {p: [] for p in precisions}
    for _ in range(rounds):
        for precision, agent in agents.items():
            rates[precision].append(per_round / _timed_steps(agent, buffer, batch, gen, per_round, device))
    result = {"algo": algo, "obs_dim": obs_dim, "act_dim": act_dim, "batch": batch, "device": device,
              "threads": threads, "steps": per_round * rounds, "rounds": rounds,
              "steps_per_s": {p: float(np.median(r)) for p, r in rates.items()},
              "rounds_steps_per_s": rates}
    if "fp32" in precisions:
        result["speedup_vs_fp32"] = {p: result["steps_per_s"][p] / result["steps_per_s"]["fp32"] for p in precisions}
    return result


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
    for precision, rate in result["steps_per_s"].items():
        speedup = result.get("speedup_vs_fp32", {}).get(precision)
        print(f"{result['algo']} {precision}: {rate:.1f} gradient steps/s"
              + (f" ({speedup:.2f}x fp32)" if speedup is not None and precision != "fp32" else "")
              + f" (batch {result['batch']}, obs {result['obs_dim']}, act {result['act_dim']}, "
              f"{result['threads']} thread(s), {result['device']}, median of {result['rounds']} rounds, "
              f"{result['steps']} timed steps)")
    print(json.dumps(result))
