import numpy as np
import pytest
from gymnasium import spaces

from sb3_road import OfflineDataset
from sb3_road.common.minari_io import flatten_batch


def _arrays(n=10):
    rng = np.random.default_rng(0)
    return dict(
        observations=rng.standard_normal((n, 3)).astype(np.float32),
        actions=rng.uniform(-1, 1, (n, 2)).astype(np.float32),
        rewards=np.arange(n, dtype=np.float32),
        terminals=np.zeros(n, dtype=bool),
        timeouts=(np.arange(n) % 5 == 4),
    )


def test_from_arrays_without_next_observations_drops_timeout_rows():
    data = _arrays()
    dataset = OfflineDataset.from_arrays(**data)
    # rows 4 and 9 end a time-limited episode: no successor, dropped (as D4RL's qlearning_dataset)
    assert len(dataset) == 8
    np.testing.assert_array_equal(dataset.next_observations[0], data["observations"][1])
    np.testing.assert_array_equal(dataset.episode_ends, [4, 8])
    assert dataset.timeouts[3] and dataset.timeouts[7] and not dataset.terminals.any()
    np.testing.assert_allclose(dataset.episode_returns(), [0 + 1 + 2 + 3, 5 + 6 + 7 + 8])


def test_episode_boundaries_and_scores():
    data = _arrays()
    data["terminals"][2] = True
    dataset = OfflineDataset.from_arrays(**data, next_observations=data["observations"], ref_min_score=1.0, ref_max_score=3.0)
    np.testing.assert_array_equal(dataset.episode_ends, [3, 5, 10])
    np.testing.assert_allclose(dataset.normalized_score(np.array([1.0, 2.0, 5.0])), [0.0, 0.5, 2.0])
    assert dataset.has_reference_scores
    with pytest.raises(ValueError, match="no reference scores"):
        OfflineDataset.from_arrays(**data).normalized_score(1.0)


def test_npz_round_trip(tmp_path):
    data = _arrays()
    path = tmp_path / "data.npz"
    np.savez(path, **data, next_observations=data["observations"], ref_min_score=0.0, ref_max_score=9.0)
    dataset = OfflineDataset.from_npz(path)
    assert len(dataset) == 10 and dataset.ref_max_score == 9.0 and dataset.source == str(path)
    assert OfflineDataset.load(str(path)).num_episodes == 2


@pytest.mark.parametrize("field", ["observations", "actions", "rewards"])
def test_nan_is_rejected_with_count_and_field(field):
    data = _arrays()
    data[field] = data[field].copy()
    data[field].reshape(-1)[[0, 3]] = np.nan
    with pytest.raises(ValueError, match=rf"2 NaN/inf values in '{field}'"):
        OfflineDataset.from_arrays(**data, next_observations=data["observations"])


def test_empty_dataset_is_rejected():
    with pytest.raises(ValueError, match="empty"):
        OfflineDataset.from_arrays(np.zeros((0, 3)), np.zeros((0, 2)), np.zeros(0), np.zeros(0))


def test_space_mismatch_prints_both_shapes():
    dataset = OfflineDataset.from_arrays(**_arrays())
    with pytest.raises(ValueError, match=r"dataset observations \(3,\).*environment observations \(4,\)"):
        dataset.check_spaces(spaces.Box(-1, 1, (4,)), spaces.Box(-1, 1, (2,)))


def test_actions_outside_bounds_are_rejected_and_can_be_clipped():
    data = _arrays()
    data["actions"][0, 0] = 1.5
    dataset = OfflineDataset.from_arrays(**data)
    action_space = spaces.Box(-1, 1, (2,))
    with pytest.raises(ValueError, match="1 dataset actions lie outside the action bounds"):
        dataset.check_spaces(spaces.Box(-np.inf, np.inf, (3,)), action_space)
    dataset.clip_actions(action_space).check_spaces(spaces.Box(-np.inf, np.inf, (3,)), action_space)
    assert dataset.actions.max() == 1.0


def test_corrupt_and_missing_files(tmp_path):
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip file")
    with pytest.raises(ValueError, match="Could not read"):
        OfflineDataset.from_npz(bad)
    with pytest.raises(ValueError, match="No such dataset file"):
        OfflineDataset.from_npz(tmp_path / "missing.npz")
    np.savez(tmp_path / "partial.npz", observations=np.zeros((3, 2)))
    with pytest.raises(ValueError, match="lacks the arrays"):
        OfflineDataset.from_npz(tmp_path / "partial.npz")


def test_unknown_minari_id_lists_local_datasets_and_never_downloads():
    with pytest.raises(ValueError, match=r"not in the local store.*Local datasets: none.*minari download"):
        OfflineDataset.from_minari("D4RL/door/human-v2")


def _write_minari_dataset(dataset_id, observation_space, make_obs, n_episodes=3, length=5):
    import minari
    from minari.data_collector import EpisodeBuffer

    action_space = spaces.Box(-1, 1, (2,), np.float32)
    buffers = []
    for episode in range(n_episodes):
        observations = make_obs(length + 1, episode)
        terminations = np.zeros(length, dtype=bool)
        terminations[-1] = episode == 0
        buffers.append(
            EpisodeBuffer(
                observations=observations,
                actions=np.full((length, 2), 0.5, dtype=np.float32),
                rewards=np.arange(length, dtype=np.float32) + episode,
                terminations=terminations,
                truncations=~terminations & (np.arange(length) == length - 1),
                infos={},
            )
        )
    dataset = minari.create_dataset_from_buffers(
        dataset_id=dataset_id,
        buffer=buffers,
        observation_space=observation_space,
        action_space=action_space,
        algorithm_name="test",
        author="sb3_road",
        author_email="none@example.com",
        code_permalink="none",
        description="test dataset",
    )
    # without an env spec, minari does not write the reference scores itself
    dataset.storage.update_metadata({"ref_min_score": 0.0, "ref_max_score": 10.0})
    return dataset


def test_from_minari_flattens_dict_observations_like_gymnasium():
    # AntMaze-like: achieved_goal, desired_goal, observation
    space = spaces.Dict(
        {
            "achieved_goal": spaces.Box(-np.inf, np.inf, (2,), np.float64),
            "desired_goal": spaces.Box(-np.inf, np.inf, (2,), np.float64),
            "observation": spaces.Box(-np.inf, np.inf, (4,), np.float64),
        }
    )

    def make_obs(n, episode):
        rng = np.random.default_rng(episode)
        return {key: rng.standard_normal((n, *sub.shape)) for key, sub in space.spaces.items()}

    _write_minari_dataset("test/antmaze-like-v0", space, make_obs)
    dataset = OfflineDataset.from_minari("test/antmaze-like-v0")
    assert dataset.observations.shape == (15, 8) and dataset.source == "test/antmaze-like-v0"
    assert (dataset.ref_min_score, dataset.ref_max_score) == (0.0, 10.0)
    np.testing.assert_array_equal(dataset.episode_ends, [5, 10, 15])
    assert dataset.terminals[4] and not dataset.terminals[9] and dataset.timeouts[9]
    expected = make_obs(6, 1)
    first = {key: value[0] for key, value in expected.items()}
    np.testing.assert_allclose(dataset.observations[5], spaces.flatten(space, first).astype(np.float32))
    second = {key: value[1] for key, value in expected.items()}
    np.testing.assert_allclose(dataset.next_observations[5], spaces.flatten(space, second).astype(np.float32))
    np.testing.assert_allclose(dataset.rewards[5:10], np.arange(5) + 1)


def test_flatten_batch_matches_gymnasium_on_nested_kitchen_like_goals():
    goal = spaces.Dict({"microwave": spaces.Box(-np.inf, np.inf, (1,)), "kettle": spaces.Box(-np.inf, np.inf, (7,))})
    space = spaces.Dict({"achieved_goal": goal, "desired_goal": goal, "observation": spaces.Box(-np.inf, np.inf, (5,))})
    sample = space.sample()
    batch = {
        "achieved_goal": {key: value[None] for key, value in sample["achieved_goal"].items()},
        "desired_goal": {key: value[None] for key, value in sample["desired_goal"].items()},
        "observation": sample["observation"][None],
    }
    np.testing.assert_allclose(flatten_batch(space, batch)[0], spaces.flatten(space, sample), rtol=1e-6)


def test_from_minari_reads_a_dataset_folder(tmp_path):
    space = spaces.Box(-np.inf, np.inf, (3,), np.float32)
    _write_minari_dataset("test/flat-v0", space, lambda n, e: np.full((n, 3), e, dtype=np.float32))
    import os

    folder = os.path.join(os.environ["MINARI_DATASETS_PATH"], "test", "flat-v0")
    dataset = OfflineDataset.from_minari(folder)
    assert len(dataset) == 15
    with pytest.raises(ValueError, match="not a Minari dataset"):
        OfflineDataset.from_minari(str(tmp_path))


def test_to_npz_round_trip(tmp_path):
    data = _arrays()
    data["terminals"][2] = True
    dataset = OfflineDataset.from_arrays(
        **data, next_observations=data["observations"] + 1, ref_min_score=0.0, ref_max_score=4.0
    )
    loaded = OfflineDataset.from_npz(dataset.to_npz(tmp_path / "d.npz"))
    for field in ("observations", "actions", "rewards", "next_observations", "terminals", "timeouts", "episode_ends"):
        np.testing.assert_array_equal(getattr(loaded, field), getattr(dataset, field))
    assert (loaded.ref_min_score, loaded.ref_max_score) == (0.0, 4.0)


def test_from_arrays_length_mismatch_names_the_field():
    data = _arrays()
    data["rewards"] = data["rewards"][:-1]
    with pytest.raises(ValueError, match="'rewards' has 9"):
        OfflineDataset.from_arrays(**data)


def test_sources_are_absolute_and_clipping_survives_a_reload(tmp_path, monkeypatch):
    import pickle

    data = _arrays()
    data["actions"][0, 0] = 3.0
    monkeypatch.chdir(tmp_path)
    np.savez("d.npz", **data)
    dataset = OfflineDataset.from_npz("d.npz")
    assert dataset.source == str(tmp_path / "d.npz")
    dataset.clip_actions(spaces.Box(-1, 1, (2,)))
    monkeypatch.chdir("/")
    reloaded = pickle.loads(pickle.dumps(dataset))
    assert reloaded is not dataset and reloaded.actions.max() == 1.0


def test_deepcopy_shares_the_dataset():
    import copy

    dataset = OfflineDataset.from_arrays(**_arrays())
    config = copy.deepcopy({"dataset": dataset})
    assert config["dataset"] is dataset
