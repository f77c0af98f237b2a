"""Goal-reaching tasks: dict observations flattened in the documented order, the PointMaze waypoint
controller, and a maze dataset that trains, exports and evaluates with a success rate (real MuJoCo)."""

from __future__ import annotations

import json

import numpy as np
import onnx
import pytest

gym = pytest.importorskip("gymnasium")
pytest.importorskip("gymnasium_robotics")

from dmgdp_core.goals import WaypointController, flatten, observation_parts, register_envs  # noqa: E402
from export import contract as C  # noqa: E402
from export.runtime import ModelError, PolicyRuntime  # noqa: E402
from tests.helpers import SMALL, run_cli  # noqa: E402


def test_dict_observations_flatten_in_the_documented_order():
    sizes = {"observation": 4, "achieved_goal": 2, "desired_goal": 2}
    assert observation_parts("PointMaze_UMaze-v3", sizes) == [("observation", 4), ("desired_goal", 2)]
    assert observation_parts("AntMaze_UMaze-v5", {**sizes, "observation": 27}) == [
        ("observation", 27), ("achieved_goal", 2), ("desired_goal", 2)]  # the ant's x, y lives in achieved_goal
    obs = {"observation": np.arange(4.0), "achieved_goal": np.array([9.0, 9.0]), "desired_goal": np.array([5.0, 6.0])}
    np.testing.assert_array_equal(flatten(obs, observation_parts("PointMaze_UMaze-v3", sizes)),
                                  [0, 1, 2, 3, 5, 6])
    with pytest.raises(ValueError, match="expected"):
        flatten({**obs, "desired_goal": np.zeros(3)}, [("observation", 4), ("desired_goal", 2)])
    with pytest.raises(ValueError, match="has no"):
        observation_parts("PointMaze_UMaze-v3", {"observation": 4})


def test_the_waypoint_controller_reaches_the_goal_through_the_maze_despite_its_noise():
    register_envs()
    env = gym.make("PointMaze_Medium-v3")
    controller = WaypointController(env, noise_std=0.5, seed=3)
    successes = []
    for episode in range(5):
        obs, _ = env.reset(seed=episode)
        done, success = False, False
        while not done:
            obs, _, terminated, truncated, info = env.step(controller(obs))
            success, done = success or bool(info["success"]), terminated or truncated
        successes.append(success)
    env.close()
    assert all(successes)


def test_a_waypoint_maze_dataset_trains_exports_and_evaluates_with_a_success_rate(tmp_path):
    root = tmp_path / "datasets"
    collected = json.loads(run_cli("collect", "--env", "PointMaze_UMaze-v3", "--controller", "waypoint",
                                   "--dataset-id", "test/pointmaze/umaze-v0", "--transitions", "1500",
                                   "--root", str(root)).stdout.strip().splitlines()[-1])
    random_ref, expert_ref = collected["ref_scores"]
    assert expert_ref > random_ref  # the controller's return, measured in the evaluation env
    run_cli("train", "--dataset", "test/pointmaze/umaze-v0", "--steps", "20", "--run-dir", str(tmp_path / "run"),
            "--eval-every", "20", "--eval-episodes", "1", *SMALL, "--set", "checkpoint_every=20", env_root=root)
    header = (tmp_path / "run" / "eval.csv").read_text().splitlines()[0]
    assert "eval/success_rate" in header
    model = tmp_path / "pm.onnx"
    run_cli("export", str(tmp_path / "run" / "checkpoint.pt"), "--out", str(model), "--candidates", "2",
            "--verify", env_root=root)
    meta = {p.key: p.value for p in onnx.load(str(model)).metadata_props}
    assert json.loads(meta[C.META_OBSERVATION_PARTS]) == [["observation", 4], ["desired_goal", 2]]
    runtime = PolicyRuntime(model, seed=0)
    flat = runtime.flatten({"observation": np.zeros(4), "achieved_goal": np.zeros(2), "desired_goal": np.ones(2)})
    assert flat.shape == (6,) and runtime.act(flat).action.shape == (2,)
    summary = json.loads(run_cli("eval", str(model), "--episodes", "2").stdout.strip().splitlines()[-1])
    assert 0.0 <= summary["success_rate"] <= 1.0 and summary["lengths"] == [300, 300]


def test_observation_parts_that_do_not_fit_the_model_are_refused(tmp_path):
    from tests.helpers import train_tiny
    from export.onnx_export import export_checkpoint

    path = tmp_path / "flat.onnx"
    export_checkpoint(train_tiny(tmp_path / "run"), path)
    model = onnx.load(path)
    onnx.helper.set_model_props(model, {**{p.key: p.value for p in model.metadata_props},
                                        C.META_OBSERVATION_PARTS: '[["observation", 4], ["desired_goal", 2]]'})
    onnx.save(model, tmp_path / "parts.onnx")
    with pytest.raises(ModelError, match="do not add up to obs_dim = 7"):
        PolicyRuntime(tmp_path / "parts.onnx")
