import numpy as np
import pytest

from sb3_road.common.returns import discounted_returns_to_go, episode_returns_to_go


def test_dense_terminal_episode():
    returns = discounted_returns_to_go(np.array([1.0, 2.0, 3.0]), terminated=True, gamma=0.5)
    # G2 = 3, G1 = 2 + 0.5 * 3 = 3.5, G0 = 1 + 0.5 * 3.5 = 2.75
    np.testing.assert_allclose(returns, [2.75, 3.5, 3.0])


def test_timeout_is_cut_unless_bootstrapped():
    rewards = np.array([0.0, 1.0])
    np.testing.assert_allclose(discounted_returns_to_go(rewards, terminated=False, gamma=0.9), [0.9, 1.0])
    # bootstrapped: the last reward repeats forever, 1 / (1 - 0.9) = 10
    np.testing.assert_allclose(
        discounted_returns_to_go(rewards, terminated=False, gamma=0.9, timeout_bootstrap=True), [9.0, 10.0], rtol=1e-6
    )
    # a terminal is never bootstrapped
    np.testing.assert_allclose(
        discounted_returns_to_go(rewards, terminated=True, gamma=0.9, timeout_bootstrap=True), [0.9, 1.0]
    )


def test_sparse_all_failure_rule():
    rewards = np.full(4, -5.0)
    returns = discounted_returns_to_go(rewards, terminated=False, gamma=0.99, failure_reward=-5.0)
    np.testing.assert_allclose(returns, np.full(4, -500.0), rtol=1e-6)
    # without the rule: a truncated geometric sum
    plain = discounted_returns_to_go(rewards, terminated=False, gamma=0.99)
    assert plain[0] == pytest.approx(-5.0 * (1 - 0.99**4) / 0.01, rel=1e-5)
    # one success breaks the rule
    rewards[-1] = 5.0
    returns = discounted_returns_to_go(rewards, terminated=True, gamma=0.5, failure_reward=-5.0)
    np.testing.assert_allclose(returns, [-5 - 2.5 - 1.25 + 0.625, -5 - 2.5 + 1.25, -5 + 2.5, 5.0])


def test_the_all_failure_rule_holds_for_float32_rewards_of_any_bias():
    # the buffer scales float32 dataset rewards: 0 * 10 + (-0.1) is float32(-0.1), not the float64 -0.1
    rewards = np.zeros(3, dtype=np.float32) * 10.0 + (-0.1)
    assert rewards.dtype == np.float32 and float(rewards[0]) != -0.1
    returns = discounted_returns_to_go(rewards, terminated=False, gamma=0.9, failure_reward=0.0 * 10.0 + (-0.1))
    np.testing.assert_allclose(returns, np.full(3, -1.0), rtol=1e-6)  # -0.1 / (1 - 0.9)


def test_episode_split():
    rewards = np.array([1.0, 1.0, 0.0, 2.0], dtype=np.float32)
    terminals = np.array([False, True, False, False])
    returns = episode_returns_to_go(rewards, np.array([2, 4]), terminals, gamma=0.5)
    np.testing.assert_allclose(returns, [1.5, 1.0, 1.0, 2.0])
