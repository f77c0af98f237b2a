"""Goal-reaching tasks: dict observations flattened in the documented order, the PointMaze waypoint
controller, and a maze dataset that trains, exports and evaluates with a success rate (real MuJoCo)."""

from __future__ import annotations

import json

import numpy as np
import onnx
import pytest

gym = pytest.importorskip("gymnasium")
pytest.importorskip("gymnasium_robotics")

from dmgdp_runtime.goals import WaypointController, flatten, observation_parts, register_envs  # noqa: E402
from dmgdp_runtime import contract as C  # noqa: E402
from dmgdp_runtime.runtime import ModelError, PolicyRuntime  # noqa: E402
from tests.helpers import SMALL, run_cli  # noqa: E402


def test_dict_observations_flatten_in_the_documented_order():
    sizes = {"observation": 4, "achieved_goal": 2, "desired_goal": 2}
    assert observation_parts("PointMaze_UMaze-v3", sizes) == [("observation", 4), ("desired_goal", 2)]
    assert observation_parts("AntMaze_UMaze-v5", {**sizes, "observation": 105}) == [
        ("observation", 105), ("achieved_goal", 2), ("desired_goal", 2)]  # the ant's x, y lives in achieved_goal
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


@pytest.fixture(scope="module")
def maze(tmp_path_factory):
    """A waypoint-controller PointMaze dataset, a short training run on it and its export (K = 2)."""
    tmp_path = tmp_path_factory.mktemp("maze")
    root = tmp_path / "datasets"
    collected = json.loads(run_cli("collect", "--env", "PointMaze_UMaze-v3", "--controller", "waypoint",
                                   "--dataset-id", "test/pointmaze/umaze-v0", "--transitions", "1500",
                                   "--root", str(root)).stdout.strip().splitlines()[-1])
    run_cli("train", "--dataset", "test/pointmaze/umaze-v0", "--steps", "20", "--run-dir", str(tmp_path / "run"),
            "--eval-every", "20", "--eval-episodes", "1", *SMALL, "--set", "checkpoint_every=20", env_root=root)
    model = tmp_path / "pm.onnx"
    run_cli("export", str(tmp_path / "run" / "checkpoint.pt"), "--out", str(model), "--candidates", "2",
            "--verify", env_root=root)
    return {"collected": collected, "run": tmp_path / "run", "model": model}


def test_a_waypoint_maze_dataset_trains_exports_and_evaluates_with_a_success_rate(maze):
    random_ref, expert_ref = maze["collected"]["ref_scores"]
    assert expert_ref > random_ref  # the controller's return, measured in the evaluation env
    assert "eval/success_rate" in (maze["run"] / "eval.csv").read_text().splitlines()[0]
    meta = {p.key: p.value for p in onnx.load(str(maze["model"])).metadata_props}
    assert json.loads(meta[C.META_OBSERVATION_PARTS]) == [["observation", 4], ["desired_goal", 2]]
    runtime = PolicyRuntime(maze["model"], seed=0)
    flat = runtime.flatten({"observation": np.zeros(4), "achieved_goal": np.zeros(2), "desired_goal": np.ones(2)})
    assert flat.shape == (6,) and runtime.act(flat).action.shape == (2,)
    summary = json.loads(run_cli("eval", str(maze["model"]), "--episodes", "2").stdout.strip().splitlines()[-1])
    assert 0.0 <= summary["success_rate"] <= 1.0 and summary["lengths"] == [300, 300]


def test_the_closed_loop_with_a_goal_topic_equals_eval_in_returns_and_success(maze, tmp_path):
    proc = run_cli("closed-loop", "--model", str(maze["model"]), "--episodes", "3", "--seed", "4",
                   "--log-dir", str(tmp_path), check=False, timeout=300)
    over_topics = json.loads(proc.stdout.strip().splitlines()[-1])
    assert proc.returncode == 0 and over_topics["ok"], proc.stdout
    in_process = json.loads(run_cli("eval", str(maze["model"]), "--episodes", "3", "--seed", "4").stdout
                            .strip().splitlines()[-1])
    np.testing.assert_allclose(over_topics["returns"], in_process["returns"], rtol=1e-12, atol=1e-12)
    assert over_topics["success_rate"] == in_process["success_rate"]


def test_the_node_acts_only_once_it_knows_the_goal_and_appends_it(maze, ros, node_env, tmp_path):
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from std_msgs.msg import Float64MultiArray

    from tests.ros_helpers import NodeProcess, Probe, call_trigger, params, spin_until

    node = NodeProcess("policy_node", params(model_path=maze["model"], goal_topic="goal", seed=2, qos_depth=10,
                                             observation_timeout_s=60.0), tmp_path / "node.log", env=node_env)
    probe = Probe()
    goal_pub = probe.node.create_publisher(Float64MultiArray, "goal", QoSProfile(depth=10,
                                                                                 reliability=ReliabilityPolicy.RELIABLE))
    try:
        probe.connect(node)
        assert spin_until(probe.node, lambda: goal_pub.get_subscription_count() > 0, 30.0)
        reference = PolicyRuntime(maze["model"], seed=2)
        state, goal = [0.5, -0.2, 0.1, 0.0], [1.0, 1.0]
        probe.send(state)  # before any goal: kept, not acted on
        probe.idle(0.5)
        assert probe.actions == []
        goal_pub.publish(Float64MultiArray(data=goal))
        assert spin_until(probe.node, lambda: len(probe.actions) == 1, 10.0), node.log()
        np.testing.assert_allclose(probe.actions[0], reference.act(np.array(state + goal)).action, atol=1e-7)
        goal_pub.publish(Float64MultiArray(data=[1.0, 2.0, 3.0]))  # the wrong size: dropped, counted
        assert probe.status_where(lambda v: v["dropped_goals"] == "1")["waiting_for_goal"] == "1"
        assert call_trigger(probe, "reset").success  # a new episode forgets the goal
        probe.send(state)
        probe.idle(0.5)
        assert len(probe.actions) == 1
    finally:
        probe.close()
        assert node.stop() == 0, node.log()


def test_observation_parts_that_do_not_fit_the_model_are_refused(tmp_path):
    from tests.helpers import train_tiny
    from export.onnx_export import export_checkpoint

    path = tmp_path / "flat.onnx"
    export_checkpoint(train_tiny(tmp_path / "run"), path, unbounded=True)
    model = onnx.load(path)
    onnx.helper.set_model_props(model, {**{p.key: p.value for p in model.metadata_props},
                                        C.META_OBSERVATION_PARTS: '[["observation", 4], ["desired_goal", 2]]'})
    onnx.save(model, tmp_path / "parts.onnx")
    with pytest.raises(ModelError, match="do not add up to obs_dim = 7"):
        PolicyRuntime(tmp_path / "parts.onnx")


def test_an_antmaze_model_trains_exports_and_runs_through_the_node_and_the_bridge(tmp_path):
    root = tmp_path / "datasets"
    run_cli("collect", "--env", "AntMaze_UMaze-v5", "--dataset-id", "test/antmaze/umaze-random-v0",
            "--transitions", "400", "--max-episode-steps", "40", "--root", str(root))
    run_cli("train", "--dataset", "test/antmaze/umaze-random-v0", "--steps", "10", "--run-dir", str(tmp_path / "run"),
            "--eval-every", "0", *SMALL, "--set", "checkpoint_every=10", env_root=root)
    model = tmp_path / "ant.onnx"
    run_cli("export", str(tmp_path / "run" / "checkpoint.pt"), "--out", str(model), "--candidates", "2", env_root=root)
    parts = PolicyRuntime(model).observation_parts
    assert [name for name, _ in parts] == ["observation", "achieved_goal", "desired_goal"] and parts[1][1] == 2
    proc = run_cli("closed-loop", "--model", str(model), "--episodes", "1", "--seed", "2",
                   "--log-dir", str(tmp_path / "cl"), check=False, timeout=300)
    over_topics = json.loads(proc.stdout.strip().splitlines()[-1])
    assert proc.returncode == 0 and over_topics["ok"], proc.stdout
    in_process = json.loads(run_cli("eval", str(model), "--episodes", "1", "--seed", "2").stdout
                            .strip().splitlines()[-1])
    assert over_topics["returns"] == in_process["returns"] and over_topics["lengths"] == in_process["lengths"] == [40]
    assert over_topics["success_rate"] == in_process["success_rate"]
