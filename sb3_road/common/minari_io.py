"""
Reading Minari datasets from the local store into flat arrays (minari is imported here only).

This module knows nothing of :class:`~sb3_road.common.datasets.OfflineDataset`: it returns the arrays and metadata,
and ``OfflineDataset.from_minari`` builds the dataset from them (``datasets`` depends on ``minari_io``, never the
other way round).
"""

import json
import os
from typing import Any

import numpy as np
from gymnasium import spaces


def flatten_batch(space: spaces.Space, values: Any) -> np.ndarray:
    """
    Flatten a batch of observations of ``space`` the way ``gymnasium.spaces.flatten`` flattens one.

    :param space: the (possibly nested Dict) observation space
    :param values: an array of shape (T, ...) for a Box, a dict of such batches for a Dict
    :return: float32 array of shape (T, flatdim)
    """
    if isinstance(space, spaces.Dict):
        parts = [flatten_batch(subspace, values[key]) for key, subspace in space.spaces.items()]
        return np.concatenate(parts, axis=1)
    if isinstance(space, spaces.Box):
        values = np.asarray(values)
        return values.reshape(len(values), -1).astype(np.float32)
    if isinstance(space, spaces.Discrete):
        values = np.asarray(values).reshape(-1).astype(np.int64) - int(space.start)
        out = np.zeros((len(values), int(space.n)), dtype=np.float32)
        out[np.arange(len(values)), values] = 1.0
        return out
    raise ValueError(f"Cannot flatten observations of space {space}: only Box, Discrete and Dict spaces are supported.")


def _data_folder(path: str) -> str | None:
    """The Minari data folder (the one holding metadata.json) at or below ``path``."""
    for candidate in (path, os.path.join(path, "data")):
        if os.path.isfile(os.path.join(candidate, "metadata.json")):
            return candidate
    return None


def download(dataset_id: str) -> None:
    """
    Fetch a dataset from Minari's remote into the local store, with Minari's own ``minari.download_dataset``.
    Only called when asked (``download=True``, ``sb3-road train --download``).

    :param dataset_id: a Minari id such as ``D4RL/antmaze/large-diverse-v1``
    """
    import minari

    try:
        minari.download_dataset(dataset_id)
    except Exception as error:
        raise ValueError(
            f"Could not download the Minari dataset '{dataset_id}' ({type(error).__name__}: {error}). Check the id "
            "(`minari list remote`) and the network, or copy the dataset into the local store by hand."
        ) from error


def _open(dataset_id_or_path: str, download_missing: bool = False):
    import minari
    from minari.dataset.minari_dataset import MinariDataset
    from minari.storage.datasets_root_dir import get_dataset_path

    if os.path.isdir(dataset_id_or_path):
        folder = _data_folder(dataset_id_or_path)
        if folder is None:
            raise ValueError(
                f"'{dataset_id_or_path}' is a folder but not a Minari dataset (no metadata.json in it or in its 'data/')."
            )
        return MinariDataset(folder)
    folder = _data_folder(str(get_dataset_path(dataset_id_or_path)))
    if folder is None and download_missing:
        download(dataset_id_or_path)
        folder = _data_folder(str(get_dataset_path(dataset_id_or_path)))
    if folder is None:
        root = os.environ.get("MINARI_DATASETS_PATH", os.path.join("~", ".minari", "datasets"))
        local = sorted(minari.list_local_datasets())
        raise ValueError(
            f"The Minari dataset '{dataset_id_or_path}' is not in the local store ({root}). "
            f"Local datasets: {local if local else 'none'}. Download it with `sb3-road train --download` "
            f"(`download: true` in a config, `OfflineDataset.from_minari(..., download=True)`) or "
            f"`minari download {dataset_id_or_path}` on a machine with internet and copy it into the store, point "
            "MINARI_DATASETS_PATH at a store that has it, or generate one here with `sb3-road collect`."
        )
    return MinariDataset(folder)


def read_minari_dataset(dataset_id_or_path: str | os.PathLike, download_missing: bool = False) -> dict[str, Any]:
    """
    Read every episode of a Minari dataset into flat D4RL-style arrays.

    :param dataset_id_or_path: a Minari id or a dataset folder
    :param download_missing: download an id that is not in the local store with Minari's own download
        (default: never download)
    :return: the keyword arguments of ``OfflineDataset``: ``observations``, ``actions``, ``rewards``,
        ``next_observations``, ``terminals``, ``timeouts``, ``ref_min_score``, ``ref_max_score`` and ``source``
        (the id, or the folder as an absolute path)
    """
    source = os.fspath(dataset_id_or_path)
    if os.path.isdir(source):
        # a folder is stored absolute, so that a saved model loads from any working directory
        source = os.path.abspath(source)
    try:
        dataset = _open(source, download_missing)
    except json.JSONDecodeError as error:  # a ValueError, but not one of ours
        raise ValueError(
            f"Could not read the Minari dataset '{source}': its metadata.json is corrupt ({error}); copy the dataset again."
        ) from error
    except ValueError:
        raise
    except Exception as error:
        raise ValueError(f"Could not read the Minari dataset '{source}' ({type(error).__name__}: {error}).") from error
    observation_space = dataset.observation_space
    columns: dict[str, list[np.ndarray]] = {name: [] for name in ("obs", "next_obs", "actions", "rewards", "term", "trunc")}
    try:
        for episode in dataset.iterate_episodes():
            observations = flatten_batch(observation_space, episode.observations)
            length = len(episode.rewards)
            columns["obs"].append(observations[:length])
            columns["next_obs"].append(observations[1 : length + 1])
            columns["actions"].append(np.asarray(episode.actions, dtype=np.float32).reshape(length, -1))
            columns["rewards"].append(np.asarray(episode.rewards, dtype=np.float32).reshape(-1))
            terminations = np.asarray(episode.terminations, dtype=bool).reshape(-1)
            truncations = np.asarray(episode.truncations, dtype=bool).reshape(-1).copy()
            # the end of a recorded episode closes it even when the file says neither
            if not terminations[-1]:
                truncations[-1] = True
            columns["term"].append(terminations)
            columns["trunc"].append(truncations)
    except Exception as error:
        raise ValueError(
            f"The Minari dataset '{source}' is corrupt or unreadable ({type(error).__name__}: {error})."
        ) from error
    if not columns["obs"]:
        raise ValueError(f"The Minari dataset '{source}' is empty (0 episodes).")
    metadata = dataset.storage.metadata
    return dict(
        observations=np.concatenate(columns["obs"]),
        actions=np.concatenate(columns["actions"]),
        rewards=np.concatenate(columns["rewards"]),
        next_observations=np.concatenate(columns["next_obs"]),
        terminals=np.concatenate(columns["term"]),
        timeouts=np.concatenate(columns["trunc"]) & ~np.concatenate(columns["term"]),
        ref_min_score=metadata.get("ref_min_score"),
        ref_max_score=metadata.get("ref_max_score"),
        source=source,
        # the Dict space before flattening, to name missing keys when the spaces do not match
        source_observation_space=observation_space,
    )
