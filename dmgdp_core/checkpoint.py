"""Atomic, versioned checkpoints. A checkpoint is refused at load with a message naming what is wrong.

A checkpoint is data, never code: it holds tensors and plain Python values only, and is read with
`torch.load(weights_only=True)`, which refuses any pickled object outside that set before it runs.
Format 1 kept numpy's RNG state as a numpy array, which only a full unpickle reads; such a file is
refused with the one command that converts it (`dmgdp upgrade-checkpoint`, for files you trust).
"""

from __future__ import annotations

import io
import json
import os
import pickle
import zipfile
import random
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import torch

from .agent import Agent
from .config import TrainConfig

FORMAT = "dmgdp-checkpoint"
FORMAT_VERSION = 2
UPGRADE_COMMAND = "dmgdp upgrade-checkpoint"
REQUIRED_KEYS = ("format", "format_version", "config", "agent", "step", "normalizer", "dataset", "rng")


class CheckpointError(ValueError):
    """A checkpoint that is missing, truncated, from another version, or does not fit."""


def atomic_write(path: str | os.PathLike, write_fn) -> None:
    """Write through `write_fn(file_object)` to a temporary file beside `path`, fsync, then rename,
    so a crash never leaves a half-written file under the final name."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; a model file must be readable by the robot's user
    try:
        with os.fdopen(fd, "wb") as f:
            write_fn(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _numpy_state_to_data(state: tuple) -> dict[str, Any]:
    """np.random.get_state() as a tensor and plain values (a weights-only load reads no numpy arrays)."""
    name, key, pos, has_gauss, cached_gaussian = state
    return {"bit_generator": name, "key": torch.from_numpy(np.asarray(key, np.int64)), "pos": int(pos),
            "has_gauss": int(has_gauss), "cached_gaussian": float(cached_gaussian)}


def _numpy_state_from_data(d: dict[str, Any]) -> tuple:
    return (d["bit_generator"], d["key"].numpy().astype(np.uint32), d["pos"], d["has_gauss"], d["cached_gaussian"])


def rng_state(sampler: torch.Generator) -> dict[str, Any]:
    state = {"torch": torch.get_rng_state(), "numpy": _numpy_state_to_data(np.random.get_state()),
             "python": random.getstate(), "sampler": sampler.get_state()}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def restore_rng_state(state: dict[str, Any], sampler: torch.Generator) -> None:
    torch.set_rng_state(state["torch"])
    np.random.set_state(_numpy_state_from_data(state["numpy"]))
    random.setstate(state["python"])
    sampler.set_state(state["sampler"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def save_checkpoint(path: str | os.PathLike, payload: dict[str, Any]) -> None:
    """Serialise, prove the bytes read back with the safe loader, then write atomically: a checkpoint
    that only a full unpickle could read is never written."""
    payload = {**payload, "format": FORMAT, "format_version": FORMAT_VERSION}
    buffer = io.BytesIO()
    torch.save(payload, buffer)
    try:
        torch.load(io.BytesIO(buffer.getvalue()), map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        raise TypeError(f"checkpoint payload holds a value that is not a tensor or plain data: {_first_line(exc)}") from None
    atomic_write(path, lambda f: f.write(buffer.getvalue()))


def load_checkpoint(path: str | os.PathLike) -> dict[str, Any]:
    path = Path(path)
    if not path.exists():
        raise CheckpointError(f"checkpoint {path} does not exist")
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} is not a regular file (a directory, a FIFO, a device)")
    if not zipfile.is_zipfile(path):  # torch.save writes a zip archive: anything else is foreign or truncated
        raise CheckpointError(f"checkpoint {path} is not a torch checkpoint (not a zip archive): truncated or foreign")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        # The weights-only unpickler stopped at a global outside tensors and plain values: nothing ran.
        raise CheckpointError(
            f"checkpoint {path} holds pickled objects that a safe load refuses ({_first_line(exc)}). "
            f"Checkpoints of dmgdp format 1 look like this (numpy RNG state), and so does a crafted file "
            f"that runs code. Only if you made this file yourself, convert it once with: "
            f"{UPGRADE_COMMAND} {path}") from None
    except Exception as exc:  # torch raises several types for truncated or foreign files
        raise CheckpointError(f"checkpoint {path} is truncated or not a torch file: {_first_line(exc)}") from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise CheckpointError(f"{path} is not a DMGDP checkpoint (expected format {FORMAT!r})")
    if payload.get("format_version") == 1:
        raise CheckpointError(f"checkpoint {path} has format version 1; convert it (a file you trust) with: "
                              f"{UPGRADE_COMMAND} {path}")
    if payload.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(f"checkpoint {path} has format version {payload.get('format_version')!r}, "
                              f"this version of dmgdp reads version {FORMAT_VERSION}")
    missing = [k for k in REQUIRED_KEYS if k not in payload]
    if missing:
        raise CheckpointError(f"checkpoint {path} lacks {missing}")
    return payload


def _first_line(exc: BaseException) -> str:
    return (str(exc).strip().splitlines() or [type(exc).__name__])[0]


def upgrade_checkpoint(path: str | os.PathLike, out: str | os.PathLike | None = None) -> Path:
    """Rewrite a format-1 checkpoint as format 2 (in place unless `out`). This is the one place that
    unpickles a checkpoint in full, so it runs code from the file: only for files the user trusts."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} does not exist")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as exc:
        raise CheckpointError(f"checkpoint {path} is truncated or not a torch file: {_first_line(exc)}") from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise CheckpointError(f"{path} is not a DMGDP checkpoint (expected format {FORMAT!r})")
    if payload.get("format_version") != 1:
        raise CheckpointError(f"checkpoint {path} has format version {payload.get('format_version')!r}; "
                              f"only version 1 is upgraded")
    rng = dict(payload["rng"])
    rng["numpy"] = _numpy_state_to_data(rng["numpy"])
    payload.update(rng=rng, format_version=FORMAT_VERSION)
    if payload.get("eval") is not None:
        payload["eval"] = json.loads(json.dumps(payload["eval"], default=float))
    target = Path(out) if out else path
    save_checkpoint(target, payload)
    load_checkpoint(target)  # the result must read back with the safe loader
    return target


def agent_from_checkpoint(path: str | os.PathLike):
    """(agent, payload) from a checkpoint file, with the agent's networks restored."""
    payload = load_checkpoint(path)
    try:
        config = TrainConfig.from_dict(payload["config"])
        info = payload["dataset"]
        agent = Agent(config, info["obs_dim"], info["act_dim"])
        agent.load_training_state(payload["agent"])
    except (KeyError, ValueError, RuntimeError) as exc:
        raise CheckpointError(f"checkpoint {path} does not fit its own config: {exc}") from None
    return agent, payload
