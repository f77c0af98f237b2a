"""Minari loading, the neighbour pair at episode boundaries, normalisation, and bad datasets."""

import shutil

import numpy as np
import pytest
import torch

from dmgdp_core.data import Normalizer, load_dataset
from dmgdp_core.transitions import DatasetError, Episode, transitions_from_episodes
from dmgdp_core.replay import ReplayBuffer
from tests.helpers import SHARED_DATASETS


def test_load_by_id_and_by_path_agree(minari_env):
    by_id, info = load_dataset("test/hopper/random-v0")
    by_path, _ = load_dataset(str(minari_env / "test" / "hopper" / "random-v0"))
    np.testing.assert_array_equal(by_id.observations, by_path.observations)
    assert info.env_id == "Hopper-v5" and info.obs_dim == 11 and info.act_dim == 3
    assert info.ref_min_score == pytest.approx(-20.272305) and len(info.sha256) == 64
    assert info.transitions == len(by_id) >= 2000


def test_transitions_keep_termination_and_truncation_apart(minari_env):
    t, info = load_dataset("test/hopper/random-v0")
    assert t.terminals.any() and t.truncations.any()  # random Hopper falls, or hits the 50-step limit
    assert (t.truncations & ~t.terminals).any()  # pure time-limit ends exist and will bootstrap
    # every episode ends exactly where has_next is False
    ends = ~t.has_next
    assert ends.sum() == info.episodes
    assert np.all(ends[t.terminals | t.truncations])


def test_neighbour_pair_is_the_next_step_of_the_same_episode():
    obs = np.arange(4 * 2, dtype=np.float32).reshape(4, 2)
    ep1 = Episode(obs, np.array([[0.1], [0.2], [0.3]]), np.zeros(3), np.array([0, 0, 1], bool), np.zeros(3, bool))
    ep2 = Episode(obs[:3] + 100, np.array([[-0.5], [-0.6]]), np.zeros(2), np.zeros(2, bool), np.array([0, 1], bool))
    t = transitions_from_episodes([ep1, ep2], np.array([-1.0]), np.array([1.0]))
    np.testing.assert_allclose(t.next_actions[:, 0], [0.2, 0.3, 0.3, -0.6, -0.6])
    np.testing.assert_array_equal(t.has_next, [True, True, False, True, False])
    np.testing.assert_array_equal(t.next_observations[2], obs[3])  # s' of the last step is the final state
    np.testing.assert_array_equal(t.observations[3], obs[0] + 100)  # no mixing across episodes
    np.testing.assert_array_equal(t.terminals, [False, False, True, False, False])
    np.testing.assert_array_equal(t.truncations, [False, False, False, False, True])


def test_actions_are_scaled_to_the_unit_box():
    ep = Episode(np.zeros((3, 1)), np.array([[0.0], [4.0]]), np.zeros(2), np.zeros(2, bool), np.array([0, 1], bool))
    t = transitions_from_episodes([ep], np.array([0.0]), np.array([4.0]))
    np.testing.assert_allclose(t.actions[:, 0], [-1.0, 1.0])


def test_normalizer_and_replay_buffer(minari_env):
    t, _ = load_dataset("test/hopper/random-v0")
    norm = Normalizer.fit(t.observations)
    z = norm.normalize(t.observations)
    np.testing.assert_allclose(z.mean(0), 0, atol=1e-3)
    assert Normalizer.from_dict(norm.to_dict()).obs_std.tolist() == norm.obs_std.tolist()
    buf = ReplayBuffer(t, norm, reward_scale=4.0, reward_shift=-0.5)
    batch = buf.sample(64, torch.Generator().manual_seed(0))
    assert batch.obs.shape == (64, 11) and batch.act.shape == (64, 3) and batch.reward.shape == (64,)
    assert set(batch.not_done.unique().tolist()) <= {0.0, 1.0}
    full = buf.sample(len(t) * 3, torch.Generator().manual_seed(0))
    assert full.mask.min() == 0.0 and full.not_done.min() == 0.0
    np.testing.assert_allclose(buf.data[:, 14].numpy(), (t.rewards - 0.5) * 4.0, rtol=1e-6)


def test_missing_dataset_names_what_was_expected(minari_env):
    with pytest.raises(DatasetError, match="not found.*MINARI_DATASETS_PATH"):
        load_dataset("test/nothing/here-v0")


def test_empty_and_malformed_episodes_are_refused():
    with pytest.raises(DatasetError, match="no episodes"):
        transitions_from_episodes([], np.array([-1.0]), np.array([1.0]))
    short = Episode(np.zeros((2, 1)), np.zeros((2, 1)), np.zeros(2), np.zeros(2, bool), np.zeros(2, bool))
    with pytest.raises(DatasetError, match="expected 3 observations for 2 actions"):
        transitions_from_episodes([short], np.array([-1.0]), np.array([1.0]))
    nan = Episode(np.zeros((3, 1)), np.zeros((2, 1)), np.array([0.0, np.nan]), np.zeros(2, bool), np.zeros(2, bool))
    with pytest.raises(DatasetError, match="rewards hold NaN"):
        transitions_from_episodes([nan], np.array([-1.0]), np.array([1.0]))


def test_corrupt_data_file_is_refused(minari_env, tmp_path):
    copy = tmp_path / "broken"
    shutil.copytree(minari_env / "test" / "hopper" / "random-v0", copy)
    data_file = copy / "data" / "main_data.hdf5"
    data_file.write_bytes(data_file.read_bytes()[:200])
    with pytest.raises(DatasetError, match="broken"):
        load_dataset(str(copy))


@pytest.mark.skipif(not SHARED_DATASETS.exists(), reason="../shared/datasets not present")
def test_shared_d4rl_protocol_dataset_loads(monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(SHARED_DATASETS))
    t, info = load_dataset("d4rlgen/halfcheetah/medium-v0")
    assert (info.obs_dim, info.act_dim, info.episodes, len(t)) == (17, 6, 200, 200_000)
    assert info.env_id == "HalfCheetah-v5" and not t.terminals.any() and t.truncations.sum() == 200
