import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

from sb3_road import MixedReplayBuffer, OfflineDataset
from tests.conftest import PointEnv, make_point_dataset

OBS = spaces.Box(-np.inf, np.inf, (2,), np.float32)
ACT = spaces.Box(-1, 1, (2,), np.float32)


def _buffer(dataset, **kwargs):
    return MixedReplayBuffer(1000, OBS, ACT, device="cpu", dataset=dataset, **kwargs)


def _fill(buffer, n, n_envs=1, reward=-7.0, done_every=None):
    for step in range(n):
        done = np.array([done_every is not None and (step + 1) % done_every == 0] * n_envs)
        buffer.add(
            np.full((n_envs, 2), 100.0, np.float32),
            np.full((n_envs, 2), 101.0, np.float32),
            np.zeros((n_envs, 2), np.float32),
            np.full(n_envs, reward, np.float32),
            done,
            [{} for _ in range(n_envs)],
        )


def test_all_offline_until_online_data(point_dataset):
    buffer = _buffer(point_dataset, offline_fraction=0.1)
    batch = buffer.sample(64)
    assert batch.is_offline.all() and batch.observations.shape == (64, 2)
    assert batch.is_offline.dtype == th.bool and batch.mc_returns.shape == (64, 1)


@pytest.mark.parametrize("fraction,batch_size", [(0.0, 64), (0.25, 64), (0.5, 256), (0.3, 10), (1.0, 32), (0.55, 7)])
def test_batch_composition_follows_offline_fraction(point_dataset, fraction, batch_size):
    buffer = _buffer(point_dataset, offline_fraction=fraction)
    _fill(buffer, 50)
    for _ in range(3):
        batch = buffer.sample(batch_size)
        n_offline = round(fraction * batch_size)
        assert int(batch.is_offline.sum()) == n_offline
        # online rows are the ones filled with 100.0
        online_rows = batch.observations[~batch.is_offline.squeeze(1)]
        assert len(online_rows) == batch_size - n_offline and (online_rows == 100.0).all()
        assert not (batch.observations[batch.is_offline.squeeze(1)] == 100.0).any()


def test_offline_fraction_can_change_at_any_time_and_is_checked(point_dataset):
    buffer = _buffer(point_dataset, offline_fraction=0.5)
    _fill(buffer, 10)
    buffer.offline_fraction = 0.2
    assert int(buffer.sample(100).is_offline.sum()) == 20
    for bad in (-0.1, 1.5):
        with pytest.raises(ValueError, match="offline_fraction must be in"):
            buffer.offline_fraction = bad
    with pytest.raises(ValueError, match="offline_fraction must be in"):
        _buffer(point_dataset, offline_fraction=2.0)
    assert buffer.offline_fraction == 0.2


def test_offline_only_context(point_dataset):
    buffer = _buffer(point_dataset, offline_fraction=0.0)
    _fill(buffer, 10)
    with buffer.offline_only():
        assert buffer.sample(32).is_offline.all()
    assert not buffer.sample(32).is_offline.any()


def test_buffer_mode_samples_uniformly_over_the_union(point_dataset):
    n_online = len(point_dataset)  # as many online as offline rows: about half of each batch
    buffer = MixedReplayBuffer(n_online, OBS, ACT, device="cpu", dataset=point_dataset, mode="buffer")
    _fill(buffer, n_online)
    np.random.seed(0)
    th.manual_seed(0)
    share = np.mean([buffer.sample(256).is_offline.float().mean().item() for _ in range(40)])
    assert 0.45 < share < 0.55
    with pytest.raises(ValueError, match="Unknown MixedReplayBuffer mode"):
        _buffer(point_dataset, mode="balanced")


def test_reward_transform_is_identical_for_offline_and_online(point_dataset):
    buffer = _buffer(point_dataset, offline_fraction=0.5, reward_scale=10.0, reward_bias=-5.0)
    _fill(buffer, 10, reward=1.0)
    batch = buffer.sample(200)
    online = batch.rewards[~batch.is_offline]
    assert th.allclose(online, th.full_like(online, 5.0))
    offline = batch.rewards[batch.is_offline]
    # the point dataset's rewards are 0 or 1
    assert set(offline.unique().tolist()) <= {-5.0, 5.0}


def test_online_mc_returns_are_filled_when_the_episode_ends(point_dataset):
    buffer = _buffer(point_dataset, gamma=0.5, offline_fraction=0.0)
    _fill(buffer, 3, reward=2.0, done_every=3)
    # terminal episode of 3 rewards of 2: G = 2 + 1 + 0.5, 2 + 1, 2
    np.testing.assert_allclose(buffer.mc_returns[:3, 0], [3.5, 3.0, 2.0])
    _fill(buffer, 2, reward=2.0)
    assert np.isneginf(buffer.mc_returns[3:5, 0]).all()
    # a time-limited end is cut too
    buffer.add(
        np.zeros((1, 2)),
        np.zeros((1, 2)),
        np.zeros((1, 2)),
        np.array([2.0]),
        np.array([True]),
        [{"TimeLimit.truncated": True}],
    )
    np.testing.assert_allclose(buffer.mc_returns[3:6, 0], [3.5, 3.0, 2.0])
    assert buffer.dones[5, 0] == 1 and buffer.timeouts[5, 0] == 1


def test_offline_mc_returns_use_scaled_rewards_and_the_sparse_rule():
    dataset = make_point_dataset()
    buffer = MixedReplayBuffer(10, OBS, ACT, device="cpu", dataset=dataset, gamma=0.99, reward_scale=10.0, reward_bias=-5.0)
    returns = buffer._offline["mc_returns"][:, 0]
    starts, ends = dataset.episode_starts, dataset.episode_ends
    failed = [i for i in range(dataset.num_episodes) if dataset.rewards[starts[i] : ends[i]].sum() == 0]
    succeeded = [i for i in range(dataset.num_episodes) if i not in failed]
    assert failed and succeeded
    # a failed episode of a binary task: -5 / (1 - 0.99) at every step
    np.testing.assert_allclose(returns[starts[failed[0]] : ends[failed[0]]], -500.0, rtol=1e-5)
    # a successful one ends with the scaled success reward at its terminal
    assert returns[ends[succeeded[0]] - 1] == pytest.approx(5.0)


def test_n_envs_and_episode_tracking_per_env(point_dataset):
    buffer = MixedReplayBuffer(100, OBS, ACT, device="cpu", n_envs=2, dataset=point_dataset, gamma=0.5, offline_fraction=0.0)
    for step in range(4):
        done = np.array([step == 1, step == 3])
        buffer.add(np.zeros((2, 2)), np.zeros((2, 2)), np.zeros((2, 2)), np.array([1.0, 2.0]), done, [{}, {}])
    np.testing.assert_allclose(buffer.mc_returns[:2, 0], [1.5, 1.0])
    assert np.isneginf(buffer.mc_returns[2:4, 0]).all()
    np.testing.assert_allclose(buffer.mc_returns[:4, 1], [3.75, 3.5, 3.0, 2.0])
    assert buffer.sample(16).observations.shape == (16, 2)


def test_actions_are_rescaled_to_unit_box_like_sb3():
    dataset = make_point_dataset(action_high=2.0)
    action_space = spaces.Box(-2, 2, (2,), np.float32)
    buffer = MixedReplayBuffer(10, OBS, action_space, device="cpu", dataset=dataset)
    np.testing.assert_allclose(buffer._offline["actions"], dataset.actions / 2.0, atol=1e-6)


def test_vec_normalize_normalizes_offline_and_online_at_sample_time(point_dataset):
    venv = VecNormalize(DummyVecEnv([PointEnv]), norm_reward=False)
    venv.obs_rms.mean = np.array([0.5, 0.5])
    venv.obs_rms.var = np.array([4.0, 4.0])
    buffer = _buffer(point_dataset, offline_fraction=0.5)
    _fill(buffer, 5)
    batch = buffer.sample(20, env=venv)
    online = batch.observations[~batch.is_offline.squeeze(1)]
    assert th.allclose(online, th.full_like(online, 10.0))  # (100 - 0.5) / 2, clipped at clip_obs=10)
    offline = batch.observations[batch.is_offline.squeeze(1)]
    normalized = (point_dataset.observations - 0.5) / np.sqrt(4.0 + venv.epsilon)
    distances = np.abs(offline.numpy()[:, None, :] - normalized[None]).max(axis=2).min(axis=1)
    assert distances.max() < 1e-5
    # raw data stays raw
    assert (buffer.observations[:5] == 100.0).all()


def test_spaces_mismatch_is_reported_at_construction(point_dataset):
    with pytest.raises(ValueError, match=r"dataset observations \(2,\).*environment observations \(5,\)"):
        MixedReplayBuffer(10, spaces.Box(-1, 1, (5,)), ACT, dataset=point_dataset)
    with pytest.raises(ValueError, match="FlattenObservation"):
        MixedReplayBuffer(10, spaces.Dict({"a": OBS}), ACT, dataset=point_dataset)
    with pytest.raises(ValueError, match="needs an offline dataset"):
        MixedReplayBuffer(10, OBS, ACT)


def test_offline_data_is_held_once(point_dataset):
    buffer = _buffer(point_dataset)
    # the buffer uses the dataset's arrays themselves
    assert np.shares_memory(buffer._offline["observations"], point_dataset.observations)
    assert np.shares_memory(buffer._offline["next_observations"], point_dataset.next_observations)


def test_pickled_buffer_carries_a_reference_not_the_arrays(tmp_path):
    import pickle

    dataset = make_point_dataset()
    path = tmp_path / "data.npz"
    dataset.to_npz(path)
    buffer = _buffer(OfflineDataset.from_npz(path))
    _fill(buffer, 5)
    blob = pickle.dumps(buffer)
    restored = pickle.loads(blob)
    assert restored.offline_size == len(dataset) and restored.pos == 5
    assert len(pickle.dumps(OfflineDataset.from_npz(path))) < 500


def test_buffer_mode_is_uniform_over_transitions_with_several_envs(point_dataset):
    # 4 envs: every online row holds 4 transitions
    buffer = MixedReplayBuffer(1000, OBS, ACT, device="cpu", n_envs=4, dataset=point_dataset, mode="buffer")
    _fill(buffer, len(point_dataset) // 4, n_envs=4)
    np.random.seed(1)
    th.manual_seed(1)
    share = np.mean([buffer.sample(256).is_offline.float().mean().item() for _ in range(40)])
    expected = len(point_dataset) / (len(point_dataset) + 4 * (len(point_dataset) // 4))
    assert abs(share - expected) < 0.05


def test_abandoned_episodes_keep_unbounded_returns(point_dataset):
    buffer = _buffer(point_dataset, gamma=0.5, offline_fraction=0.0)
    _fill(buffer, 3, reward=1.0)  # an episode cut short by an env reset without a done
    buffer.abandon_episodes()
    _fill(buffer, 2, reward=2.0, done_every=2)
    assert np.isneginf(buffer.mc_returns[:3, 0]).all()
    np.testing.assert_allclose(buffer.mc_returns[3:5, 0], [3.0, 2.0])


def test_multi_dimensional_box_observations():
    rng = np.random.default_rng(0)
    n = 30
    observations = rng.standard_normal((n, 2, 3)).astype(np.float32)
    dataset = OfflineDataset(
        observations, rng.uniform(-1, 1, (n, 2)), np.zeros(n), observations, np.zeros(n, bool), np.arange(n) % 10 == 9
    )
    space = spaces.Box(-np.inf, np.inf, (2, 3), np.float32)
    buffer = MixedReplayBuffer(10, space, ACT, device="cpu", dataset=dataset, offline_fraction=0.5)
    buffer.add(np.ones((1, 2, 3)), np.ones((1, 2, 3)), np.zeros((1, 2)), np.zeros(1), np.zeros(1), [{}])
    batch = buffer.sample(8)
    assert batch.observations.shape == (8, 2, 3) and (batch.observations[4:] == 1.0).all()


@pytest.mark.parametrize("dtype", [np.float32, np.float64, np.uint8])
def test_take_rows_equals_fancy_indexing_for_every_source_dtype(dtype):
    from sb3_road.common.buffers import _take_rows

    rng = np.random.default_rng(0)
    source = (rng.uniform(0, 255, (50, 3, 2))).astype(dtype)
    indices = rng.integers(0, 50, 17)
    out = np.full((20, 3, 2), -1.0, dtype=np.float32)
    _take_rows(source, indices, out[3:])
    np.testing.assert_array_equal(out[3:], source[indices].astype(np.float32))
    assert (out[:3] == -1.0).all()


def _indexed_dataset(n=200):
    """Transition i: obs (i, -i), action (i, -i) / n, reward i, next obs (i + 0.5, -i), terminal every 50th."""
    i = np.arange(n, dtype=np.float32)
    obs = np.stack([i, -i], axis=1)
    return OfflineDataset.from_arrays(
        observations=obs,
        actions=obs / n,
        rewards=i,
        terminals=(np.arange(n) % 50) == 49,
        timeouts=np.zeros(n, bool),
        next_observations=obs + np.array([0.5, 0.0], np.float32),
    )


@pytest.mark.parametrize("fraction", [1.0, 0.5, 0.0])
def test_accelerator_gather_path_serves_whole_transitions(fraction):
    # the path an accelerator takes (offline copy on the device, drawn and gathered there), forced on CPU tensors
    buffer = _buffer(_indexed_dataset(), offline_fraction=fraction, reward_scale=2.0, reward_bias=1.0)
    assert buffer._offline_on_device is None  # a CPU buffer gathers on the host
    buffer._offline_on_device = buffer._offline_tensors(th.device("cpu"))
    _fill(buffer, 30, reward=-7.0, done_every=10)
    buffer.timeouts[19, 0] = 1.0  # one online time limit: not a termination
    host = _buffer(_indexed_dataset(), offline_fraction=fraction)
    _fill(host, 30)
    reference = host.sample(64)
    batch = buffer.sample(64)
    for field in ("observations", "actions", "next_observations", "dones", "rewards", "mc_returns", "is_offline"):
        assert getattr(batch, field).shape == getattr(reference, field).shape, field
        assert getattr(batch, field).dtype == getattr(reference, field).dtype, field
    n_offline = round(fraction * 64)
    assert batch.is_offline[:n_offline].all() and not batch.is_offline[n_offline:].any()
    offline = slice(0, n_offline)
    index = batch.observations[offline, 0]
    assert th.equal(batch.observations[offline, 1], -index)
    assert th.allclose(batch.actions[offline], batch.observations[offline] / 200)
    assert th.equal(batch.next_observations[offline, 0], index + 0.5)
    assert th.equal(batch.rewards[offline, 0], index * 2.0 + 1.0)
    assert th.equal(batch.dones[offline, 0], ((index % 50) == 49).float())
    assert th.isfinite(batch.mc_returns[offline]).all()
    online = slice(n_offline, 64)
    assert (batch.observations[online] == 100.0).all() and (batch.next_observations[online] == 101.0).all()
    assert (batch.rewards[online] == -7.0 * 2.0 + 1.0).all()
    assert th.isfinite(batch.mc_returns[online]).all()  # the 30 steps are three finished episodes
    if fraction == 0.0:
        # the dones at steps 9, 19 and 29; step 19 was a time limit: 2 in 30 online rows end the bootstrap
        rate = th.stack([buffer.sample(64).dones.mean() for _ in range(50)]).mean().item()
        assert abs(rate - 2 / 30) < 0.02


def _episode(buffer, rewards, last="terminal"):
    """Add one episode of the given rewards; its last step is a terminal, a time limit or (None) no end."""
    for step, reward in enumerate(rewards):
        end = step == len(rewards) - 1 and last is not None
        info = {"TimeLimit.truncated": True} if end and last == "timeout" else {}
        buffer.add(np.zeros((1, 2)), np.zeros((1, 2)), np.zeros((1, 2)), np.array([reward]), np.array([end]), [info])


def test_online_returns_of_an_episode_that_wraps_around_the_ring(point_dataset):
    buffer = MixedReplayBuffer(5, OBS, ACT, device="cpu", dataset=point_dataset, gamma=0.5)
    _episode(buffer, [7.0, 7.0, 7.0])  # rows 0-2
    _episode(buffer, [1.0, 2.0, 3.0, 4.0])  # rows 3, 4, then 0, 1 (over the first episode's start)
    assert buffer.full and buffer.pos == 2
    # G = 4; 3 + 2 = 5; 2 + 2.5 = 4.5; 1 + 2.25 = 3.25, in the rows the steps went to
    np.testing.assert_allclose(buffer.mc_returns[[3, 4, 0, 1], 0], [3.25, 4.5, 5.0, 4.0])
    assert buffer.mc_returns[2, 0] == pytest.approx(7.0)  # the first episode's last step, still held


def test_online_returns_of_an_episode_longer_than_the_buffer(point_dataset):
    buffer = MixedReplayBuffer(4, OBS, ACT, device="cpu", dataset=point_dataset, gamma=0.5)
    _episode(buffer, [1.0, 2.0, 3.0, 4.0, 5.0, 6.0])  # steps 0-5 go to rows 0, 1, 2, 3, 0, 1
    # the last four steps are held (rows 2, 3, 0, 1); their returns-to-go need no evicted step: 7, 8, 8, 6
    np.testing.assert_allclose(buffer.mc_returns[[2, 3, 0, 1], 0], [7.0, 8.0, 8.0, 6.0])
    assert buffer._episode_lengths[0] == 0


@pytest.mark.parametrize("bootstrap", [True, False])
def test_online_timeout_bootstrap(point_dataset, bootstrap):
    buffer = _buffer(point_dataset, gamma=0.5, timeout_bootstrap=bootstrap, failure_reward=None)
    _episode(buffer, [1.0, 1.0, 2.0], last="timeout")
    _episode(buffer, [1.0, 1.0, 2.0], last="terminal")
    # a time limit: bootstrapped with its last reward forever (2 / (1 - 0.5) = 4) or cut; a terminal is always cut
    expected = [2.5, 3.0, 4.0] if bootstrap else [2.0, 2.0, 2.0]
    np.testing.assert_allclose(buffer.mc_returns[:3, 0], expected)
    np.testing.assert_allclose(buffer.mc_returns[3:6, 0], [2.0, 2.0, 2.0])


def test_online_sparse_failure_rule(point_dataset):
    # the dataset's rewards are 0 and 1: a step of raw reward 0 is a failure, scaled to 10 * 0 - 5 = -5
    assert np.isin(point_dataset.rewards, (0.0, 1.0)).all()
    buffer = _buffer(point_dataset, gamma=0.9, reward_scale=10.0, reward_bias=-5.0)
    assert buffer.failure_reward == -5.0
    _episode(buffer, [0.0, 0.0], last="timeout")  # all failures: -5 / (1 - 0.9) at every step, whatever the length
    _episode(buffer, [0.0, 1.0], last="terminal")  # a success at the end: the plain discounted sum of -5, 5
    np.testing.assert_allclose(buffer.mc_returns[:2, 0], [-50.0, -50.0], rtol=1e-6)
    np.testing.assert_allclose(buffer.mc_returns[2:4, 0], [-5.0 + 0.9 * 5.0, 5.0], rtol=1e-6)
    # no rule where the rewards are not binary
    dense = make_point_dataset()
    dense.rewards[:] = dense.rewards + 0.5
    off = _buffer(dense, gamma=0.9)
    assert off.failure_reward is None
    _episode(off, [0.5, 0.5], last="timeout")
    np.testing.assert_allclose(off.mc_returns[:2, 0], [0.5 + 0.9 * 0.5, 0.5], rtol=1e-6)


def test_a_buffer_without_its_dataset_says_so_even_for_online_only_batches():
    from sb3_road.common.datasets import MissingDataset

    with pytest.warns(UserWarning, match="was not saved with it"):
        buffer = MixedReplayBuffer(10, OBS, ACT, device="cpu", dataset=MissingDataset("a lost file"), offline_fraction=0.0)
    buffer.add(np.zeros((1, 2)), np.zeros((1, 2)), np.zeros((1, 2)), np.zeros(1), np.zeros(1), [{}])
    with pytest.raises(ValueError, match=r"has no offline data .* call model.replay_buffer.set_dataset\(dataset\) first"):
        buffer.sample(4)


def test_gamma_one_with_a_rule_that_sums_forever_is_refused(point_dataset):
    # PointEnv's data is 0/1: failure_reward="auto" applies the all-failure rule, failure / (1 - gamma)
    with pytest.raises(ValueError, match="needs gamma < 1"):
        _buffer(point_dataset, gamma=1.0)
    _buffer(point_dataset, gamma=1.0, failure_reward=None)  # plain sums: fine


def test_a_pickled_buffer_takes_the_device_it_is_given_after_loading(tmp_path):
    # SB3's load_replay_buffer sets the device after unpickling: a buffer saved on a GPU loads on a CPU machine,
    # and gathers its batches where it is then
    import pickle

    path = str(tmp_path / "point.npz")
    make_point_dataset(n_episodes=4).to_npz(path)
    buffer = _buffer(path, offline_fraction=0.5)
    buffer.device = th.device("cuda")  # as saved on a GPU machine: unpickling must not touch CUDA
    loaded = pickle.loads(pickle.dumps(buffer))
    loaded.device = th.device("cpu")
    loaded.add(np.zeros((1, 2)), np.zeros((1, 2)), np.zeros((1, 2)), np.zeros(1), np.zeros(1), [{}])
    batch = loaded.sample(8)
    assert batch.observations.device.type == "cpu" and loaded._offline_on_device is None
