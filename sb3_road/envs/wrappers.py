"""Wrappers that put gymnasium-robotics tasks into the paper's setting."""

from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np


class GoalReachingWrapper(gym.Wrapper):
    """
    Sparse goal reaching: reward 1 on the step where ``info["success"]`` holds, 0 otherwise, and the episode
    terminates there, so that the undiscounted return of an episode is its success.
    The success is also reported as ``info["is_success"]``, the key SB3 logs as ``success_rate``.
    Whatever reward the wrapped environment computes is discarded.

    :param env: environment whose ``step`` info holds a boolean ``"success"``
    """

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        obs, _, terminated, truncated, info = self.env.step(action)
        success = bool(info.get("success", False))
        info["is_success"] = success
        return obs, float(success), bool(terminated or success), bool(truncated), info

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(seed=seed, options=options)
        info["is_success"] = bool(info.get("success", False))
        return obs, info


class KitchenSuccessWrapper(gym.Wrapper):
    """
    FrankaKitchen bookkeeping: ``info["is_success"]`` is True once every sub-task of the episode is solved,
    ``info["num_subtasks_solved"]`` counts the sub-tasks solved so far. The reward (number of sub-tasks solved
    on this step) is kept, so that the return is the number of sub-tasks solved.

    :param env: a ``gymnasium_robotics`` ``KitchenEnv`` (possibly wrapped)
    """

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.num_subtasks = len(env.unwrapped.tasks_to_complete)

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        solved = len(info.get("episode_task_completions", []))
        info["num_subtasks_solved"] = solved
        info["is_success"] = solved == self.num_subtasks
        return obs, reward, terminated, truncated, info

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(seed=seed, options=options)
        info["num_subtasks_solved"] = 0
        info["is_success"] = False
        return obs, info


def flatten_observation(space: gym.spaces.Space, obs: Any) -> np.ndarray:
    """
    The flat float32 vector of an observation, exactly as ``gymnasium.wrappers.FlattenObservation``
    (and ``OfflineDataset.from_minari``) compute it.

    :param space: the (Dict) observation space
    :param obs: an observation of that space
    :return: flat observation
    """
    return np.asarray(gym.spaces.flatten(space, obs), dtype=np.float32)
