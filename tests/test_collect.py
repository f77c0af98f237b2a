"""`dmgdp collect`: a Minari dataset recorded from an exported model or random actions, loadable for training."""

import json
import os

from dmgdp_core.data import load_dataset
from tests.helpers import ROOT, run_cli


def test_collect_records_a_dataset_the_trainer_can_load(hopper_model, tmp_path, monkeypatch):
    root = tmp_path / "minari"
    out = run_cli("collect", "--env", "Hopper-v5", "--dataset-id", "mine/hopper/model-v0", "--transitions", "120",
                  "--model", str(hopper_model), "--max-episode-steps", "30", "--root", str(root))
    summary = json.loads(out.stdout.strip().splitlines()[-1])
    assert summary["transitions"] >= 120 and summary["policy"].startswith("dmgdp model")
    assert summary["ref_scores"] == [-20.272305, 3234.3] and "normalized_score_mean" in summary

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    transitions, info = load_dataset("mine/hopper/model-v0")
    assert info.env_id == "Hopper-v5" and info.max_episode_steps == 30
    assert (info.ref_min_score, info.ref_max_score) == (-20.272305, 3234.3)
    assert info.transitions == summary["transitions"] and transitions.observations.shape[1] == 11

    again = run_cli("collect", "--env", "Hopper-v5", "--dataset-id", "mine/hopper/model-v0", "--transitions", "10",
                    "--root", str(root), check=False)
    assert again.returncode == 2 and "already exists" in again.stderr


def test_collect_refuses_a_model_made_for_another_environment(hopper_model, tmp_path):
    proc = run_cli("collect", "--env", "HalfCheetah-v5", "--dataset-id", "mine/cheetah/x-v0", "--transitions", "10",
                   "--model", str(hopper_model), "--root", str(tmp_path), check=False)
    assert proc.returncode == 2 and "obs_dim = 11, expected 17" in proc.stderr
    random = run_cli("collect", "--env", "HalfCheetah-v5", "--dataset-id", "mine/cheetah/random-v0", "--transitions", "50",
                     "--max-episode-steps", "25", "--root", str(tmp_path))
    assert json.loads(random.stdout.strip().splitlines()[-1])["policy"] == "random actions"


def test_combine_datasets_makes_one_mixture_the_trainer_can_load(tmp_path, monkeypatch):
    root = tmp_path / "minari"
    for name, seed in (("a", 1), ("b", 2)):  # the first --root relative to the command's folder (ROOT)
        where = os.path.relpath(root, ROOT) if name == "a" else str(root)
        run_cli("collect", "--env", "Hopper-v5", "--dataset-id", f"mine/hopper/{name}-v0", "--transitions", "40",
                "--max-episode-steps", "20", "--seed", str(seed), "--root", where)
    out = run_cli("combine-datasets", "--dataset-id", "mine/hopper/mix-v0", "mine/hopper/a-v0", "mine/hopper/b-v0",
                  "--root", str(root))
    summary = json.loads(out.stdout.strip().splitlines()[-1])
    assert summary["transitions"] == sum(s["transitions"] for s in summary["sources"])
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    transitions, info = load_dataset("mine/hopper/mix-v0")
    assert info.env_id == "Hopper-v5" and info.transitions == summary["transitions"]
    assert info.episodes == sum(s["episodes"] for s in summary["sources"])
    run_cli("collect", "--env", "HalfCheetah-v5", "--dataset-id", "mine/cheetah/c-v0", "--transitions", "20",
            "--max-episode-steps", "20", "--root", str(root))
    mixed = run_cli("combine-datasets", "--dataset-id", "mine/x/y-v0", "mine/hopper/a-v0", "mine/cheetah/c-v0",
                    "--root", str(root), check=False)
    assert mixed.returncode == 2 and "different environments" in mixed.stderr


def test_a_dataset_that_fails_halfway_leaves_nothing_behind(tmp_path):
    """Minari writes file by file: the dataset appears under its id only once it is whole."""
    import pytest

    from dmgdp_tools.collect import written_whole

    root = tmp_path / "minari"
    with pytest.raises(OSError, match="disk full"):
        with written_whole("mine/hopper/half-v0", root):
            partial = os.environ["MINARI_DATASETS_PATH"]  # where Minari writes meanwhile
            os.makedirs(os.path.join(partial, "mine/hopper/half-v0/data"))
            raise OSError("disk full")
    assert list(root.iterdir()) == [], "neither the half-written dataset nor its staging folder is left"
    with written_whole("mine/hopper/whole-v0", root):
        os.makedirs(os.path.join(os.environ["MINARI_DATASETS_PATH"], "mine/hopper/whole-v0/data"))
    assert sorted(p.name for p in root.iterdir()) == ["mine"] and (root / "mine/hopper/whole-v0/data").is_dir()
