"""Shared fixtures: small real Minari datasets recorded in a temporary folder, small exported models,
the ROS 2 fixtures (a test-side rclpy context, a started node and its probe), and the test markers."""

from __future__ import annotations

import os
import signal
from pathlib import Path

import pytest
import torch

from tests.helpers import SMALL, run_cli, train_tiny
from tests.ros_helpers import ROS_ENV, NodeProcess, Probe, params, ros_environment, torch_blocker

torch.set_num_threads(1)


@pytest.fixture(autouse=True)
def no_orphans():
    """A node a test started and did not stop (an assertion failed first) is stopped here."""
    yield
    while NodeProcess.started:
        node = NodeProcess.started.pop()
        if node.alive():
            node.stop(timeout=5.0)


@pytest.fixture(scope="session")
def datasets_root(tmp_path_factory) -> Path:
    """A MINARI_DATASETS_PATH holding test/hopper/random-v0: random Hopper-v5 episodes (time limit 50),
    with both terminations and truncations."""
    from dmgdp_tools.collect import record_dataset

    root = tmp_path_factory.mktemp("minari")
    record_dataset("Hopper-v5", "test/hopper/random-v0", 2000, seed=0, root=root, max_episode_steps=50)
    return root


@pytest.fixture
def minari_env(datasets_root, monkeypatch) -> Path:
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(datasets_root))
    return datasets_root




@pytest.fixture(scope="session")
def hopper_model(datasets_root, tmp_path_factory) -> Path:
    """A small dmgdp model trained on the recorded Hopper data (time limit 50), exported with K = 2."""
    root = tmp_path_factory.mktemp("hopper_model")
    run_cli("train", "--dataset", "test/hopper/random-v0", "--steps", "40", "--run-dir", str(root / "run"),
            "--eval-every", "0", *SMALL, "--set", "checkpoint_every=40", env_root=datasets_root)
    run_cli("export", str(root / "run" / "checkpoint.pt"), "--out", str(root / "hopper.onnx"), "--candidates", "2",
            env_root=datasets_root)
    return root / "hopper.onnx"


# Markers for the inner loop (`make test-fast` runs what is none of them, in well under a minute):
#   ros   real DDS between processes (nodes, closed loop); ray   a local Ray cluster;
#   slow  trains or rolls out for many seconds (CLI runs, shipped-model closed loops).
ROS_FIXTURES = {"ros", "node_env", "start", "no_torch"}
SLOW_FIXTURES = {"trained", "small_run", "hopper_model", "cheetah_model", "maze"}
RAY_MODULES = {"test_sweep"}
SLOW_MODULES = {"test_cli", "test_ogbench"}  # CLI runs: training, data generation, closed loops
SLOW_TESTS = {"test_the_shipped_policy_never_reaches_its_own_bounds_in_10_closed_loop_episodes",
              "test_the_cli_refuses_a_model_with_another_sha256",
              "test_an_antmaze_model_trains_exports_and_runs_through_the_node_and_the_bridge",
              "test_a_model_without_d_serves_the_distance_tails_alone"}


def pytest_collection_modifyitems(items):
    for item in items:
        fixtures = set(getattr(item, "fixturenames", ()))
        module = item.module.__name__.rsplit(".", 1)[-1]
        if fixtures & ROS_FIXTURES:
            item.add_marker(pytest.mark.ros)
        if module in RAY_MODULES:
            item.add_marker(pytest.mark.ray)
        if fixtures & SLOW_FIXTURES or module in SLOW_MODULES or item.originalname in SLOW_TESTS:
            item.add_marker(pytest.mark.slow)


# ---------------------------------------------------------------------------- real DDS (marker `ros`)
@pytest.fixture(scope="module")
def node_models(tmp_path_factory):
    root = tmp_path_factory.mktemp("node_models")
    from export.onnx_export import export_checkpoint

    paths = {}
    for name, algo, obs_dim, k in (("k4", "dmgdp", 7, 4), ("k1", "dmgdp", 7, 1), ("dql", "dql", 7, 1),
                                   ("obs5", "dmgdp", 5, 1)):
        paths[name] = root / f"{name}.onnx"
        export_checkpoint(train_tiny(root / name, algo=algo, obs_dim=obs_dim), paths[name], candidates=k, unbounded=True)
    for name, joints in (("named", ["a0", "a1", "a2"]), ("renamed", ["a1", "a0", "a2"])):
        paths[name] = root / f"{name}.onnx"
        export_checkpoint(root / "k1" / "checkpoint.pt", paths[name], action_joint_names=joints, unbounded=True)
    (root / "corrupt.onnx").write_bytes(paths["k1"].read_bytes()[:500])
    paths["corrupt"] = root / "corrupt.onnx"
    return paths


@pytest.fixture(scope="module")
def ros(tmp_path_factory):
    os.environ.update(ROS_ENV)
    import rclpy

    rclpy.init()
    yield
    rclpy.shutdown()


@pytest.fixture
def node_env(tmp_path):
    blocker = torch_blocker(tmp_path / "no_torch")
    return ros_environment({"PYTHONPATH": str(blocker)})


@pytest.fixture
def start(ros, node_env, tmp_path):
    """start(**parameters) -> (NodeProcess, Probe), both torn down after the test (the node by SIGINT, exit 0)."""
    started = []

    def _start(joint_state=False, **parameters):
        parameters.setdefault("qos_depth", 10)
        # the watchdog only where a test asks for it: on a loaded machine a pause could fire it
        parameters.setdefault("observation_timeout_s", 60.0)
        node = NodeProcess("policy_node", params(**parameters), tmp_path / f"node{len(started)}.log", env=node_env)
        probe = Probe(joint_state)
        started.append((node, probe))
        # a started node: also wait until its diagnostics count our action subscription (an action sent
        # before the node matched it is lost on a loaded machine); not for a node left for a lifecycle
        # manager (no robot yet) or on a sim clock nobody publishes (its diagnostics timer stands still)
        served = parameters.get("autostart", True) not in (False, "false") and not parameters.get("use_sim_time")
        probe.connect(node, served=served)
        return node, probe

    yield _start
    for node, probe in started:
        probe.close()
        code = node.stop(signal.SIGINT)
        assert code == 0, f"policy_node exited {code} on SIGINT:\n{node.log()}"
