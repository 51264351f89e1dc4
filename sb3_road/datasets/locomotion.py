"""HalfCheetah datasets of Appendix G: random, and a medium-replay-like replay buffer of a short SAC run."""

from typing import Any

import gymnasium as gym
import numpy as np

from sb3_road.datasets.writer import Episode, make_episode

HALFCHEETAH_ID = "HalfCheetah-v5"


def random_episodes(num_steps: int, seed: int, progress: Any = None) -> list[Episode]:
    """
    Uniformly random actions in HalfCheetah-v5 (episodes of 1000 steps, truncated).

    :param num_steps: total number of transitions
    :param seed: seed of the resets and the action sampler
    :param progress: callable ``progress(n)`` told of each ``n`` new steps, or None
    :return: episodes
    """
    env = gym.make(HALFCHEETAH_ID)
    env.action_space.seed(seed)
    episodes = []
    steps = 0
    index = 0
    while steps < num_steps:
        obs, _ = env.reset(seed=seed * 100_003 + index)
        index += 1
        observations, actions, rewards, terminations, truncations = [obs], [], [], [], []
        while steps + len(rewards) < num_steps:
            action = env.action_space.sample()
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


def sac_replay_episodes(
    num_steps: int, seed: int, progress: Any = None, learning_starts: int | None = None
) -> tuple[list[Episode], float]:
    """
    Medium-replay-like data: everything a short SAC run (SB3, 64-64 networks, 1 gradient step per env step)
    put in its replay buffer, in order, split into episodes. Like D4RL's medium-replay, it goes from random
    behaviour to whatever the agent reached by the end of the run.

    :param num_steps: environment steps of the SAC run (= transitions of the dataset)
    :param seed: seed of SAC and the environment
    :param progress: callable ``progress(n)`` told of each ``n`` new steps, or None
    :param learning_starts: random steps before SAC trains (default: a tenth of the run, at most 1000)
    :return: episodes, and the mean return of the run's last complete episodes (up to 5)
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
    env.close()
    return episodes, final_return
