import math

import numpy as np
import pytest
import torch as th
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.logger import configure

from sb3_road import CQL, CalQL, MixedReplayBuffer
from tests.conftest import PointEnv

TINY = dict(net_arch=[8])


def _model(cls, env, dataset, **kwargs):
    kwargs.setdefault("policy_kwargs", TINY)
    # these tests count steps one by one; the default episode loop has its own tests (test_fine_tuning_loop.py)
    kwargs.setdefault("train_freq", 1)
    kwargs.setdefault("gradient_steps", 1)
    return cls("MlpPolicy", env, replay_buffer_kwargs=dict(dataset=dataset), precision="fp32", seed=0, device="cpu", **kwargs)


def _manual_q(critic, obs, actions):
    """Each critic as a plain numpy MLP on concat(s, a)."""
    weights = [w.detach().numpy() for w in critic.weights]
    biases = [b.detach().numpy() for b in critic.biases]
    first = np.concatenate([critic.obs_weight.detach().numpy(), critic.action_weight.detach().numpy()], axis=1)
    out = np.zeros((critic.n_critics, *actions.shape[:2]))
    for e in range(critic.n_critics):
        for b in range(actions.shape[0]):
            for k in range(actions.shape[1]):
                x = np.maximum(
                    np.concatenate([obs[b], actions[b, k]]) @ first[e] + critic.input_bias.detach().numpy()[e, 0], 0
                )
                for index, (w, bias) in enumerate(zip(weights, biases)):
                    x = x @ w[e] + bias[e, 0]
                    if index < len(weights) - 1:
                        x = np.maximum(x, 0)
                out[e, b, k] = x[0]
    return out


def _batch(model, batch_size=4, seed=0):
    rng = np.random.default_rng(seed)
    n, action_dim = model.cql_n_actions, 2
    obs = rng.standard_normal((batch_size, 2)).astype(np.float32)
    actions = rng.uniform(-1, 1, (batch_size, 1 + 3 * n, action_dim)).astype(np.float32)
    log_pi_current = rng.standard_normal((batch_size, n)).astype(np.float32)
    log_pi_next = rng.standard_normal((batch_size, n)).astype(np.float32)
    return obs, actions, log_pi_current, log_pi_next


def _manual_penalty(q, log_pi_current, log_pi_next, n, action_dim, temp, importance_sample, lower_bound=None):
    q_data, q_random, q_policy = q[:, :, 0], q[:, :, 1 : 1 + n], q[:, :, 1 + n :]
    if lower_bound is not None:
        q_policy = np.maximum(q_policy, lower_bound[None, :, None])
    if importance_sample:
        sampled = np.concatenate(
            [q_random + action_dim * math.log(2.0), q_policy - np.concatenate([log_pi_current, log_pi_next], 1)[None]], axis=2
        )
    else:
        sampled = np.concatenate([q_random, q_data[:, :, None], q_policy], axis=2)
    top = (sampled / temp).max(axis=2, keepdims=True)
    lse = temp * (top[..., 0] + np.log(np.exp(sampled / temp - top).sum(axis=2)))
    return (lse - q_data).mean(axis=1)


@pytest.mark.parametrize("importance_sample", [True, False])
@pytest.mark.parametrize("temp", [1.0, 0.5])
def test_cql_regulariser_matches_a_direct_computation(point_env, point_dataset, importance_sample, temp):
    model = _model(CQL, point_env, point_dataset, cql_n_actions=3, cql_importance_sample=importance_sample, cql_temp=temp)
    obs, actions, log_pi_current, log_pi_next = _batch(model)
    q = model.critic.q_values(th.as_tensor(obs), th.as_tensor(actions))
    expected_q = _manual_q(model.critic, obs, actions)
    np.testing.assert_allclose(q.detach().numpy(), expected_q, rtol=1e-5, atol=1e-6)
    difference, _, bound_rate = model._conservative_penalty(q, th.as_tensor(log_pi_current), th.as_tensor(log_pi_next), None)
    expected = _manual_penalty(expected_q, log_pi_current, log_pi_next, 3, 2, temp, importance_sample)
    np.testing.assert_allclose(difference.detach().numpy(), expected, rtol=1e-5, atol=1e-5)
    assert bound_rate is None


def test_clip_diff_bounds_the_regulariser(point_env, point_dataset):
    model = _model(CQL, point_env, point_dataset, cql_n_actions=3, cql_clip_diff_min=-0.01, cql_clip_diff_max=0.01)
    obs, actions, log_pi_current, log_pi_next = _batch(model)
    q = model.critic.q_values(th.as_tensor(obs), th.as_tensor(actions))
    difference, _, _ = model._conservative_penalty(q, th.as_tensor(log_pi_current), th.as_tensor(log_pi_next), None)
    assert difference.abs().max() <= 0.01 + 1e-7


def test_calql_bound_touches_only_the_policy_action_terms(point_env, point_dataset):
    cql = _model(CQL, point_env, point_dataset, cql_n_actions=3)
    calql = _model(CalQL, point_env, point_dataset, cql_n_actions=3)
    calql.critic.load_state_dict(cql.critic.state_dict())
    obs, actions, log_pi_current, log_pi_next = _batch(cql)
    q = cql.critic.q_values(th.as_tensor(obs), th.as_tensor(actions))
    args = (q, th.as_tensor(log_pi_current), th.as_tensor(log_pi_next))
    # no bound (unfinished online episodes carry -inf): Cal-QL equals CQL
    no_bound = th.full((4, 1), -math.inf)
    np.testing.assert_allclose(
        calql._conservative_penalty(*args, no_bound)[0].detach().numpy(),
        cql._conservative_penalty(*args, None)[0].detach().numpy(),
    )
    lower = np.array([1e3, -1e3, 0.0, 2.0], dtype=np.float32)
    difference, _, bound_rate = calql._conservative_penalty(*args, th.as_tensor(lower[:, None]))
    expected_q = q.detach().numpy()
    expected = _manual_penalty(expected_q, log_pi_current, log_pi_next, 3, 2, 1.0, True, lower_bound=lower)
    np.testing.assert_allclose(difference.detach().numpy(), expected, rtol=1e-5)
    # with a huge bound on the first row, its penalty is the bound's, not the random actions'
    q_policy = expected_q[:, :, 4:]
    raised = (q_policy < lower[None, :, None]).mean()
    assert bound_rate.item() == pytest.approx(raised)
    # random actions are never bounded: with Q-values of the random actions far below the bound, the penalty of
    # every row still has their own (unraised) terms, and equals the hand computation that leaves them as they are
    shifted = q.clone()
    shifted[:, :, 1:4] -= 100.0
    changed, _, _ = calql._conservative_penalty(shifted, *args[1:], th.as_tensor(np.full((4, 1), 50.0, dtype=np.float32)))
    q_shifted = shifted.detach().numpy()
    unbounded_random = _manual_penalty(q_shifted, log_pi_current, log_pi_next, 3, 2, 1.0, True, lower_bound=np.full(4, 50.0))
    all_bounded = q_shifted.copy()
    all_bounded[:, :, 1:4] = np.maximum(all_bounded[:, :, 1:4], 50.0)
    bounded_random = _manual_penalty(all_bounded, log_pi_current, log_pi_next, 3, 2, 1.0, True, lower_bound=np.full(4, 50.0))
    np.testing.assert_allclose(changed.detach().numpy(), unbounded_random, rtol=1e-5)
    assert np.abs(bounded_random - unbounded_random).min() > 0.5  # bounding them would show


@pytest.mark.parametrize("gap,direction", [(-100.0, 1), (1e6, -1)])
def test_lagrange_multiplier_moves_with_the_gap(point_env, point_dataset, gap, direction):
    model = _model(CQL, point_env, point_dataset, cql_lagrange=True, cql_target_action_gap=gap, batch_size=32)
    assert model.log_alpha_prime.item() == 1.0  # JaxCQL's initial value
    model.pretrain(5)
    assert direction * (model.log_alpha_prime.item() - 1.0) > 0


@pytest.mark.parametrize("cls", [CQL, CalQL])
@pytest.mark.parametrize("options", [{}, dict(cql_max_target_backup=True, backup_entropy=True, cql_lagrange=True)])
def test_pretrain_then_learn(tmp_path, point_env, point_dataset, cls, options):
    model = _model(cls, point_env, point_dataset, batch_size=16, learning_starts=10, cql_n_actions=2, **options)
    model.set_logger(configure(str(tmp_path), ["csv"]))
    model.pretrain(10, log_interval=5)
    assert model._n_updates == 10 and model.num_timesteps == 0
    model.learn(30)
    assert model.num_timesteps == 30 and model._n_updates == 10 + 20
    header = (tmp_path / "progress.csv").read_text().splitlines()[0].split(",")
    for key in (
        "train/cql_loss",
        "train/q_data",
        "train/q_ood",
        "train/alpha_prime",
        "train/td_loss",
        "time/offline_gradient_steps",
    ):
        assert key in header
    if cls is CalQL:
        assert "train/calql_bound_rate" in header


def test_offline_steps_run_inside_learn(point_env, point_dataset):
    model = _model(CalQL, point_env, point_dataset, batch_size=16, offline_steps=15)
    model.learn(5)
    assert model._n_offline_updates == 15 and model._n_updates == 15 + 5
    # a second learn() does not pre-train again
    model.learn(5, reset_num_timesteps=False)
    assert model._n_offline_updates == 15


def test_separate_learning_rates(point_env, point_dataset):
    model = _model(CQL, point_env, point_dataset, actor_learning_rate=1e-4, critic_learning_rate=3e-4, learning_rate=7e-4)
    model.pretrain(1)
    assert model.actor.optimizer.param_groups[0]["lr"] == 1e-4
    assert model.critic.optimizer.param_groups[0]["lr"] == 3e-4


def test_orthogonal_init_and_log_std_bounds(point_env, point_dataset):
    model = _model(
        CQL, point_env, point_dataset, policy_kwargs=dict(net_arch=[16, 16], orthogonal_init=True, log_std_bounds=(-5.0, 0.5))
    )
    weight = model.critic.weights[0][0]  # (16, 16) of the first critic
    np.testing.assert_allclose((weight.T @ weight).detach().numpy(), 2.0 * np.eye(16), atol=1e-5)
    _, log_std, _ = model.actor.get_action_dist_params(th.full((3, 2), 1e4))
    assert log_std.min() >= -5.0 and log_std.max() <= 0.5


def test_bf16_precision_keeps_fp32_outputs_close(point_env, point_dataset):
    model = _model(CQL, point_env, point_dataset, policy_kwargs=dict(net_arch=[64, 64]))
    obs, actions, _, _ = _batch(model, batch_size=32)
    reference = model.critic.q_values(th.as_tensor(obs), th.as_tensor(actions))
    model.critic.use_bf16 = True
    fast = model.critic.q_values(th.as_tensor(obs), th.as_tensor(actions))
    assert fast.dtype == th.float32
    assert (fast - reference).abs().max() < 0.05 * reference.abs().max() + 1e-2
    # bf16 did run: the hidden layers' rounding shows, far above fp32's
    assert (fast - reference).abs().max() > 1e-4 * reference.abs().max()
    with pytest.raises(ValueError, match="precision must be"):
        CQL("MlpPolicy", point_env, replay_buffer_kwargs=dict(dataset=point_dataset), precision="fp16")


def test_calql_needs_a_mixed_buffer(point_env):
    from stable_baselines3.common.buffers import ReplayBuffer

    with pytest.raises(ValueError, match="CalQL needs Monte-Carlo returns"):
        CalQL("MlpPolicy", point_env, replay_buffer_class=ReplayBuffer)
    with pytest.raises(ValueError, match="pretrain\\(\\) needs offline data"):
        CQL("MlpPolicy", point_env, replay_buffer_class=ReplayBuffer, policy_kwargs=TINY).pretrain(1)


def test_bad_arguments(point_env, point_dataset):
    with pytest.raises(ValueError, match="cql_n_actions"):
        _model(CQL, point_env, point_dataset, cql_n_actions=0)
    with pytest.raises(ValueError, match="cql_clip_diff_min"):
        _model(CQL, point_env, point_dataset, cql_clip_diff_min=1.0, cql_clip_diff_max=0.0)
    with pytest.raises(ValueError, match="offline_fraction must be in"):
        CQL("MlpPolicy", point_env, replay_buffer_kwargs=dict(dataset=point_dataset, offline_fraction=1.2))


@pytest.mark.expensive
def test_calql_learns_the_point_task_offline(point_dataset):
    env = PointEnv()
    model = CalQL(
        "MlpPolicy",
        env,
        replay_buffer_kwargs=dict(dataset=point_dataset),
        policy_kwargs=dict(net_arch=[64, 64]),
        cql_min_q_weight=1.0,
        batch_size=128,
        seed=1,
    )
    model.pretrain(1500)
    success, _ = evaluate_policy(model, env, n_eval_episodes=10, deterministic=True)
    assert success >= 0.9
    assert isinstance(model.replay_buffer, MixedReplayBuffer)


def test_pretrain_fits_unfitted_vec_normalize_statistics(point_dataset):
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    venv = VecNormalize(DummyVecEnv([PointEnv]), norm_reward=False)
    model = CQL(
        "MlpPolicy", venv, replay_buffer_kwargs=dict(dataset=point_dataset), policy_kwargs=TINY, batch_size=16, cql_n_actions=2
    )
    model.pretrain(2)
    np.testing.assert_allclose(venv.obs_rms.mean, point_dataset.observations.mean(axis=0), rtol=1e-3, atol=1e-4)
    batch = model.replay_buffer.sample(64, env=venv)
    assert batch.observations.abs().max() < 10.0  # not clipped


def test_calql_refuses_normalized_rewards(point_dataset):
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    with pytest.raises(ValueError, match="norm_reward"):
        CalQL("MlpPolicy", VecNormalize(DummyVecEnv([PointEnv])), replay_buffer_kwargs=dict(dataset=point_dataset))


def test_a_new_learn_abandons_the_episode_in_progress(point_dataset):
    # 4 steps of at most 0.2 per axis never reach the goal (within 0.2 of (1, 1)): each episode ends by its time limit
    model = _model(CalQL, PointEnv(max_steps=4), point_dataset, batch_size=8, cql_n_actions=2)
    buffer = model.replay_buffer
    model.learn(3)
    assert buffer._episode_lengths[0] == 3 and np.isneginf(buffer.mc_returns[:3, 0]).all()
    model.learn(4)  # reset_num_timesteps=True resets the env; the new episode ends at its 4th step
    assert buffer.pos == 7 and buffer.timeouts[6, 0]
    # the new episode, and only it, got its returns: the 3 abandoned steps are not taken as its beginning
    assert np.isfinite(buffer.mc_returns[3:7, 0]).all()
    assert np.isneginf(buffer.mc_returns[:3, 0]).all()
    assert buffer._episode_lengths[0] == 0


def _trained_weights(cls, seed, dataset):
    model = cls(
        "MlpPolicy",
        PointEnv(max_steps=5),
        replay_buffer_kwargs=dict(dataset=dataset),
        policy_kwargs=TINY,
        precision="fp32",
        device="cpu",
        batch_size=16,
        cql_n_actions=2,
        learning_starts=0,
        train_freq=1,
        gradient_steps=1,
        cql_lagrange=True,
        seed=seed,
    )
    model.pretrain(5)
    model.learn(15)  # three online episodes, so online rows and their returns are in the batches
    assert model._n_updates == 20
    weights = {f"policy.{k}": v.clone() for k, v in model.policy.state_dict().items()}
    weights["log_ent_coef"] = model.log_ent_coef.detach().clone()
    weights["log_alpha_prime"] = model.log_alpha_prime.detach().clone()
    return weights


@pytest.mark.parametrize("cls", [CQL, CalQL])
def test_same_seed_same_weights_after_offline_and_online_steps(cls, point_dataset):
    threads = th.get_num_threads()
    deterministic = th.are_deterministic_algorithms_enabled()
    th.set_num_threads(1)
    th.use_deterministic_algorithms(True)
    try:
        first, second = (_trained_weights(cls, 3, point_dataset) for _ in range(2))
        other = _trained_weights(cls, 4, point_dataset)
    finally:
        th.set_num_threads(threads)
        th.use_deterministic_algorithms(deterministic)
    assert first.keys() == second.keys()
    for name, value in first.items():
        assert th.equal(value, second[name]), name
    assert not all(th.equal(value, other[name]) for name, value in first.items())
