import csv
import os
import warnings

import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from scipy.stats import chisquare
from stable_baselines3.common.logger import configure

from sb3_road import CalQL, OfflineDataset, ROADCallback
from sb3_road.cli import main
from sb3_road.common.balanced_replay import BalancedReplayBuffer, DensityRatioEstimator, SumTree
from sb3_road.common.callbacks import BalancedReplayCallback
from sb3_road.mixing import BalancedReplaySettings, parse_mixing_spec
from tests.conftest import POINT_ENV_ID, PointEnv, make_point_dataset

th.set_num_threads(1)

OBS = spaces.Box(-np.inf, np.inf, (2,), np.float32)
ACT = spaces.Box(-1.0, 1.0, (2,), np.float32)


def _add_online(buffer, n, rng, center=0.0):
    for _ in range(n):
        obs = (center + 0.3 * rng.standard_normal((1, 2))).astype(np.float32)
        action = np.clip(center + 0.3 * rng.standard_normal((1, 2)), -1, 1).astype(np.float32)
        buffer.add(obs, obs, action, np.zeros(1), np.zeros(1), [{}])


# ---------------------------------------------------------------------------------------------- the sum-tree
def test_sum_tree_draws_in_proportion_to_the_priorities():
    rng = np.random.default_rng(0)
    priorities = rng.uniform(0.0, 3.0, size=37)
    priorities[[3, 20, 36]] = 0.0
    tree = SumTree(len(priorities))
    tree.set_all(np.ones(len(priorities)))
    tree.update(np.arange(len(priorities)), priorities)  # updates, not the rebuild, must give the sums
    assert tree.total == pytest.approx(priorities.sum())
    draws = tree.sample(200_000, rng)
    counts = np.bincount(draws, minlength=len(priorities))
    assert counts[[3, 20, 36]].sum() == 0  # a zero priority is never drawn
    positive = priorities > 0
    expected = priorities[positive] / priorities.sum() * len(draws)
    assert chisquare(counts[positive], expected).pvalue > 1e-3


def test_sum_tree_updates_agree_with_a_rebuild():
    rng = np.random.default_rng(1)
    tree, rebuilt = SumTree(1000), SumTree(1000)
    leaves = np.zeros(1000)
    for _ in range(20):
        indices = rng.integers(0, 1000, size=64)  # repeats: the last value wins
        values = rng.uniform(0, 5, size=64)
        tree.update(indices, values)
        for index, value in zip(indices, values, strict=True):
            leaves[index] = value
        single = int(rng.integers(0, 1000))  # the one-leaf path of an env step's add()
        tree.update(np.array([single]), 2.5)
        leaves[single] = 2.5
    rebuilt.set_all(leaves)
    np.testing.assert_allclose(tree.nodes, rebuilt.nodes, rtol=1e-12)
    with pytest.raises(ValueError, match="non-negative"):
        tree.update(np.array([0]), np.array([-1.0]))


# ---------------------------------------------------------------------------------------------- the buffer
@pytest.mark.parametrize("fraction,first_batch_after", [(0.2, 1), (0.5, 1), (0.5, 50)])
def test_the_online_share_starts_near_init_online_fraction(point_dataset, fraction, first_batch_after):
    buffer = BalancedReplayBuffer(100, OBS, ACT, device="cpu", dataset=point_dataset, init_online_fraction=fraction)
    assert buffer.online_share_of_priorities() == 0.0
    # one transition (a step-based loop) or a whole episode (the Cal-QL authors' loop) before the first batch
    _add_online(buffer, first_batch_after, np.random.default_rng(0))
    # M * f / ((1 - f) * N) on each of the N unscored transitions: the online part holds exactly the share f
    assert buffer.online_share_of_priorities() == pytest.approx(fraction)
    np.random.seed(0)
    shares = [1.0 - buffer.sample(256).is_offline.float().mean().item() for _ in range(40)]
    standard_error = np.sqrt(fraction * (1 - fraction) / (256 * 40))
    assert abs(np.mean(shares) - fraction) < 4 * standard_error
    assert len(buffer.pop_sampled()) == 40 and buffer.pop_sampled() == []
    # scored transitions keep their priority; the unscored ones follow N
    first = buffer.offline_size
    buffer.update_priorities(np.array([first]), np.array([7.0]))
    _add_online(buffer, 10, np.random.default_rng(1))
    priorities = buffer.priorities()[first : first + buffer.online_size]
    assert priorities[0] == 7.0
    np.testing.assert_allclose(priorities[1:], buffer.new_online_priority())


def test_batches_draw_the_prioritised_rows(point_dataset):
    buffer = BalancedReplayBuffer(50, OBS, ACT, device="cpu", dataset=point_dataset)
    _add_online(buffer, 10, np.random.default_rng(0), center=0.5)
    # all the weight on offline row 7 and online row 3
    priorities = np.zeros(buffer.tree.n_leaves)
    priorities[[7, buffer.offline_size + 3]] = [1.0, 3.0]
    buffer.update_priorities(np.arange(buffer.tree.n_leaves), priorities)
    batch = buffer.sample(4000)
    offline = batch.is_offline.squeeze(1).numpy()
    np.testing.assert_array_equal(
        batch.observations[offline].numpy(), np.broadcast_to(point_dataset.observations[7], (offline.sum(), 2))
    )
    np.testing.assert_array_equal(
        batch.observations[~offline].numpy(), np.broadcast_to(buffer.observations[3, 0], ((~offline).sum(), 2))
    )
    assert abs(offline.mean() - 0.25) < 0.03
    ((leaves, offline_fraction),) = buffer.pop_sampled()
    assert offline_fraction == offline.mean() and set(leaves.tolist()) == {7, buffer.offline_size + 3}
    # pre-training draws uniformly from the offline data and leaves no batch to rescore
    with buffer.offline_only():
        assert bool(buffer.sample(64).is_offline.all())
    assert buffer.pop_sampled() == []


def test_draws_follow_the_priorities_of_scored_and_unscored_transitions():
    dataset = make_point_dataset(n_episodes=2)  # a few dozen offline transitions
    buffer = BalancedReplayBuffer(30, OBS, ACT, device="cpu", dataset=dataset, init_online_fraction=0.4)
    _add_online(buffer, 20, np.random.default_rng(0))
    rng = np.random.default_rng(1)
    leaves = np.concatenate([np.arange(0, buffer.offline_size, 2), buffer.offline_size + np.arange(0, 20, 3)])
    buffer.update_priorities(leaves, rng.uniform(0.2, 5.0, len(leaves)))  # the other online ones stay unscored
    assert 0 < buffer._n_unscored < 20
    expected = buffer.priorities()[: buffer.offline_size + 20]
    np.random.seed(0)
    draws = np.concatenate([buffer._draw_leaves(512) for _ in range(300)])
    counts = np.bincount(draws, minlength=len(expected))
    assert len(counts) == len(expected)
    assert chisquare(counts, expected / expected.sum() * len(draws)).pvalue > 1e-3


def test_a_ring_buffer_slot_that_is_overwritten_takes_the_new_priority(point_dataset):
    buffer = BalancedReplayBuffer(5, OBS, ACT, device="cpu", dataset=point_dataset)
    _add_online(buffer, 5, np.random.default_rng(0))
    first_leaf = buffer.offline_size
    buffer.update_priorities(np.array([first_leaf]), np.array([123.0]))
    _add_online(buffer, 1, np.random.default_rng(1))  # wraps around onto slot 0
    assert buffer.priorities()[first_leaf] == pytest.approx(buffer.new_online_priority())
    assert buffer.tree.priorities[first_leaf] == 0.0  # unscored again: its shared priority lives outside the tree
    assert buffer.online_size == 5


def test_a_new_dataset_keeps_the_online_priorities(point_dataset):
    buffer = BalancedReplayBuffer(20, OBS, ACT, device="cpu", dataset=point_dataset)
    _add_online(buffer, 5, np.random.default_rng(0))
    buffer.update_priorities(buffer.offline_size + np.arange(5), np.arange(1.0, 6.0))
    buffer.set_dataset(make_point_dataset(n_episodes=5, seed=1))
    assert buffer.offline_size < len(point_dataset)
    np.testing.assert_array_equal(buffer.tree.priorities[: buffer.offline_size], 1.0)
    np.testing.assert_array_equal(buffer.tree.priorities[buffer.offline_size :][:6], [1, 2, 3, 4, 5, 0])
    assert buffer.tree.total == pytest.approx(buffer.offline_size + 15)
    buffer.reset()
    assert buffer.tree.total == buffer.offline_size and buffer.online_size == 0


def test_bad_buffer_settings_are_named(point_dataset):
    with pytest.raises(ValueError, match="init_online_fraction"):
        BalancedReplayBuffer(10, OBS, ACT, dataset=point_dataset, init_online_fraction=1.0)
    with pytest.raises(ValueError, match="has no mode"):
        BalancedReplayBuffer(10, OBS, ACT, dataset=point_dataset, mode="buffer")


# ---------------------------------------------------------------------------------------------- the density ratio
def test_the_density_ratio_ranks_near_on_policy_offline_samples_first():
    """Controlled shift: half the offline data lies where the online data is, half far from it."""
    rng = np.random.default_rng(0)
    th.manual_seed(0)
    n = 2000
    near = rng.normal(0.5, 0.15, (n, 4)).astype(np.float32)
    far = rng.normal(-0.5, 0.15, (n, 4)).astype(np.float32)
    offline = np.clip(np.concatenate([near, far]), -1, 1)
    dataset = OfflineDataset.from_arrays(
        observations=offline[:, :2],
        actions=offline[:, 2:],
        rewards=np.zeros(2 * n),
        terminals=np.zeros(2 * n),
        timeouts=(np.arange(2 * n) % 100 == 99),
        next_observations=offline[:, :2],
    )
    buffer = BalancedReplayBuffer(1000, OBS, ACT, device="cpu", dataset=dataset)
    _add_online(buffer, 1000, rng, center=0.5)
    estimator = DensityRatioEstimator(4, net_arch=(64, 64), learning_rate=1e-3)
    for _ in range(300):
        estimator.update(
            buffer.state_actions(buffer.uniform_leaves(256, "offline")),
            buffer.state_actions(buffer.uniform_leaves(256, "online")),
        )
    with th.no_grad():
        w_near = estimator(*buffer.state_actions(np.arange(n))).numpy()
        w_far = estimator(*buffer.state_actions(np.arange(n, 2 * n))).numpy()
    # the probability that a near sample outranks a far one (AUC), and the ratio itself: d_on / d_off = 2 near, 0 far
    assert (w_near[:, None] > w_far[None, :]).mean() > 0.95
    assert 1.0 < np.median(w_near) < 4.0 and np.median(w_far) < 0.2


def test_priorities_are_the_tempered_normalised_ratio():
    th.manual_seed(0)
    estimator = DensityRatioEstimator(3, net_arch=(8,), temperature=5.0)
    offline = (th.randn(32, 2), th.rand(32, 1))
    online = (th.randn(32, 2) + 1, th.rand(32, 1))
    batch = (th.randn(16, 2) * 3, th.rand(16, 1))
    with th.no_grad():
        w_offline, w_batch = estimator(*offline), estimator(*batch)  # before the update step
    expected = (w_batch**0.2 / (w_offline**0.2).mean()).clamp(1e-3, 1e3).double().numpy()
    priorities, stats = estimator.update(offline, online, batch)
    np.testing.assert_allclose(priorities, expected, rtol=1e-5)
    assert stats["w_offline"] == pytest.approx(float(w_offline.mean()), rel=1e-5)
    with th.no_grad():
        assert not th.equal(estimator(*batch), w_batch)  # one gradient step was taken


# ---------------------------------------------------------------------------------------------- with an algorithm
def _model(dataset, **kwargs):
    return CalQL(
        "MlpPolicy",
        PointEnv(),
        replay_buffer_class=BalancedReplayBuffer,
        replay_buffer_kwargs=dict(dataset=dataset, init_online_fraction=0.3),
        batch_size=32,
        cql_n_actions=2,
        policy_kwargs=dict(net_arch=[16, 16]),
        seed=0,
        **kwargs,
    )


def test_a_run_rescores_the_batches_and_logs_the_offline_fraction(tmp_path, point_dataset):
    # several gradient steps per train() call: each one still draws with the priorities of the step before
    model = _model(point_dataset, train_freq=(20, "step"), gradient_steps=20)
    model.set_logger(configure(str(tmp_path), ["csv"]))
    model.pretrain(5)
    callback = BalancedReplayCallback(batch_size=32, net_arch=(16, 16))
    buffer = model.replay_buffer
    draw, not_rescored_at_draw = buffer._draw_leaves, []

    def recording_draw(n):
        not_rescored_at_draw.append(len(buffer._sampled))
        return draw(n)

    buffer._draw_leaves = recording_draw
    model.learn(60, callback=callback, log_interval=1)
    assert model._n_updates - 5 == 60 and len(not_rescored_at_draw) == 60
    assert set(not_rescored_at_draw) == {0}  # every earlier batch was rescored before the next draw
    # one network step per gradient step: every batch was rescored, the last one when training ended
    assert callback.estimator.optimizer.state_dict()["state"][0]["step"] == 60
    assert model.replay_buffer.before_sample is None and model.replay_buffer.pop_sampled() == []
    # the callback rewrote the priorities of the drawn online transitions, within the clip range
    scored = buffer.priorities()[buffer.offline_size : buffer.offline_size + buffer.online_size][~buffer._unscored[:60]]
    assert len(scored) > 30 and len(np.unique(scored)) > 10
    assert np.all((scored >= 1e-3) & (scored <= 1e3))
    assert buffer._n_unscored == int(buffer._unscored.sum()) == 60 - len(scored)
    offline = buffer.tree.priorities[: buffer.offline_size]
    assert np.any(offline != 1.0) and np.all((offline >= 1e-3) & (offline <= 1e3))
    with open(tmp_path / "progress.csv", newline="") as file:
        rows = [row for row in csv.DictReader(file) if row.get("br/offline_fraction")]
    assert rows and all(0.0 <= float(row["br/offline_fraction"]) <= 1.0 for row in rows)
    assert {"br/weight_loss", "br/w_offline", "br/w_online", "br/online_priority_share"} <= set(rows[0])


def test_a_dead_density_ratio_network_is_reported(tmp_path, point_dataset):
    # w = ReLU(last layer): with a very negative bias the output and its gradient are 0 everywhere, for good
    for dead in (False, True):
        model = _model(point_dataset, train_freq=(20, "step"), gradient_steps=20)
        model.pretrain(2)
        callback = BalancedReplayCallback(batch_size=32, net_arch=(16, 16))
        model.learn(1, callback=callback)  # builds the estimator
        model.set_logger(configure(str(tmp_path / str(dead)), ["csv"]))
        if dead:
            with th.no_grad():
                callback.estimator.net[-2].bias.fill_(-1e6)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            model.learn(40, callback=callback, log_interval=1, reset_num_timesteps=False)
        messages = [str(w.message) for w in caught if issubclass(w.category, RuntimeWarning)]
        assert len([m for m in messages if "density-ratio network outputs w = 0" in m]) == (1 if dead else 0)
        with open(tmp_path / str(dead) / "progress.csv", newline="") as file:
            flags = [float(row["br/dead_estimator"]) for row in csv.DictReader(file) if row.get("br/dead_estimator")]
        assert flags and (all(flag == 1.0 for flag in flags) if dead else all(flag < 1.0 for flag in flags))


def test_a_softplus_output_comes_back_where_a_relu_output_stays_dead():
    # the same network pushed far below 0: the ReLU gives w = 0 and no gradient for good, the softplus gives a small
    # w > 0 whose gradient lifts it again, towards the true ratio (1: both samples come from one distribution)
    rng = np.random.default_rng(0)
    samples = [th.as_tensor(rng.normal(size=(256, n)), dtype=th.float32) for n in (3, 2, 3, 2)]
    offline, online = tuple(samples[:2]), tuple(samples[2:])
    means = {}
    for output in ("relu", "softplus"):
        th.manual_seed(0)
        estimator = DensityRatioEstimator(5, net_arch=(16, 16), learning_rate=1e-2, output=output)
        with th.no_grad():
            estimator.net[-2].bias.fill_(-20.0)
        before = estimator(*offline).mean().item()
        for _ in range(300):
            _, stats = estimator.update(offline, online)
        means[output] = (before, stats["w_offline"])
    assert means["relu"] == (0.0, 0.0)
    before, after = means["softplus"]
    assert 0.0 < before < 1e-6 and 0.5 < after < 2.0
    with pytest.raises(ValueError, match="output must be one of relu, softplus"):
        DensityRatioEstimator(5, output="sigmoid")
    with pytest.raises(ValueError, match="`output` must be one of relu, softplus"):
        BalancedReplayCallback(output="tanh")


def test_the_callback_and_the_mixing_callback_check_their_buffers(point_dataset):
    plain = CalQL("MlpPolicy", PointEnv(), replay_buffer_kwargs=dict(dataset=point_dataset), batch_size=16, seed=0)
    with pytest.raises(ValueError, match="needs a BalancedReplayBuffer"):
        plain.learn(2, callback=BalancedReplayCallback())
    with pytest.raises(ValueError, match="balanced-replay"):
        _model(point_dataset).learn(2, callback=ROADCallback())


def test_save_and_load_keep_the_buffer_and_the_network(tmp_path):
    dataset_path = str(tmp_path / "point.npz")
    make_point_dataset().to_npz(dataset_path)
    model = _model(OfflineDataset.from_npz(dataset_path))
    callback = BalancedReplayCallback(batch_size=16, net_arch=(8,))
    model.learn(30, callback=callback)
    model.save(tmp_path / "model.zip")
    model.save_replay_buffer(tmp_path / "buffer.pkl")
    callback.save_state(tmp_path / "br.pt")

    loaded = CalQL.load(tmp_path / "model.zip", env=PointEnv())
    assert isinstance(loaded.replay_buffer, BalancedReplayBuffer) and loaded.replay_buffer.init_online_fraction == 0.3
    loaded.load_replay_buffer(tmp_path / "buffer.pkl")
    np.testing.assert_array_equal(loaded.replay_buffer.tree.nodes, model.replay_buffer.tree.nodes)
    np.testing.assert_array_equal(loaded.replay_buffer.priorities(), model.replay_buffer.priorities())
    assert loaded.replay_buffer.online_size == model.replay_buffer.online_size >= 30

    restored = BalancedReplayCallback(batch_size=16, net_arch=(8,))
    restored.load_state(tmp_path / "br.pt")
    loaded.learn(1, callback=restored, reset_num_timesteps=False)  # the network is built, with the saved weights
    saved = th.load(tmp_path / "br.pt", weights_only=True)["estimator"]
    assert restored.estimator is not None
    assert restored.estimator.optimizer.state_dict()["state"][0]["step"] >= saved["optimizer"]["state"][0]["step"]
    for name, value in saved["net"].items():
        assert value.shape == restored.estimator.net.state_dict()[name].shape


def test_the_state_round_trips_exactly(tmp_path, point_dataset):
    model = _model(point_dataset)
    callback = BalancedReplayCallback(batch_size=16, net_arch=(8,))
    model.learn(10, callback=callback)
    callback.save_state(tmp_path / "br.pt")
    restored = BalancedReplayCallback(batch_size=16, net_arch=(8,))
    restored.load_state(tmp_path / "br.pt")
    restored.init_callback(model)
    for (name, a), b in zip(callback.estimator.net.state_dict().items(), restored.estimator.net.state_dict().values()):
        assert th.equal(a, b), name


# ---------------------------------------------------------------------------------------------- spec and CLI
def test_the_spec_selects_balanced_replay():
    assert parse_mixing_spec("balanced-replay") == (BalancedReplaySettings(0.5, 5.0), "balanced-replay")
    assert parse_mixing_spec("balanced-replay:0.2:temperature=2") == (BalancedReplaySettings(0.2, 2.0), "balanced-replay")
    assert parse_mixing_spec("balanced-replay:output=softplus")[0] == BalancedReplaySettings(output="softplus")
    with pytest.raises(ValueError, match=r"Unknown `output` of 'balanced-replay' 'softmax'.*Known: relu, softplus"):
        parse_mixing_spec("balanced-replay:output=softmax")
    with pytest.raises(ValueError, match=r"in \(0, 1\)"):
        parse_mixing_spec("balanced-replay:init_online_fraction=1.5")
    with pytest.raises(ValueError, match="Did you mean 'temperature'"):
        parse_mixing_spec("balanced-replay:temprature=2")
    with pytest.raises(ValueError, match="balanced-replay"):
        parse_mixing_spec("balanced")


def test_configs_build_balanced_replay_and_zoo_refuses_it(npz_dataset):
    from sb3_road.config import build_model
    from sb3_road.zoo import MixingSpecCallback

    config = dict(env=POINT_ENV_ID, dataset=npz_dataset, mixing="balanced-replay:0.4", batch_size=16, cql_n_actions=2)
    # the zoo files set ROAD's update interval; it does not apply to Balanced Replay
    with pytest.warns(UserWarning, match="update_every_steps ignored"):
        model, callbacks, info = build_model({**config, "mixing_kwargs": {"update_every_steps": 250}})
    assert isinstance(model.replay_buffer, BalancedReplayBuffer) and model.replay_buffer.init_online_fraction == 0.4
    assert [type(callback) for callback in callbacks] == [BalancedReplayCallback] and info.strategy is None
    assert callbacks[0].output == "relu"
    _, callbacks, _ = build_model({**config, "mixing": "balanced-replay:0.4:output=softplus"})
    assert callbacks[0].output == "softplus"
    with pytest.raises(ValueError, match="learning_rate, batch_size, net_arch, output"):
        build_model({**config, "mixing_kwargs": {"window": 3}})
    with pytest.raises(ValueError, match="sb3-road train --mixing balanced-replay"):
        MixingSpecCallback("balanced-replay")


def _train_args(dataset, spec, out):
    return [
        "train", "--env", POINT_ENV_ID, "--dataset", dataset, "--mixing", spec, "--offline-steps", "10",
        "--online-steps", "60", "--eval-every", "30", "--eval-episodes", "1", "--seed", "0", "--out", str(out),
        "--no-progress", "-p", "batch_size=16", "-p", "cql_n_actions=2", "-p", "policy_kwargs={net_arch: [16, 16]}",
        "-p", "mixing_kwargs={batch_size: 16, net_arch: [16]}",
    ]  # fmt: skip


def test_train_with_balanced_replay_through_the_cli(tmp_path, npz_dataset, capsys):
    out = tmp_path / "br"
    assert main(_train_args(npz_dataset, "balanced-replay:0.3:temperature=4", out)) == 0
    assert "mixing balanced-replay:0.3:temperature=4" in capsys.readouterr().out
    assert os.path.isfile(out / "balanced_replay.pt")
    with open(out / "progress.csv", newline="") as file:
        rows = list(csv.DictReader(file))
    assert any(row.get("br/offline_fraction") for row in rows)
    loaded = CalQL.load(out / "model.zip", env=PointEnv())
    assert isinstance(loaded.replay_buffer, BalancedReplayBuffer) and loaded.replay_buffer.init_online_fraction == 0.3
    assert main(["train", "--resume", str(out), "--online-steps", "80", "--no-progress"]) == 0
    assert CalQL.load(out / "model.zip", env=PointEnv()).num_timesteps == 80
    capsys.readouterr()
    assert main(_train_args(npz_dataset, "balanced-replay:temperature=-1", tmp_path / "bad")) == 2
    assert "temperature" in capsys.readouterr().err
