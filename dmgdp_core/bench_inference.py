"""`dmgdp bench inference`: per-action latency of an exported model at batch 1, one thread.

Torch-free (a robot install runs it): the model alone through the runtime the node uses. With the
checkpoint it was exported from, also torch eager on the same computation (the [train] extra).
"""

from __future__ import annotations

import hashlib
import time
from pathlib import Path
from typing import Callable

import numpy as np

from export import contract as C
from export.runtime import ModelError, PolicyRuntime


def _timed_us(fn: Callable[[], object], iters: int, warmup: int) -> np.ndarray:
    for _ in range(warmup):
        fn()
    samples = np.empty(iters)
    for j in range(iters):
        start = time.perf_counter()
        fn()
        samples[j] = time.perf_counter() - start
    return samples * 1e6


def bench_inference(model: str | Path, checkpoint: str | Path | None = None, iters: int = 2000,
                    warmup: int = 200) -> dict:
    runtime = PolicyRuntime(model, seed=0, threads=1)
    obs = runtime.reference_observation()
    onnx_us = _timed_us(lambda: runtime.act(obs), iters, warmup)
    result = {"model": str(model), "candidates": runtime.candidates, "iters": iters,
              "onnx_p50_us": float(np.percentile(onnx_us, 50)), "onnx_p99_us": float(np.percentile(onnx_us, 99))}
    if checkpoint is not None:
        torch_us = _torch_eager_us(runtime, checkpoint, max(iters // 10, 50), warmup)
        result.update(torch_p50_us=float(np.percentile(torch_us, 50)), torch_p99_us=float(np.percentile(torch_us, 99)),
                      speedup=float(np.percentile(torch_us, 50) / result["onnx_p50_us"]))
    return result


def _torch_eager_us(runtime: PolicyRuntime, checkpoint: str | Path, iters: int, warmup: int) -> np.ndarray:
    """The same chain in torch eager, from the checkpoint the model was exported from (checked by hash:
    the model names its checkpoint by sha256 only, never by a path that would be loaded)."""
    import torch  # the [train] extra, with the torch stack below: only given --checkpoint

    from dmgdp_core.checkpoint import agent_from_checkpoint
    from dmgdp_core.data import Normalizer
    from export.onnx_export import torch_reference

    if not Path(checkpoint).is_file():
        raise ModelError(f"checkpoint {checkpoint} does not exist")
    digest = hashlib.sha256(Path(checkpoint).read_bytes()).hexdigest()
    if digest != runtime.metadata.get(C.META_CHECKPOINT_SHA256):
        raise ModelError(f"{runtime.path} was not exported from {checkpoint}: sha256 {digest[:12]} != "
                         f"{runtime.metadata.get(C.META_CHECKPOINT_SHA256, '')[:12]} in the model's metadata")
    torch.set_num_threads(1)
    agent, payload = agent_from_checkpoint(checkpoint)
    agent.eval()
    norm, info = Normalizer.from_dict(payload["normalizer"]), payload["dataset"]
    obs = norm.obs_mean[None].astype(np.float32)
    act = np.zeros((1, runtime.act_dim), np.float32)
    noise = np.random.default_rng(0).standard_normal((1, runtime.candidates, runtime.n_timesteps + 1,
                                                       runtime.act_dim)).astype(np.float32)
    return _timed_us(lambda: torch_reference(agent, norm, info["action_low"], info["action_high"], obs, noise, obs, act),
                     iters, warmup)
