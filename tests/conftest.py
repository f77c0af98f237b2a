"""Shared fixtures: small real Minari datasets recorded in a temporary folder, and a CLI runner."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
SHARED_DATASETS = ROOT.parent / "shared" / "datasets"
DMGDP = [sys.executable, "-m", "dmgdp_core.cli"]

torch.set_num_threads(1)


@pytest.fixture(scope="session")
def datasets_root(tmp_path_factory) -> Path:
    """A MINARI_DATASETS_PATH holding test/hopper/random-v0: random Hopper-v5 episodes (time limit 50),
    with both terminations and truncations."""
    from dmgdp_core.collect import record_dataset

    root = tmp_path_factory.mktemp("minari")
    record_dataset("Hopper-v5", "test/hopper/random-v0", 2000, seed=0, root=root, max_episode_steps=50)
    return root


@pytest.fixture
def minari_env(datasets_root, monkeypatch) -> Path:
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(datasets_root))
    return datasets_root


def run_cli(*args: str, env_root: Path | None = None, check: bool = True, timeout: float = 600):
    env = dict(os.environ, OMP_NUM_THREADS="1")
    if env_root is not None:
        env["MINARI_DATASETS_PATH"] = str(env_root)
    proc = subprocess.run([*DMGDP, *args], capture_output=True, text=True, env=env, cwd=ROOT, timeout=timeout)
    if check and proc.returncode != 0:
        raise AssertionError(f"dmgdp {' '.join(args)} exited {proc.returncode}\n{proc.stdout}\n{proc.stderr}")
    return proc


SMALL = ["--set", "hidden_dim=32", "--set", "disc_hidden=32,32", "--set", "batch_size=64"]


@pytest.fixture(scope="session")
def hopper_model(datasets_root, tmp_path_factory) -> Path:
    """A small dmgdp model trained on the recorded Hopper data (time limit 50), exported with K = 2."""
    root = tmp_path_factory.mktemp("hopper_model")
    run_cli("train", "--dataset", "test/hopper/random-v0", "--steps", "40", "--out", str(root / "run"),
            "--eval-every", "0", *SMALL, "--set", "checkpoint_every=40", env_root=datasets_root)
    run_cli("export", str(root / "run" / "checkpoint.pt"), "--out", str(root / "hopper.onnx"), "--candidates", "2",
            env_root=datasets_root)
    return root / "hopper.onnx"


# Markers for the inner loop (`make test-fast` runs what is none of them, in well under a minute):
#   ros   real DDS between processes (nodes, closed loop); ray   a local Ray cluster;
#   slow  trains or rolls out for many seconds (CLI runs, shipped-model closed loops).
ROS_FIXTURES = {"ros", "node_env", "start", "no_torch"}
SLOW_FIXTURES = {"trained", "small_run", "hopper_model", "cheetah_model"}
RAY_MODULES = {"test_sweep"}
SLOW_TESTS = {"test_the_shipped_policy_never_reaches_its_own_bounds_in_10_closed_loop_episodes",
              "test_the_cli_refuses_a_model_with_another_sha256"}


def pytest_collection_modifyitems(items):
    for item in items:
        fixtures = set(getattr(item, "fixturenames", ()))
        module = item.module.__name__.rsplit(".", 1)[-1]
        if fixtures & ROS_FIXTURES:
            item.add_marker(pytest.mark.ros)
        if module in RAY_MODULES:
            item.add_marker(pytest.mark.ray)
        if fixtures & SLOW_FIXTURES or module == "test_cli" or item.originalname in SLOW_TESTS:
            item.add_marker(pytest.mark.slow)
