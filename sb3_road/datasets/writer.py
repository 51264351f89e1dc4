"""Episodes in memory, and writing them as a Minari dataset with ``minari.create_dataset_from_buffers``."""

import os
import shutil
import warnings
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np


@dataclass
class Episode:
    """
    One recorded episode. ``observations`` has one entry more than ``actions`` (the last next observation);
    for a Dict observation space it is a dict of such arrays (nested for nested Dict spaces).

    :param observations: (T + 1, ...) array or dict of them
    :param actions: (T, act_dim) array
    :param rewards: (T,) array
    :param terminations: (T,) bool array
    :param truncations: (T,) bool array
    :param success: whether the episode reached its task's success
    """

    observations: Any
    actions: np.ndarray
    rewards: np.ndarray
    terminations: np.ndarray
    truncations: np.ndarray
    success: bool = False

    def __len__(self) -> int:
        return len(self.rewards)

    @property
    def episode_return(self) -> float:
        return float(np.sum(self.rewards))


def stack_observations(observations: list[Any]) -> Any:
    """
    Stack a list of observations (arrays or possibly nested dicts of arrays) along a new first axis.

    :param observations: per-step observations
    :return: stacked array or dict of stacked arrays
    """
    first = observations[0]
    if isinstance(first, dict):
        return {key: stack_observations([obs[key] for obs in observations]) for key in first}
    return np.asarray(np.stack(observations))


def slice_observations(observations: Any, start: int, stop: int) -> Any:
    """
    ``observations[start:stop]`` for an array or a (nested) dict of arrays.
    """
    if isinstance(observations, dict):
        return {key: slice_observations(value, start, stop) for key, value in observations.items()}
    return observations[start:stop]


def make_episode(
    observations: list[Any],
    actions: list[np.ndarray],
    rewards: list[float],
    terminations: list[bool],
    truncations: list[bool],
    success: bool = False,
) -> Episode:
    """
    Build an :class:`Episode` from per-step lists.
    """
    return Episode(
        observations=stack_observations(observations),
        actions=np.asarray(actions, dtype=np.float32),
        rewards=np.asarray(rewards, dtype=np.float64),
        terminations=np.asarray(terminations, dtype=bool),
        truncations=np.asarray(truncations, dtype=bool),
        success=success,
    )


def dataset_exists(dataset_id: str) -> bool:
    """
    Whether a dataset with this id is in the local Minari store (``MINARI_DATASETS_PATH``).
    """
    from minari.storage.datasets_root_dir import get_dataset_path

    return os.path.exists(get_dataset_path(dataset_id))


def write_minari_dataset(
    dataset_id: str,
    episodes: list[Episode],
    observation_space: gym.spaces.Space,
    action_space: gym.spaces.Space,
    ref_min_score: float,
    ref_max_score: float,
    description: str,
    env_spec: gym.envs.registration.EnvSpec | None = None,
    eval_env: str | None = None,
    algorithm_name: str | None = None,
    overwrite: bool = False,
):
    """
    Write episodes into the local Minari store with ``minari.create_dataset_from_buffers`` (no jax needed).

    :param dataset_id: e.g. ``sb3_road/pointmaze-medium-diverse-v0``
    :param episodes: the episodes
    :param observation_space: the observation space of the stored observations
    :param action_space: the action space
    :param ref_min_score: reference return of a random policy (stored in the metadata)
    :param ref_max_score: reference return of an expert policy
    :param description: how the dataset was made
    :param env_spec: spec of the environment the data was collected in (stored, to recover it)
    :param eval_env: id of the evaluation environment
    :param algorithm_name: name of the behaviour policy
    :param overwrite: replace an existing dataset with this id; otherwise an existing id raises ``ValueError``
    :return: the ``minari.MinariDataset``
    """
    import minari
    from minari.data_collector.episode_buffer import EpisodeBuffer
    from minari.storage.datasets_root_dir import get_dataset_path

    if not episodes:
        raise ValueError(f"No episodes to write for {dataset_id}: raise --steps")
    if dataset_exists(dataset_id):
        if not overwrite:
            raise ValueError(
                f"Dataset {dataset_id} already exists in the local Minari store ({get_dataset_path(dataset_id)}); "
                "pass --overwrite to replace it or --dataset-id to pick another id"
            )
        shutil.rmtree(get_dataset_path(dataset_id))
    buffers = [
        EpisodeBuffer(
            id=index,
            observations=episode.observations,
            actions=np.asarray(episode.actions, dtype=action_space.dtype),
            rewards=np.asarray(episode.rewards, dtype=np.float64),
            terminations=np.asarray(episode.terminations, dtype=bool),
            truncations=np.asarray(episode.truncations, dtype=bool),
        )
        for index, episode in enumerate(episodes)
    ]
    with warnings.catch_warnings():
        # minari nags about code_permalink / author_email, which a locally made dataset does not have
        warnings.filterwarnings(
            "ignore",
            message=".*(code_permalink|author_email|algorithm_name|eval_env|env_spec is None).*",
            category=UserWarning,
        )
        dataset = minari.create_dataset_from_buffers(
            dataset_id=dataset_id,
            buffer=buffers,
            env=env_spec,
            eval_env=eval_env,
            observation_space=observation_space,
            action_space=action_space,
            algorithm_name=algorithm_name,
            author="sb3_road",
            ref_min_score=float(ref_min_score),
            ref_max_score=float(ref_max_score),
            description=description,
        )
    if "ref_min_score" not in dataset.storage.metadata:
        # minari only records reference scores next to an evaluation environment; keep them without one too
        dataset.storage.update_metadata({"ref_min_score": float(ref_min_score), "ref_max_score": float(ref_max_score)})
        dataset = minari.MinariDataset(dataset.storage.data_path)
    return dataset


def summarize(episodes: list[Episode]) -> dict[str, float]:
    """
    Size and quality of a set of episodes: steps, episodes, success rate, mean return.
    """
    lengths = np.array([len(episode) for episode in episodes])
    return {
        "steps": int(lengths.sum()),
        "episodes": len(episodes),
        "success_rate": float(np.mean([episode.success for episode in episodes])) if episodes else 0.0,
        "mean_return": float(np.mean([episode.episode_return for episode in episodes])) if episodes else 0.0,
    }
