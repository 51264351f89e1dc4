import os
import zipfile

import numpy as np
import pytest
import torch as th

from sb3_road import CQL, CalQL, OfflineDataset
from tests.conftest import make_point_dataset


def _npz_dataset(tmp_path, repeat=200):
    base = make_point_dataset()
    arrays = dict(
        observations=np.tile(base.observations, (repeat, 1)),
        actions=np.tile(base.actions, (repeat, 1)),
        rewards=np.tile(base.rewards, repeat),
        terminals=np.tile(base.terminals, repeat),
        timeouts=np.tile(base.timeouts, repeat),
        next_observations=np.tile(base.next_observations, (repeat, 1)),
        ref_min_score=0.0,
        ref_max_score=1.0,
    )
    path = tmp_path / "dataset.npz"
    np.savez(path, **arrays)
    return OfflineDataset.from_npz(path)


@pytest.mark.parametrize("cls", [CQL, CalQL])
def test_save_load_round_trip_with_lagrange(tmp_path, point_env, cls):
    dataset = _npz_dataset(tmp_path)
    model = cls(
        "MlpPolicy",
        point_env,
        replay_buffer_kwargs=dict(dataset=dataset, offline_fraction=0.3),
        policy_kwargs=dict(net_arch=[16]),
        cql_lagrange=True,
        cql_target_action_gap=-10.0,
        batch_size=16,
        cql_n_actions=2,
        reward_scale=2.0,
        train_freq=1,
        gradient_steps=1,
        seed=0,
    )
    model.pretrain(5)
    model.learn(10)
    # log(alpha') starts at 1.0; with a target gap far below the regulariser it grows at every step
    assert model.log_alpha_prime.item() > 1.0 + 1e-3
    path = tmp_path / "model.zip"
    model.save(path)
    # the offline arrays are not in the archive
    offline_bytes = dataset.observations.nbytes + dataset.next_observations.nbytes + dataset.actions.nbytes
    assert offline_bytes > 400_000
    assert os.path.getsize(path) < 100_000
    with zipfile.ZipFile(path) as archive:
        assert "alpha_prime_optimizer.pth" in archive.namelist()

    loaded = cls.load(path, env=point_env)
    assert th.equal(loaded.log_alpha_prime, model.log_alpha_prime)
    assert (
        loaded.alpha_prime_optimizer.state_dict()["state"][0]["step"]
        == model.alpha_prime_optimizer.state_dict()["state"][0]["step"]
    )
    saved, restored = model.policy.state_dict(), loaded.policy.state_dict()
    assert saved.keys() == restored.keys()
    for name, value in saved.items():
        assert th.equal(value, restored[name]), name
    obs = np.array([[0.3, 0.1]], dtype=np.float32)
    np.testing.assert_array_equal(model.predict(obs, deterministic=True)[0], loaded.predict(obs, deterministic=True)[0])
    # the buffer was rebuilt from the dataset's source, with the same settings
    assert loaded.replay_buffer.offline_size == len(dataset)
    assert loaded.replay_buffer.offline_fraction == 0.3 and loaded.replay_buffer.reward_scale == 2.0
    assert loaded.cql_lagrange and loaded.cql_n_actions == 2
    updates = loaded._n_updates
    loaded.learn(5)
    assert loaded.num_timesteps == 5 and loaded._n_updates == updates + 5
    assert loaded.log_alpha_prime.item() != model.log_alpha_prime.item()  # the restored optimizer goes on stepping


def test_in_memory_dataset_is_not_saved(tmp_path, point_env, point_dataset):
    model = CalQL("MlpPolicy", point_env, replay_buffer_kwargs=dict(dataset=point_dataset), policy_kwargs=dict(net_arch=[8]))
    model.save(tmp_path / "model.zip")
    with pytest.warns(UserWarning, match="was not saved with it"):
        loaded = CalQL.load(tmp_path / "model.zip", env=point_env)
    assert loaded.replay_buffer.offline_size == 0
    with pytest.raises(ValueError, match="has no offline data"):
        loaded.replay_buffer.sample(4)
    loaded.replay_buffer.set_dataset(point_dataset)
    assert loaded.replay_buffer.sample(4).is_offline.all()
    # or passed again at load time
    again = CalQL.load(
        tmp_path / "model.zip", env=point_env, custom_objects={"replay_buffer_kwargs": dict(dataset=point_dataset)}
    )
    assert again.replay_buffer.offline_size == len(point_dataset)


def test_save_and_load_replay_buffer(tmp_path, point_env):
    dataset = _npz_dataset(tmp_path)
    model = CQL(
        "MlpPolicy",
        point_env,
        buffer_size=100,
        replay_buffer_kwargs=dict(dataset=dataset),
        policy_kwargs=dict(net_arch=[8]),
        batch_size=8,
        cql_n_actions=2,
        train_freq=1,  # 12 steps exactly (the default episode loop collects whole episodes)
    )
    model.learn(12)
    model.save_replay_buffer(tmp_path / "buffer.pkl")
    # the online part (100 rows) is saved, the offline part (> 400 kB) is not
    assert os.path.getsize(tmp_path / "buffer.pkl") < 50_000
    # loaded into a fresh model, whose own buffer is empty
    fresh = CQL(
        "MlpPolicy", point_env, buffer_size=100, replay_buffer_kwargs=dict(dataset=dataset), policy_kwargs=dict(net_arch=[8])
    )
    assert fresh.replay_buffer.pos == 0
    fresh.load_replay_buffer(tmp_path / "buffer.pkl")
    buffer, saved = fresh.replay_buffer, model.replay_buffer
    assert buffer is not saved and buffer.pos == 12 and buffer.offline_size == len(dataset)
    for name in ("observations", "actions", "rewards", "dones", "mc_returns", "_episode_lengths"):
        np.testing.assert_array_equal(getattr(buffer, name), getattr(saved, name), err_msg=name)
    assert np.abs(buffer.observations[:12]).sum() > 0
    np.testing.assert_array_equal(buffer._offline["observations"], saved._offline["observations"])
    # the reloaded buffer serves mixed batches
    batch = buffer.sample(64)
    assert batch.is_offline.any() and not batch.is_offline.all()
