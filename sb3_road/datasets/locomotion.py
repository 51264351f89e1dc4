"""
HalfCheetah datasets of Appendix G: random, medium-replay-like (the replay buffer of a short SAC run) and
medium-like (rollouts of that run's final policy).
"""

from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np

from sb3_road.datasets.writer import Episode, make_episode

HALFCHEETAH_ID = "HalfCheetah-v5"


def _rollouts(num_steps: int, first_reset_seed: int, act: Callable[[np.ndarray], np.ndarray], progress: Any) -> list[Episode]:
    """Episodes of ``act(obs)`` in HalfCheetah-v5 (1000 steps, truncated), ``num_steps`` transitions in all."""
    env = gym.make(HALFCHEETAH_ID)
    episodes = []
    steps = 0
    index = 0
    while steps < num_steps:
        obs, _ = env.reset(seed=first_reset_seed + index)
        index += 1
        observations, actions, rewards, terminations, truncations = [obs], [], [], [], []
        while steps + len(rewards) < num_steps:
            action = act(obs)
            obs, reward, terminated, truncated, _ = env.step(action)
            observations.append(obs)
            actions.append(action)
            rewards.append(float(reward))
            terminations.append(bool(terminated))
            truncations.append(bool(truncated))
            if terminated or truncated:
                break
        truncations[-1] = truncations[-1] or not terminations[-1]
        episodes.append(make_episode(observations, actions, rewards, terminations, truncations))
        steps += len(rewards)
        if progress is not None:
            progress(len(rewards))
    env.close()
    return episodes


def random_episodes(num_steps: int, seed: int, progress: Any = None) -> list[Episode]:
    """
    Uniformly random actions in HalfCheetah-v5 (episodes of 1000 steps, truncated).

    :param num_steps: total number of transitions
    :param seed: seed of the resets and the action sampler
    :param progress: callable ``progress(n)`` told of each ``n`` new steps, or None
    :return: episodes
    """
    env = gym.make(HALFCHEETAH_ID)
    action_space = env.action_space
    env.close()
    action_space.seed(seed)
    return _rollouts(num_steps, seed * 100_003, lambda _obs: action_space.sample(), progress)


def train_sac(num_steps: int, seed: int, progress: Any = None, learning_starts: int | None = None) -> Any:
    """
    A short SAC run in HalfCheetah-v5 (SB3, 64-64 networks, 1 gradient step per env step, one torch thread).
    The medium-replay-like and medium-like datasets both come from it, so that for the same ``num_steps`` and
    ``seed`` they are the buffer and the final policy of one run, as D4RL's medium-replay and medium are.

    :param num_steps: environment steps of the run
    :param seed: seed of SAC and the environment
    :param progress: callable ``progress(n)`` told of each ``n`` new steps, or None
    :param learning_starts: random steps before SAC trains (default: a tenth of the run, at most 1000)
    :return: the trained ``stable_baselines3.SAC`` model, whose replay buffer holds the whole run
    """
    import torch
    from stable_baselines3 import SAC
    from stable_baselines3.common.callbacks import BaseCallback

    class _Progress(BaseCallback):
        def _on_step(self) -> bool:
            if progress is not None:
                progress(1)
            return True

    env = gym.make(HALFCHEETAH_ID)
    model = SAC(
        "MlpPolicy",
        env,
        buffer_size=num_steps + 1,
        learning_starts=min(1000, max(num_steps // 10, 1)) if learning_starts is None else learning_starts,
        batch_size=128,
        policy_kwargs=dict(net_arch=[64, 64]),
        seed=seed,
        device="cpu",
        verbose=0,
    )
    # small networks on a shared CPU: one thread is faster than several fighting for the cores
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        model.learn(num_steps, callback=_Progress())
    finally:
        torch.set_num_threads(threads)
    env.close()
    return model


def sac_replay_episodes(
    num_steps: int, seed: int, progress: Any = None, learning_starts: int | None = None
) -> tuple[list[Episode], float]:
    """
    Medium-replay-like data: everything a short SAC run (:func:`train_sac`) put in its replay buffer, in order,
    split into episodes. Like D4RL's medium-replay, it goes from random behaviour to whatever the agent reached
    by the end of the run.

    :param num_steps: environment steps of the SAC run (= transitions of the dataset)
    :param seed: seed of SAC and the environment
    :param progress: callable ``progress(n)`` told of each ``n`` new steps, or None
    :param learning_starts: random steps before SAC trains (default: a tenth of the run, at most 1000)
    :return: episodes, and the mean return of the run's last complete episodes (up to 5)
    """
    model = train_sac(num_steps, seed, progress=progress, learning_starts=learning_starts)
    buffer = model.replay_buffer
    size = buffer.size()
    obs = buffer.observations[:size, 0]
    next_obs = buffer.next_observations[:size, 0]
    actions = buffer.actions[:size, 0]
    rewards = buffer.rewards[:size, 0]
    dones = buffer.dones[:size, 0].astype(bool)
    timeouts = buffer.timeouts[:size, 0].astype(bool)
    ends = list(np.flatnonzero(dones) + 1)
    if not ends or ends[-1] != size:
        ends.append(size)
    episodes = []
    start = 0
    for end in ends:
        terminations = dones[start:end] & ~timeouts[start:end]
        truncations = np.zeros(end - start, dtype=bool)
        truncations[-1] = not terminations[-1]
        episodes.append(
            Episode(
                observations=np.concatenate([obs[start:end], next_obs[end - 1 : end]]).astype(np.float64),
                actions=actions[start:end].astype(np.float32),
                rewards=rewards[start:end].astype(np.float64),
                terminations=terminations,
                truncations=truncations,
            )
        )
        start = end
    complete = [ep.episode_return for ep in episodes if len(ep) == 1000]
    final_return = float(np.mean(complete[-5:])) if complete else float("nan")
    return episodes, final_return


def sac_policy_episodes(
    num_steps: int, seed: int, progress: Any = None, sac_steps: int | None = None
) -> tuple[list[Episode], float]:
    """
    Medium-like data: rollouts of the final policy of a short SAC run (:func:`train_sac`), with actions sampled
    from the policy (not its mean), like D4RL's medium, whose policy was stopped at about a third of expert.

    :param num_steps: transitions of the dataset
    :param seed: seed of the SAC run; the rollouts' resets and action noise use seeds derived from it
    :param progress: callable ``progress(n)`` told of each ``n`` new steps (the SAC run's, then the rollouts'), or None
    :param sac_steps: environment steps of the SAC run (default: ``num_steps``, so that ``halfcheetah-medium`` and
        ``halfcheetah-medium-replay`` of the same size and seed come from the same run)
    :return: episodes, and the mean return of the SAC run's last complete episodes (up to 5)
    """
    import torch

    model = train_sac(num_steps if sac_steps is None else sac_steps, seed, progress=progress)
    run_returns = [float(info["r"]) for info in model.ep_info_buffer]
    final_return = float(np.mean(run_returns[-5:])) if run_returns else float("nan")
    torch.manual_seed(seed + 20_000)
    episodes = _rollouts(num_steps, seed * 100_003 + 50_000, lambda obs: model.predict(obs, deterministic=False)[0], progress)
    return episodes, final_return
