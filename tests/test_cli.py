"""Every CLI verb through a subprocess: train (learning, kill and resume), eval, bench, toy; bad checkpoints."""

import csv
import json
import os
import signal
import subprocess
import time

import numpy as np
import pytest
import torch

from dmgdp_core.checkpoint import CheckpointError, agent_from_checkpoint, load_checkpoint
from tests.helpers import DMGDP, ROOT, SMALL, run_cli



def read_rows(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


@pytest.fixture(scope="module")
def trained(datasets_root, tmp_path_factory):
    """A short dmgdp run with evaluation, shared by the tests below."""
    out = tmp_path_factory.mktemp("run") / "dmgdp"
    run_cli("train", "--dataset", "test/hopper/random-v0", "--algo", "dmgdp", "--steps", "600", "--run-dir", str(out),
            "--eval-every", "300", "--eval-episodes", "2", *SMALL, "--set", "log_every=50",
            "--set", "discount=0.9", "--set", "candidates=4", env_root=datasets_root)
    return out


def test_train_writes_metrics_checkpoint_tensorboard_and_plot(trained):
    rows = read_rows(trained / "metrics.csv")
    assert [int(r["step"]) for r in rows] == list(range(50, 601, 50))
    assert {"losses/critic_loss", "losses/bc_loss", "losses/disc_loss", "charts/steps_per_s"} <= set(rows[0])
    evals = read_rows(trained / "eval.csv")
    assert [int(r["step"]) for r in evals] == [300, 600] and "eval/normalized_score" in evals[0]
    assert any((trained / "tb").iterdir())
    assert (trained / "learning_curves.png").stat().st_size > 1000
    payload = load_checkpoint(trained / "checkpoint.pt")
    assert payload["step"] == 600 and payload["config"]["algo"] == "dmgdp"
    assert payload["dataset"]["dataset_id"] == "test/hopper/random-v0"


def test_training_lowers_the_critic_and_diffusion_losses(trained):
    rows = read_rows(trained / "metrics.csv")
    first, last = rows[0], rows[-1]
    assert float(last["losses/critic_loss"]) < 0.5 * float(first["losses/critic_loss"])
    assert float(last["losses/bc_loss_unweighted"]) < 0.8 * float(first["losses/bc_loss_unweighted"])


def test_eval_reports_returns_and_normalised_score(trained, datasets_root):
    proc = run_cli("eval", str(trained / "checkpoint.pt"), "--episodes", "2", "--candidates", "5",
                   env_root=datasets_root)
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    assert len(result["returns"]) == 2
    expected = 100 * (result["return_mean"] + 20.272305) / (3234.3 + 20.272305)
    assert result["normalized_score_mean"] == pytest.approx(expected)
    again, other = (json.loads(run_cli("eval", str(trained / "checkpoint.pt"), "--episodes", "2", "--candidates", "5",
                                       "--seed", seed, env_root=datasets_root).stdout.strip().splitlines()[-1])
                    for seed in ("0", "1"))
    assert again["returns"] == result["returns"]  # the seed fixes the episodes and the policy's noise
    assert other["returns"] != result["returns"]


def test_killed_run_resumes_to_the_same_parameters(datasets_root, tmp_path):
    args = ["train", "--dataset", "test/hopper/random-v0", "--algo", "dmgdp", "--steps", "1500", *SMALL,
            "--eval-every", "0", "--set", "checkpoint_every=100", "--set", "log_every=100"]
    run_cli(*args, "--run-dir", str(tmp_path / "straight"), env_root=datasets_root)

    out = tmp_path / "killed"
    env = dict(os.environ, MINARI_DATASETS_PATH=str(datasets_root), OMP_NUM_THREADS="1")
    proc = subprocess.Popen([*DMGDP, *args, "--run-dir", str(out)], cwd=ROOT, env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while not (out / "checkpoint.pt").exists() and time.time() < deadline and proc.poll() is None:
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert proc.returncode == -signal.SIGKILL, "the run finished before it could be killed"
    killed_at = load_checkpoint(out / "checkpoint.pt")["step"]
    assert 100 <= killed_at < 1500

    run_cli(*args, "--run-dir", str(out), "--resume", env_root=datasets_root)
    a, _ = agent_from_checkpoint(tmp_path / "straight" / "checkpoint.pt")
    b, payload = agent_from_checkpoint(out / "checkpoint.pt")
    assert payload["step"] == 1500
    for (name, p), q in zip(a.state_dict().items(), b.state_dict().values()):
        assert torch.equal(p, q), name
    steps = [int(r["step"]) for r in read_rows(out / "metrics.csv")]
    assert steps == list(range(100, 1501, 100))


def test_train_refuses_to_overwrite_and_resume_refuses_other_settings(trained, datasets_root):
    base = ["train", "--dataset", "test/hopper/random-v0", "--run-dir", str(trained), "--steps", "700", *SMALL]
    proc = run_cli(*base, env_root=datasets_root, check=False)
    assert proc.returncode == 2 and "--resume" in proc.stderr
    proc = run_cli(*base, "--resume", "--set", "lam=3.0", env_root=datasets_root, check=False)
    assert proc.returncode == 2 and "lam=1.0 (now 3.0)" in proc.stderr


def test_missing_dataset_is_a_clear_cli_error(datasets_root, tmp_path):
    proc = run_cli("train", "--dataset", "test/none/missing-v0", "--run-dir", str(tmp_path / "x"), "--steps", "5",
                   env_root=datasets_root, check=False)
    assert proc.returncode == 2 and "not found" in proc.stderr and "MINARI_DATASETS_PATH" in proc.stderr


def test_bad_checkpoints_are_refused_with_the_reason(trained, tmp_path):
    good = (trained / "checkpoint.pt").read_bytes()
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(good[: len(good) // 2])
    with pytest.raises(CheckpointError, match="truncated"):
        load_checkpoint(truncated)
    with pytest.raises(CheckpointError, match="does not exist"):
        load_checkpoint(tmp_path / "nothing.pt")
    foreign = tmp_path / "foreign.pt"
    torch.save({"weights": torch.zeros(2)}, foreign)
    with pytest.raises(CheckpointError, match="not a DMGDP checkpoint"):
        load_checkpoint(foreign)
    future = tmp_path / "future.pt"
    torch.save({**load_checkpoint(trained / "checkpoint.pt"), "format_version": 99}, future)
    with pytest.raises(CheckpointError, match="format version 99"):
        load_checkpoint(future)
    proc = run_cli("eval", str(truncated), check=False)
    assert proc.returncode == 2 and "truncated.pt" in proc.stderr


def test_bench_train_step_prints_json_last(tmp_path):
    proc = run_cli("bench", "train-step", "--algo", "dql", "--obs-dim", "5", "--act-dim", "2", "--batch", "32",
                   "--steps", "5", "--profile", "--actor-update", "both")
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    assert result["algo"] == "dql" and set(result["steps_per_s"]) == {"fp32", "bf16", "fp32+edp", "bf16+edp"}
    assert result["settings"]["bf16+edp"] == {"precision": "bf16", "actor_update": "edp", "compile": False,
                                                 "actor": "chain"}
    for profile in result["profile"].values():
        assert profile["groups_ms"]["matmul"] > 0 and profile["matmul_bound_steps_per_s"] > 0
        # obs 5, act 2, batch 32, 3 x 256 Mish: the critic's first forward layer alone is 2 * 32 * 7 * 256 FLOPs
        assert profile["matmul_gflop_per_step"] > 2 * 32 * 7 * 256 / 1e9
    assert all(rate > 0 for rate in result["steps_per_s"].values())
    assert result["speedup_vs_fp32"]["fp32"] == 1.0


def test_toy_writes_figure1_png_and_json(tmp_path):
    run_cli("toy", "--out-dir", str(tmp_path / "toy"), "--steps", "40")
    summary = json.loads((tmp_path / "toy" / "figure1.json").read_text())
    assert set(summary["figures"]) == {"behaviour", "dmgdp", "dql", "td3bc-gan"}
    behaviour = summary["figures"]["behaviour"]  # the data's own actions: on its support, 10 % in the centre
    assert behaviour["off_support_fraction"] == 0.0
    assert behaviour["high_reward_fraction"] == pytest.approx(0.1, abs=0.03)
    assert (tmp_path / "toy" / "figure1.png").stat().st_size > 10_000


def test_toy_figures_by_hand():
    from dmgdp_core.toy import CENTER, CENTER_RADIUS, SUPPORT_RADIUS, measure

    center = np.asarray(CENTER, float)
    data = np.array([center, center + [10.0, 0.0]])  # one high-reward action, one far away
    samples = np.array([center, center + [0.0, 0.5 * SUPPORT_RADIUS], center + [0.0, 50.0 + CENTER_RADIUS]])
    f = measure(samples, data)
    assert f.high_reward_fraction == pytest.approx(2 / 3)  # the third sample is outside the centre disk
    assert f.off_support_fraction == pytest.approx(1 / 3)  # and far from every data action
    assert f.center_coverage == 1.0  # the one high-reward data action has a sample next to it


def test_the_retired_flag_names_are_refused_and_k_defaults_to_the_checkpoints(capsys):
    from dmgdp_tools.cli import build_parser

    parser = build_parser()
    for argv in (["train", "--dataset", "d", "--out", "r"], ["toy", "--out", "t"], ["sweep", "cfg", "--out", "s"],
                 ["report", "s", "--out", "o"], ["collect", "--env", "E", "--dataset-id", "x/y/z-v0", "--steps", "9"],
                 ["closed-loop", "--model", "m.onnx", "--json"]):
        with pytest.raises(SystemExit):
            parser.parse_args(argv)
        err = capsys.readouterr().err
        assert "unrecognized arguments" in err or "arguments are required" in err, err
    assert parser.parse_args(["train", "--dataset", "d", "--run-dir", "r"]).out == "r"
    eval_args, export_args = parser.parse_args(["eval", "m.onnx"]), parser.parse_args(["export", "c.pt", "--out", "m"])
    assert eval_args.candidates is None and export_args.candidates is None and eval_args.seed == 0


def test_a_restart_without_a_checkpoint_drops_the_killed_attempts_rows(tmp_path):
    from tests.helpers import train_tiny

    out = tmp_path / "run"
    out.mkdir()
    (out / "metrics.csv").write_text("step,losses/critic_loss\n10,99.0\n")  # logged, then killed before a checkpoint
    train_tiny(out)
    assert [int(r["step"]) for r in read_rows(out / "metrics.csv")] == [10, 20, 30]
    assert float(read_rows(out / "metrics.csv")[0]["losses/critic_loss"]) != 99.0
