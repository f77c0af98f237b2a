"""Checkpoints are data: a crafted pickle is refused by every command that reads checkpoints and
nothing in it runs; a format-1 checkpoint is refused with the command that converts it."""

import os

import numpy as np
import pytest
import torch

from dmgdp_core.checkpoint import FORMAT, CheckpointError, agent_from_checkpoint, load_checkpoint
from export.onnx_export import export_checkpoint
from tests.helpers import SMALL, run_cli


class _RunsCode:
    """Unpickling this calls os.system: what an attacker puts into a checkpoint."""

    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return os.system, (f"touch {self.marker}",)


@pytest.fixture(scope="module")
def small_run(datasets_root, tmp_path_factory):
    out = tmp_path_factory.mktemp("safe") / "run"
    run_cli("train", "--dataset", "test/hopper/random-v0", "--steps", "30", "--run-dir", str(out), "--eval-every", "0",
            *SMALL, "--set", "checkpoint_every=30", env_root=datasets_root)
    return out


def _crafted(path, marker):
    torch.save({"format": FORMAT, "format_version": 2, "payload": _RunsCode(marker)}, path)


def test_a_checkpoint_reads_back_with_weights_only(small_run):
    payload = torch.load(small_run / "checkpoint.pt", weights_only=True)
    assert payload["format_version"] == 2
    assert isinstance(payload["rng"]["numpy"]["key"], torch.Tensor)


def test_crafted_pickle_is_refused_by_every_reader_and_nothing_runs(small_run, datasets_root, minari_env, tmp_path):
    marker = tmp_path / "pwned"
    evil = tmp_path / "evil.pt"
    _crafted(evil, marker)
    with pytest.raises(CheckpointError, match="safe load refuses"):
        load_checkpoint(evil)
    resume_dir = tmp_path / "resume"
    resume_dir.mkdir()
    _crafted(resume_dir / "checkpoint.pt", marker)
    model = tmp_path / "m.onnx"
    export_checkpoint(small_run / "checkpoint.pt", model)
    commands = [
        ("export", str(evil), "--out", str(tmp_path / "x.onnx")),
        ("eval", str(evil), "--episodes", "1"),
        ("train", "--dataset", "test/hopper/random-v0", "--steps", "40", "--run-dir", str(resume_dir), "--resume",
         *SMALL),
        ("bench", "inference", "--model", str(model), "--checkpoint", str(evil), "--iters", "5"),
    ]
    for args in commands:
        proc = run_cli(*args, env_root=datasets_root, check=False)
        assert proc.returncode == 2, (args, proc.stderr)
        assert "Traceback" not in proc.stderr, proc.stderr
        assert not marker.exists(), f"dmgdp {args[0]} ran code from a checkpoint"
    assert "safe load refuses" in proc.stderr or "not exported from" in proc.stderr


def test_format_1_is_refused_with_the_upgrade_command_which_converts_it(small_run, tmp_path, datasets_root):
    payload = load_checkpoint(small_run / "checkpoint.pt")
    numpy_state = payload["rng"]["numpy"]
    legacy = dict(payload, format_version=1,
                  rng=dict(payload["rng"], numpy=("MT19937", numpy_state["key"].numpy().astype(np.uint32),
                                                  numpy_state["pos"], numpy_state["has_gauss"],
                                                  numpy_state["cached_gaussian"])))
    old = tmp_path / "old.pt"
    torch.save(legacy, old)
    with pytest.raises(CheckpointError, match="dmgdp upgrade-checkpoint"):
        load_checkpoint(old)

    proc = run_cli("upgrade-checkpoint", str(old), "--out", str(tmp_path / "new.pt"), env_root=datasets_root)
    assert "only files you made yourself" in proc.stderr
    upgraded = load_checkpoint(tmp_path / "new.pt")
    assert upgraded["format_version"] == 2 and upgraded["step"] == payload["step"]
    assert upgraded["rng"]["numpy"]["pos"] == numpy_state["pos"]
    assert torch.equal(upgraded["rng"]["numpy"]["key"], numpy_state["key"])
    a, _ = agent_from_checkpoint(small_run / "checkpoint.pt")
    b, _ = agent_from_checkpoint(tmp_path / "new.pt")
    for (name, p), q in zip(a.state_dict().items(), b.state_dict().values()):
        assert torch.equal(p, q), name


def test_bench_inference_refuses_a_checkpoint_the_model_was_not_exported_from(small_run, tmp_path, datasets_root,
                                                                               minari_env):
    model = tmp_path / "m.onnx"
    export_checkpoint(small_run / "checkpoint.pt", model)
    other = tmp_path / "other.pt"
    payload = load_checkpoint(small_run / "checkpoint.pt")
    from dmgdp_core.checkpoint import save_checkpoint

    save_checkpoint(other, dict(payload, step=payload["step"] + 1))
    proc = run_cli("bench", "inference", "--model", str(model), "--checkpoint", str(other), "--iters", "5",
                   env_root=datasets_root, check=False)
    assert proc.returncode == 2 and "was not exported from" in proc.stderr


def test_what_is_not_a_checkpoint_is_named_for_what_it_is(tmp_path):
    """Random bytes are no pickle, a directory no file: neither is sent to `dmgdp upgrade-checkpoint`."""
    noise = tmp_path / "noise.pt"
    noise.write_bytes(np.random.default_rng(0).bytes(4096))
    with pytest.raises(CheckpointError, match="not a torch checkpoint") as refused:
        load_checkpoint(noise)
    assert "upgrade-checkpoint" not in str(refused.value)
    with pytest.raises(CheckpointError, match="not a regular file"):
        load_checkpoint(tmp_path)
    with pytest.raises(CheckpointError, match="does not exist"):
        load_checkpoint(tmp_path / "missing.pt")
