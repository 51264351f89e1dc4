"""Monte-Carlo returns-to-go, the reference values of Cal-QL's lower bound."""

import numpy as np


def discounted_returns_to_go(
    rewards: np.ndarray,
    terminated: bool,
    gamma: float,
    failure_reward: float | None = None,
    timeout_bootstrap: bool = False,
) -> np.ndarray:
    """
    Discounted return-to-go of every step of one episode, ``G_t = r_t + gamma * G_{t+1}``.

    The recursion is cut at a terminal (nothing follows it). An episode that ended by a
    time limit is not a terminal, so its tail is only cut when ``timeout_bootstrap`` is False;
    otherwise its last reward is assumed to repeat forever (``r_T / (1 - gamma)``).

    Sparse-reward rule of the Cal-QL authors' code: an episode whose (scaled) rewards all equal
    ``failure_reward`` gets ``failure_reward / (1 - gamma)`` at every step, as if the failure
    went on forever, whatever the episode's length.

    :param rewards: the episode's rewards, already scaled and biased, shape (T,)
    :param terminated: whether the episode's last step is a terminal
    :param gamma: discount factor
    :param failure_reward: the reward of a failed step of a sparse task, or None to disable the rule
    :param timeout_bootstrap: bootstrap a time-limited episode's tail with its last reward
    :return: returns-to-go, float32 array of shape (T,)
    """
    if gamma >= 1.0 and (failure_reward is not None or (timeout_bootstrap and not terminated)):
        raise ValueError(
            f"gamma={gamma}: the all-failure rule (failure_reward) and timeout_bootstrap sum a reward forever, which "
            "needs gamma < 1; use gamma < 1, or failure_reward=None and timeout_bootstrap=False."
        )
    # compared in float32, as the authors' code does: float32 rewards scaled and biased (bias -0.1) are not equal to
    # the float64 failure reward, and the rule would never fire
    if (
        failure_reward is not None
        and len(rewards)
        and np.all(np.asarray(rewards, dtype=np.float32) == np.float32(failure_reward))
    ):
        return np.full(len(rewards), failure_reward / (1.0 - gamma), dtype=np.float32)
    rewards = np.asarray(rewards, dtype=np.float64)
    length = len(rewards)
    if length == 0:
        return np.zeros(0, dtype=np.float32)
    returns = np.empty(length, dtype=np.float64)
    # the return after the last step: nothing, or (bootstrapped) its reward repeated forever, r_T / (1 - gamma)
    tail = rewards[-1] / (1.0 - gamma) if timeout_bootstrap and not terminated else 0.0
    for t in range(length - 1, -1, -1):
        tail = rewards[t] + gamma * tail
        returns[t] = tail
    return returns.astype(np.float32)


def episode_returns_to_go(
    rewards: np.ndarray,
    episode_ends: np.ndarray,
    terminals: np.ndarray,
    gamma: float,
    failure_reward: float | None = None,
    timeout_bootstrap: bool = False,
) -> np.ndarray:
    """
    Returns-to-go of a flat array of transitions split into episodes.

    :param rewards: scaled rewards, shape (N,)
    :param episode_ends: exclusive end index of each episode, increasing, last one equal to N
    :param terminals: terminal flags, shape (N,)
    :param gamma: discount factor
    :param failure_reward: see :func:`discounted_returns_to_go`
    :param timeout_bootstrap: see :func:`discounted_returns_to_go`
    :return: returns-to-go, float32 array of shape (N,)
    """
    out = np.empty(len(rewards), dtype=np.float32)
    start = 0
    for end in episode_ends:
        out[start:end] = discounted_returns_to_go(
            rewards[start:end], bool(terminals[end - 1]), gamma, failure_reward, timeout_bootstrap
        )
        start = end
    return out
