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
                     device: str = "cpu", threads: int = 1, **overrides) -> dict:
    torch.set_num_threads(threads)
    torch.manual_seed(0)
    config = TrainConfig(algo=algo, batch_size=batch, device=device, threads=threads,
                         steps=steps + warmup, **overrides)
    transitions = synthetic_transitions(obs_dim, act_dim)
    buffer = ReplayBuffer(transitions, Normalizer.fit(transitions.observations), device)
    agent = Agent(config, obs_dim, act_dim).to(device)
    gen = torch.Generator(device=device).manual_seed(0)
    for _ in range(warmup):
        agent.update(buffer.sample(batch, gen))
    _sync(device)
    start = time.perf_counter()
    for _ in range(steps):
        agent.update(buffer.sample(batch, gen))
    _sync(device)
    elapsed = time.perf_counter() - start
    return {"algo": algo, "obs_dim": obs_dim, "act_dim": act_dim, "batch": batch, "device": device,
            "threads": threads, "steps": steps, "seconds": elapsed, "steps_per_s": steps / elapsed}


def _sync(device: str) -> None:
    if str(device).startswith("cuda"):
        torch.cuda.synchronize()


def print_bench(result: dict) -> None:
    print(f"{result['algo']}: {result['steps_per_s']:.1f} gradient steps/s "
          f"(batch {result['batch']}, obs {result['obs_dim']}, act {result['act_dim']}, "
          f"{result['threads']} thread(s), {result['device']}, {result['steps']} timed steps)")
    print(json.dumps(result))
