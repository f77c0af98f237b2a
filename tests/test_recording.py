"""Recording the closed loop into a rosbag2 (MCAP) and turning it into a Minari dataset that trains."""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("rclpy")
from std_msgs.msg import Float64MultiArray, MultiArrayDimension  # noqa: E402

from dmgdp_runtime import transition_msg  # noqa: E402
from dmgdp_tools.bag import BagError, episodes_from_transitions, read_transitions  # noqa: E402
from dmgdp_runtime.transition_msg import Transition, TransitionFormatError  # noqa: E402
from tests.helpers import SMALL, run_cli  # noqa: E402


def _transition(episode, step, obs, next_obs, done=False):
    return Transition(episode, step, 0.5, done, False, np.asarray(obs, float), np.zeros(2), np.asarray(next_obs, float))


def test_a_transition_message_round_trips_and_a_foreign_layout_is_refused():
    t = Transition(3, 7, -1.25, False, True, np.arange(4.0), np.array([0.1, -0.2]), np.arange(4.0) + 1)
    back = transition_msg.decode(transition_msg.encode(Float64MultiArray, MultiArrayDimension, t))
    assert (back.episode, back.step, back.reward, back.terminated, back.truncated) == (3, 7, -1.25, False, True)
    for name in ("observation", "action", "next_observation"):
        np.testing.assert_array_equal(getattr(back, name), getattr(t, name))
    with pytest.raises(TransitionFormatError, match="layout names"):
        transition_msg.decode(Float64MultiArray(data=[1.0, 2.0]))
    msg = transition_msg.encode(Float64MultiArray, MultiArrayDimension, t)
    msg.data = msg.data[:-1]
    with pytest.raises(TransitionFormatError, match="do not fit"):
        transition_msg.decode(msg)


def test_episodes_are_checked_for_gaps_and_continuity():
    steps = [_transition(0, 0, [0, 0], [1, 1]), _transition(0, 1, [1, 1], [2, 2], done=True),
             _transition(1, 0, [5, 5], [6, 6])]
    episodes = episodes_from_transitions(steps)
    assert [len(e["actions"]) for e in episodes] == [2, 1]
    np.testing.assert_array_equal(episodes[0]["observations"], [[0, 0], [1, 1], [2, 2]])
    assert episodes[0]["terminations"].tolist() == [False, True]
    assert episodes[1]["truncations"].tolist() == [True]  # ended without a terminal: marked truncated
    with pytest.raises(BagError, match="not 0, 1"):
        episodes_from_transitions([steps[0], _transition(0, 2, [1, 1], [2, 2])])
    with pytest.raises(BagError, match="does not continue"):
        episodes_from_transitions([steps[0], _transition(0, 1, [9, 9], [2, 2])])


def test_a_directory_that_is_no_bag_is_refused(tmp_path):
    with pytest.raises(BagError, match="not a rosbag2 directory"):
        read_transitions(tmp_path)
    (tmp_path / "metadata.yaml").write_text("rosbag2_bagfile_information: [garbled\n")
    with pytest.raises(BagError, match="could not be read"):
        read_transitions(tmp_path)


def test_the_recording_starts_only_once_the_node_counts_the_recorder_among_its_readers():
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

    from dmgdp_tools.closed_loop import _node_sends_to_recorder

    def diagnostics(**values):
        return DiagnosticArray(status=[DiagnosticStatus(values=[KeyValue(key=k, value=v) for k, v in values.items()])])

    assert not _node_sends_to_recorder(diagnostics(action_subscribers="1", info_subscribers="1"))  # the bridge only
    assert not _node_sends_to_recorder(diagnostics(action_subscribers="2", info_subscribers="0"))
    assert not _node_sends_to_recorder(diagnostics(action_subscribers="2"))  # a node without policy_info
    assert not _node_sends_to_recorder(diagnostics(action_subscribers="two", info_subscribers="1"))
    assert _node_sends_to_recorder(diagnostics(action_subscribers="2", info_subscribers="1"))


def test_a_recorded_closed_loop_becomes_a_dataset_with_the_same_returns_that_trains(hopper_model, tmp_path):
    from rosbags.rosbag2 import Reader

    bag = tmp_path / "run.bag"
    proc = run_cli("closed-loop", "--model", str(hopper_model), "--episodes", "2", "--seed", "3",
                   "--log-dir", str(tmp_path / "logs"), "--record-bag", str(bag), timeout=300)
    run = json.loads(proc.stdout.strip().splitlines()[-1])
    assert run["ok"], proc.stdout
    steps = sum(run["lengths"])
    with Reader(bag) as reader:  # the library's own reader: every topic is there, with the step counts
        counts = {c.topic: c.msgcount for c in reader.connections}
        assert reader.storage.metadata.custom["dmgdp.env_id"] == "Hopper-v5"
    assert counts["/transition"] == steps and counts["/observation"] == steps, proc.stdout
    assert counts["/policy_node/policy_info"] == steps and counts["/clock"] == steps, proc.stdout
    assert counts["/action"] >= steps, proc.stdout  # and the safe action the node sends as it stops
    assert not (tmp_path / "run.bag.partial").exists()

    root = tmp_path / "datasets"
    converted = json.loads(run_cli("bag2minari", str(bag), "--dataset-id", "rec/hopper-v0", "--root", str(root))
                           .stdout.strip().splitlines()[-1])
    assert converted["episodes"] == 2 and converted["transitions"] == steps
    np.testing.assert_allclose(converted["returns"], run["returns"], rtol=1e-12)
    out = tmp_path / "train"
    run_cli("train", "--dataset", "rec/hopper-v0", "--steps", "10", "--run-dir", str(out), "--eval-every", "0",
            *SMALL, "--set", "checkpoint_every=10", env_root=root)
    assert (out / "checkpoint.pt").is_file()
    again = run_cli("bag2minari", str(bag), "--dataset-id", "rec/hopper-v0", "--root", str(root), check=False)
    assert again.returncode != 0 and "already exists" in again.stderr
