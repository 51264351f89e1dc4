"""
``CQL.train()`` against a hand computation in numpy: one gradient step on a tiny fixed batch with fixed weights.

The step runs for real. Thin wrappers record what it drew (the buffer's batch, the actor's samples, the actions
the critics scored) and return it unchanged; the expected losses are then computed in numpy from those inputs and
from the weights before the step, and compared with the values the step logged. Each test checks one term, and
also checks that the term matters on this batch (the loss without it would differ), so that it can fail.
"""

import math

import numpy as np
import pytest
import torch as th
from stable_baselines3.common.logger import Logger

from sb3_road import CQL, CalQL, OfflineDataset
from tests.conftest import PointEnv

N_ACTIONS = 3
BATCH = 16
GAMMA = 0.9


def _dataset() -> OfflineDataset:
    rng = np.random.default_rng(0)
    n = 12
    terminals = np.zeros(n, dtype=bool)
    terminals[[2, 5, 8, 11]] = True  # four 3-step episodes that end in a terminal
    return OfflineDataset.from_arrays(
        observations=rng.uniform(-1, 1, (n, 2)),
        actions=rng.uniform(-0.9, 0.9, (n, 2)).astype(np.float32),
        rewards=rng.uniform(-2, 3, n),
        terminals=terminals,
        next_observations=rng.uniform(-1, 1, (n, 2)),
    )


def _model(cls=CQL, **kwargs) -> CQL:
    kwargs.setdefault("policy_kwargs", dict(net_arch=[8, 8]))
    return cls(
        "MlpPolicy",
        PointEnv(),
        replay_buffer_kwargs=dict(dataset=_dataset()),
        gamma=GAMMA,
        batch_size=BATCH,
        cql_n_actions=N_ACTIONS,
        precision="fp32",
        seed=0,
        device="cpu",
        **kwargs,
    )


def _params(module: th.nn.Module) -> dict[str, np.ndarray]:
    return {name: value.detach().numpy().astype(np.float64).copy() for name, value in module.state_dict().items()}


def _q(params: dict[str, np.ndarray], obs: np.ndarray, actions: np.ndarray) -> np.ndarray:
    """Each critic as a plain MLP on concat(s, a): obs (B, S), actions (B, K, A) -> (n_critics, B, K)."""
    n_hidden = sum(1 for name in params if name.startswith("weights."))
    inputs = np.concatenate([np.broadcast_to(obs[:, None], (*actions.shape[:2], obs.shape[1])), actions], axis=2)
    first = np.concatenate([params["obs_weight"], params["action_weight"]], axis=1)
    out = []
    for member in range(first.shape[0]):
        hidden = np.maximum(inputs @ first[member] + params["input_bias"][member, 0], 0.0)
        for index in range(n_hidden):
            hidden = hidden @ params[f"weights.{index}"][member] + params[f"biases.{index}"][member, 0]
            if index < n_hidden - 1:
                hidden = np.maximum(hidden, 0.0)
        out.append(hidden[..., 0])
    return np.stack(out)


def _tanh_gaussian_log_prob(
    params: dict[str, np.ndarray], obs: np.ndarray, actions: np.ndarray, log_std_offset: float
) -> np.ndarray:
    """log pi(a|s) of the squashed Gaussian, from the actor's weights: obs (B, S), actions (B, A) -> (B,)."""
    hidden = obs
    index = 0
    while f"latent_pi.{index}.weight" in params:
        hidden = np.maximum(hidden @ params[f"latent_pi.{index}.weight"].T + params[f"latent_pi.{index}.bias"], 0.0)
        index += 2  # Linear, ReLU
    mean = hidden @ params["mu.weight"].T + params["mu.bias"]
    log_std = np.clip(hidden @ params["log_std.weight"].T + params["log_std.bias"] + log_std_offset, -20.0, 2.0)
    pre_tanh = np.arctanh(actions)
    gaussian = -0.5 * ((pre_tanh - mean) / np.exp(log_std)) ** 2 - log_std - 0.5 * math.log(2 * math.pi)
    return (gaussian - np.log(1.0 - actions**2)).sum(axis=1)


def _logsumexp(x: np.ndarray, axis: int) -> np.ndarray:
    top = x.max(axis=axis, keepdims=True)
    return np.squeeze(top, axis) + np.log(np.exp(x - top).sum(axis=axis))


def _as_numpy(tensor: th.Tensor) -> np.ndarray:
    return tensor.detach().numpy().astype(np.float64).copy()


class OneStep:
    """
    Run ``model.train(1)`` once and keep what it drew and logged, and the weights before and after.

    The wrappers call the real buffer, actor and critics and return their results unchanged.
    """

    def __init__(self, model: CQL, log_ent_coef: float | None = np.log(0.5)):
        if log_ent_coef is not None and model.log_ent_coef is not None:
            # SB3 starts at log(1) = 0, where the entropy coefficient's loss is 0 whatever the log-probabilities
            with th.no_grad():
                model.log_ent_coef.fill_(log_ent_coef)
        self.model = model
        self.actor_before, self.critic_before = _params(model.actor), _params(model.critic)
        self.target_before = _params(model.critic_target)
        self.log_ent_coef_before = None if model.log_ent_coef is None else model.log_ent_coef.item()
        self.log_alpha_prime_before = None if model.log_alpha_prime is None else model.log_alpha_prime.item()
        self.draws: list[tuple[np.ndarray, np.ndarray]] = []
        self.critic_calls: list[tuple[np.ndarray, np.ndarray]] = []
        self.target_calls: list[tuple[np.ndarray, np.ndarray]] = []
        buffer, actor, critic, target = model.replay_buffer, model.actor, model.critic, model.critic_target
        sample, draw, critic_q, target_q = buffer.sample, actor.sample_from_params, critic.q_values, target.q_values

        def recording_sample(*args, **kwargs):
            self.batch = sample(*args, **kwargs)
            return self.batch

        def recording_draw(mean, log_std, n_actions=None, out=None):
            actions, log_prob = draw(mean, log_std, n_actions, out=out)
            self.draws.append((_as_numpy(actions), _as_numpy(log_prob)))
            return actions, log_prob

        def recorder(function, calls):
            def recording_q(obs, actions):
                calls.append((_as_numpy(obs), _as_numpy(actions)))
                return function(obs, actions)

            return recording_q

        buffer.sample, actor.sample_from_params = recording_sample, recording_draw
        critic.q_values, target.q_values = recorder(critic_q, self.critic_calls), recorder(target_q, self.target_calls)
        model.set_logger(Logger(folder=None, output_formats=[]))
        try:
            model.train(gradient_steps=1, batch_size=BATCH)
        finally:
            del buffer.sample, actor.sample_from_params, critic.q_values, target.q_values
        self.logged = dict(model.logger.name_to_value)
        self.critic_after = _params(model.critic)
        self.obs = _as_numpy(self.batch.observations)
        self.next_obs = _as_numpy(self.batch.next_observations)
        self.rewards = _as_numpy(self.batch.rewards)[:, 0]
        self.dones = _as_numpy(self.batch.dones)[:, 0]
        self.data_actions = _as_numpy(self.batch.actions)
        self.ent_coef = math.exp(self.log_ent_coef_before) if self.log_ent_coef_before is not None else model.ent_coef

    # ---------------------------------------------------------------- the hand computation
    def next_q(self, reduce=np.min) -> tuple[np.ndarray, np.ndarray]:
        """Target-critic value of the next action(s) (reduced over the critics), and that action's log-probability."""
        next_actions, next_log_prob = self.draws[1]
        if next_actions.ndim == 2:
            return reduce(_q(self.target_before, self.next_obs, next_actions[:, None]), axis=0)[:, 0], next_log_prob
        values = reduce(_q(self.target_before, self.next_obs, next_actions), axis=0)  # (B, n)
        best = values.argmax(axis=1)
        rows = np.arange(len(best))
        return values[rows, best], next_log_prob[rows, best]

    def td_target(self, reduce=np.min, backup_entropy=False, discount=GAMMA, done_sign=-1.0) -> np.ndarray:
        target_q, next_log_prob = self.next_q(reduce)
        if backup_entropy:
            target_q = target_q - self.ent_coef * next_log_prob
        return self.rewards + (1.0 + done_sign * self.dones) * discount * target_q

    def q_scored(self) -> np.ndarray:
        """The critics (before the step) on [data action | n uniform | n policy at s | n policy at s']."""
        obs, scored = self.critic_calls[0]
        return _q(self.critic_before, obs, scored)

    def td_loss(self, td_target: np.ndarray) -> float:
        q_data = self.q_scored()[:, :, 0]
        return float(((q_data - td_target[None]) ** 2).mean(axis=1).sum())

    def cql_difference(self) -> np.ndarray:
        """CQL(H) with importance sampling, per critic: mean over the batch of logsumexp(sampled) - Q(s, a_data)."""
        q = self.q_scored()
        n = N_ACTIONS
        log_pi = np.concatenate([self.draws[2][1], self.draws[3][1]], axis=1)
        sampled = np.concatenate([q[:, :, 1 : 1 + n] + 2 * math.log(2.0), q[:, :, 1 + n :] - log_pi[None]], axis=2)
        return (_logsumexp(sampled, axis=2) - q[:, :, 0]).mean(axis=1)

    def actor_loss(self, ent_coef: float) -> float:
        actions_pi, _ = self.draws[0]
        log_prob = _tanh_gaussian_log_prob(self.actor_before, self.obs, actions_pi, self.model.actor.log_std_offset)
        # the actor's loss is taken after the critic's step, with the updated critics
        q_pi = _q(self.critic_after, self.obs, actions_pi[:, None]).min(axis=0)[:, 0]
        return float((ent_coef * log_prob - q_pi).mean())


def _close(logged: float, expected: float, rtol: float = 1e-5, atol: float = 1e-5) -> bool:
    return abs(logged - expected) <= atol + rtol * abs(expected)


def _differs(a: float, b: float) -> bool:
    """The term under test changes the value by far more than the tolerance: without it, the test fails."""
    return abs(a - b) > 1e-3 * (1.0 + abs(b))


# ------------------------------------------------------------------------------ the TD target
def test_the_batch_covers_both_cases_of_each_term():
    step = OneStep(_model())
    assert 0 < step.dones.sum() < BATCH  # terminal and non-terminal rows
    assert len(step.draws) == 4 and len(step.critic_calls) == 2 and len(step.target_calls) == 1
    assert step.critic_calls[0][1].shape == (BATCH, 1 + 3 * N_ACTIONS, 2)
    # the scored actions are [data action | uniform | policy at s | policy at s']
    np.testing.assert_array_equal(step.critic_calls[0][1][:, 0], step.data_actions)
    np.testing.assert_array_equal(step.critic_calls[0][1][:, 1 + N_ACTIONS : 1 + 2 * N_ACTIONS], step.draws[2][0])
    np.testing.assert_array_equal(step.critic_calls[0][1][:, 1 + 2 * N_ACTIONS :], step.draws[3][0])
    uniform = step.critic_calls[0][1][:, 1 : 1 + N_ACTIONS]
    assert uniform.min() >= -1.0 and uniform.max() <= 1.0 and uniform.std() > 0.3
    # train/q_data is the critics' value of the data actions (column 0 of the scored actions)
    assert step.logged["train/q_data"] == pytest.approx(step.q_scored()[:, :, 0].mean(), rel=1e-5, abs=1e-6)


def test_td_target_takes_the_minimum_over_the_target_critics():
    step = OneStep(_model())
    expected = step.td_target(reduce=np.min)
    assert _close(step.logged["train/td_target"], expected.mean())
    assert _close(step.logged["train/td_loss"], step.td_loss(expected))
    assert _differs(step.td_loss(step.td_target(reduce=np.max)), step.td_loss(expected))


def test_td_target_does_not_bootstrap_through_terminals():
    step = OneStep(_model())
    expected = step.td_target()
    assert _close(step.logged["train/td_target"], expected.mean())
    assert _close(step.logged["train/td_loss"], step.td_loss(expected))
    without_done = step.td_target(done_sign=0.0)
    wrong_sign = step.td_target(done_sign=1.0)
    assert _differs(without_done.mean(), expected.mean()) and _differs(wrong_sign.mean(), expected.mean())


def test_td_target_discounts_the_next_value():
    step = OneStep(_model())
    expected = step.td_target(discount=GAMMA)
    assert _close(step.logged["train/td_target"], expected.mean())
    assert _close(step.logged["train/td_loss"], step.td_loss(expected))
    assert _differs(step.td_target(discount=1.0).mean(), expected.mean())


def test_max_target_backup_takes_the_best_of_the_sampled_next_actions():
    step = OneStep(_model(cql_max_target_backup=True))
    assert step.draws[1][0].shape == (BATCH, N_ACTIONS, 2)
    expected = step.td_target()
    assert _close(step.logged["train/td_target"], expected.mean())
    assert _close(step.logged["train/td_loss"], step.td_loss(expected))
    first_action_only = (
        step.rewards + (1 - step.dones) * GAMMA * _q(step.target_before, step.next_obs, step.draws[1][0]).min(axis=0)[:, 0]
    )
    assert _differs(first_action_only.mean(), expected.mean())


@pytest.mark.parametrize("max_backup", [False, True])
@pytest.mark.parametrize("backup_entropy", [False, True])
def test_backup_entropy_subtracts_the_next_actions_entropy_term(backup_entropy, max_backup):
    step = OneStep(_model(backup_entropy=backup_entropy, cql_max_target_backup=max_backup))
    expected = step.td_target(backup_entropy=backup_entropy)
    assert _close(step.logged["train/td_target"], expected.mean())
    assert _close(step.logged["train/td_loss"], step.td_loss(expected))
    assert _differs(step.td_target(backup_entropy=not backup_entropy).mean(), expected.mean())


# ------------------------------------------------------------------------------ the conservative term
@pytest.mark.parametrize("weight", [5.0, 0.5])
def test_cql_loss_is_the_regulariser_times_cql_min_q_weight(weight):
    step = OneStep(_model(cql_min_q_weight=weight))
    difference = step.cql_difference()
    assert _close(step.logged["train/cql_difference"], difference.mean())
    assert _close(step.logged["train/cql_loss"], weight * difference.sum())
    assert _close(step.logged["train/critic_loss"], step.td_loss(step.td_target()) + weight * difference.sum())
    assert step.logged["train/alpha_prime"] == 1.0
    assert _differs(weight * difference.sum(), difference.sum())


def test_calql_raises_the_policy_actions_to_the_returns():
    step = OneStep(_model(CalQL))
    q = step.q_scored()
    mc_returns = _as_numpy(step.batch.mc_returns)[:, 0]
    assert np.isfinite(mc_returns).all()  # offline rows: every return is known
    n = N_ACTIONS
    log_pi = np.concatenate([step.draws[2][1], step.draws[3][1]], axis=1)
    bounded = np.maximum(q[:, :, 1 + n :], mc_returns[None, :, None])
    sampled = np.concatenate([q[:, :, 1 : 1 + n] + 2 * math.log(2.0), bounded - log_pi[None]], axis=2)
    difference = (_logsumexp(sampled, axis=2) - q[:, :, 0]).mean(axis=1)
    assert _close(step.logged["train/cql_difference"], difference.mean())
    assert _close(step.logged["train/calql_bound_rate"], (q[:, :, 1 + n :] < mc_returns[None, :, None]).mean())
    assert _differs(difference.mean(), step.cql_difference().mean())


@pytest.mark.parametrize("gap", [-5.0, 50.0])
def test_lagrange_loss_and_alpha_prime_update(gap):
    model = _model(cql_lagrange=True, cql_target_action_gap=gap, cql_min_q_weight=2.0)
    step = OneStep(model)
    difference = step.cql_difference()
    alpha_prime = math.exp(step.log_alpha_prime_before)
    assert step.log_alpha_prime_before == 1.0
    assert _close(step.logged["train/alpha_prime"], alpha_prime)
    assert _close(step.logged["train/cql_loss"], (alpha_prime * 2.0 * (difference - gap)).sum())
    alpha_prime_loss = -(alpha_prime * 2.0 * (difference - gap)).mean()
    assert _close(step.logged["train/alpha_prime_loss"], alpha_prime_loss)
    # Adam's first step moves by lr * g / (|g| + eps); d(loss)/d(log alpha') = -alpha' * w * mean(gap)
    grad = -alpha_prime * 2.0 * (difference - gap).mean()
    lr = model.critic_lr_schedule(1.0)
    expected = step.log_alpha_prime_before - lr * grad / (abs(grad) + 1e-8)
    assert model.log_alpha_prime.item() == pytest.approx(expected, abs=1e-7)
    # alpha' grows while the regulariser is above the target gap and shrinks below it
    assert np.sign(model.log_alpha_prime.item() - 1.0) == np.sign(difference.mean() - gap)


def test_critic_step_descends_the_hand_computed_loss():
    """Adam's first step is -lr * g / (|g| + eps): the step's weight change gives the sign and size of its gradient."""
    model = _model(cql_min_q_weight=2.0)
    step = OneStep(model)
    # the same loss as a function of the weights before the step, with plain torch operations for the gradient
    weights = {name: th.tensor(value, requires_grad=True) for name, value in step.critic_before.items()}
    obs = th.tensor(step.obs)
    scored = th.tensor(step.critic_calls[0][1])
    n_hidden = sum(1 for name in weights if name.startswith("weights."))
    inputs = th.cat([obs[:, None].expand(-1, scored.shape[1], -1), scored], dim=2)
    first = th.cat([weights["obs_weight"], weights["action_weight"]], dim=1)
    hidden = th.relu(th.einsum("bkd,edh->ebkh", inputs, first) + weights["input_bias"][:, None])
    for index in range(n_hidden):
        hidden = th.einsum("ebkh,eho->ebko", hidden, weights[f"weights.{index}"]) + weights[f"biases.{index}"][:, None]
        if index < n_hidden - 1:
            hidden = th.relu(hidden)
    q = hidden[..., 0]
    n = N_ACTIONS
    log_pi = th.tensor(np.concatenate([step.draws[2][1], step.draws[3][1]], axis=1))
    sampled = th.cat([q[:, :, 1 : 1 + n] + 2 * math.log(2.0), q[:, :, 1 + n :] - log_pi[None]], dim=2)
    difference = (th.logsumexp(sampled, dim=2) - q[:, :, 0]).mean(dim=1)
    td_target = th.tensor(step.td_target())
    loss = (q[:, :, 0] - td_target).square().mean(dim=1).sum() + 2.0 * difference.sum()
    assert loss.item() == pytest.approx(step.logged["train/critic_loss"], rel=1e-5)
    loss.backward()
    lr = model.critic_lr_schedule(1.0)
    for name, weight in weights.items():
        grad = weight.grad.numpy()
        expected = step.critic_before[name] - lr * grad / (np.abs(grad) + 1e-8)
        np.testing.assert_allclose(step.critic_after[name], expected, atol=2e-6, err_msg=name)


# ------------------------------------------------------------------------------ actor and entropy coefficient
def test_actor_loss_has_the_entropy_term():
    step = OneStep(_model())
    expected = step.actor_loss(step.ent_coef)
    assert step.ent_coef == pytest.approx(0.5)
    assert _close(step.logged["train/ent_coef"], step.ent_coef)
    assert _close(step.logged["train/actor_loss"], expected, rtol=1e-4)
    assert _differs(step.actor_loss(0.0), expected)


def test_actor_loss_with_a_fixed_entropy_coefficient():
    step = OneStep(_model(ent_coef=0.2), log_ent_coef=None)
    assert "train/ent_coef_loss" not in step.logged
    assert _close(step.logged["train/ent_coef"], 0.2)
    assert _close(step.logged["train/actor_loss"], step.actor_loss(0.2), rtol=1e-4)
    assert _differs(step.actor_loss(0.0), step.actor_loss(0.2))


def test_entropy_coefficient_loss_and_update():
    model = _model()
    step = OneStep(model)
    log_prob = _tanh_gaussian_log_prob(step.actor_before, step.obs, step.draws[0][0], step.model.actor.log_std_offset)
    target_entropy = model.target_entropy
    assert target_entropy == -2.0  # -dim(A)
    expected = -(step.log_ent_coef_before * (log_prob + target_entropy)).mean()
    assert _close(step.logged["train/ent_coef_loss"], expected, rtol=1e-4)
    assert _differs(expected, 0.0)
    grad = -(log_prob + target_entropy).mean()
    lr = model.actor_lr_schedule(1.0)
    assert model.log_ent_coef.item() == pytest.approx(step.log_ent_coef_before - lr * grad / (abs(grad) + 1e-8), abs=1e-7)


# ------------------------------------------------------------------------------ Cal-QL on online rows
def test_calql_bounds_online_rows_by_their_returns_in_a_real_learn():
    # reward bias 1 and the sparse-failure rule for raw reward 0: a failed step is worth 1, so every online episode
    # of PointEnv (4 steps of at most 0.2 per axis: the goal, within 0.2 of (1, 1), is out of reach) has
    # return-to-go 1 / (1 - 0.9) = 10 at each step
    env = PointEnv(max_steps=4)
    model = CalQL(
        "MlpPolicy",
        env,
        replay_buffer_kwargs=dict(dataset=_dataset(), offline_fraction=0.5, failure_reward=0.0),
        policy_kwargs=dict(net_arch=[8, 8]),
        gamma=GAMMA,
        batch_size=BATCH,
        cql_n_actions=N_ACTIONS,
        reward_bias=1.0,
        learning_starts=0,
        train_freq=1,
        gradient_steps=1,
        precision="fp32",
        seed=0,
        device="cpu",
    )
    buffer = model.replay_buffer
    # during learn(): what the bound of each gradient step got and gave (the real method, its result unchanged)
    seen = []
    bound = model._bound_policy_q_values

    def recording_bound(q_policy, mc_returns):
        bounded, rate = bound(q_policy, mc_returns)
        seen.append((_as_numpy(mc_returns)[:, 0], _as_numpy(bounded)))
        return bounded, rate

    model._bound_policy_q_values = recording_bound
    try:
        model.learn(20)
    finally:
        del model._bound_policy_q_values
    assert len(seen) == 20
    # the online rows (after the offline half) of the steps after the first episode's end carry its returns, 10,
    # and the bound raised their policy Q-values to at least 10; rows of the episode in progress carry -inf
    online_returns = np.concatenate([returns[BATCH // 2 :] for returns, _ in seen])
    assert np.isin(online_returns, (10.0, -np.inf)).all() and (online_returns == 10.0).sum() > 50
    for returns, bounded in seen:
        finished = returns == 10.0
        assert (bounded[:, finished] >= 10.0 - 1e-5).all()
    assert buffer.pos == 20 and buffer.failure_reward == 1.0
    assert (buffer.rewards[:20, 0] == 0.0).all() and buffer.timeouts[3:20:4, 0].all()
    np.testing.assert_allclose(buffer.mc_returns[:20, 0], 10.0, rtol=1e-6)
    step = OneStep(model)
    online = ~_as_numpy(step.batch.is_offline)[:, 0].astype(bool)
    assert online.sum() == BATCH // 2
    mc_returns = _as_numpy(step.batch.mc_returns)[:, 0]
    np.testing.assert_allclose(mc_returns[online], 10.0, rtol=1e-6)
    q = step.q_scored()
    n = N_ACTIONS
    log_pi = np.concatenate([step.draws[2][1], step.draws[3][1]], axis=1)

    def difference(lower):
        bounded = np.maximum(q[:, :, 1 + n :], lower[None, :, None])
        sampled = np.concatenate([q[:, :, 1 : 1 + n] + 2 * math.log(2.0), bounded - log_pi[None]], axis=2)
        return (_logsumexp(sampled, axis=2) - q[:, :, 0]).mean(axis=1)

    assert _close(step.logged["train/cql_difference"], difference(mc_returns).mean())
    assert _close(step.logged["train/calql_bound_rate"], (q[:, :, 1 + n :] < mc_returns[None, :, None]).mean())
    # the online rows' bound matters here: without it (-inf, an unfinished episode) the term would differ
    unbounded_online = np.where(online, -np.inf, mc_returns)
    assert _differs(difference(unbounded_online).mean(), difference(mc_returns).mean())
