"""Offline datasets: transitions, episode boundaries and reference scores, read from Minari, npz or arrays."""

import os
from typing import Any

import numpy as np
from gymnasium import spaces

# D4RL array names, in the order ``from_arrays`` takes them
_FIELDS = ("observations", "actions", "rewards", "next_observations", "terminals", "timeouts")


def _check_finite(name: str, array: np.ndarray) -> None:
    if np.issubdtype(array.dtype, np.floating):
        bad = ~np.isfinite(array)
        if bad.any():
            rows = int(bad.reshape(len(array), -1).any(axis=1).sum()) if array.ndim > 1 else int(bad.sum())
            raise ValueError(
                f"The offline dataset has {int(bad.sum())} NaN/inf values in '{name}' (in {rows} of {len(array)} rows). "
                "Remove or repair those transitions before building the dataset."
            )


class OfflineDataset:
    """
    A static dataset of transitions with episode boundaries, as D4RL and Minari describe it.

    Arrays are flat over all transitions. Episodes are contiguous, and ``episode_ends[i]`` is the
    exclusive end index of episode ``i``. An episode ends at a terminal (the environment's
    ``terminated``) or at a timeout (a time limit or the end of a recording).
    Use the constructors :meth:`from_arrays`, :meth:`from_npz` and :meth:`from_minari`.

    :param observations: shape (N, obs_dim), float32
    :param actions: shape (N, act_dim), float32
    :param rewards: shape (N,), float32, as recorded (no scale or bias)
    :param next_observations: shape (N, obs_dim), float32
    :param terminals: shape (N,), bool
    :param timeouts: shape (N,), bool; the last transition of the dataset always closes an episode
    :param ref_min_score: return of a random policy, for normalized scores (None if unknown)
    :param ref_max_score: return of an expert policy, for normalized scores (None if unknown)
    :param source: Minari id or file path that the dataset was read from; a saved model stores
        this reference instead of the arrays and reads the source again on ``load()``
    :param source_kwargs: keyword arguments that were given with the source, for reloading
    """

    def __init__(
        self,
        observations: np.ndarray,
        actions: np.ndarray,
        rewards: np.ndarray,
        next_observations: np.ndarray,
        terminals: np.ndarray,
        timeouts: np.ndarray,
        ref_min_score: float | None = None,
        ref_max_score: float | None = None,
        source: str | None = None,
        source_kwargs: dict[str, Any] | None = None,
    ):
        observations = np.asarray(observations, dtype=np.float32)
        actions = np.asarray(actions, dtype=np.float32)
        n = len(observations)
        if n == 0:
            raise ValueError("The offline dataset is empty (0 transitions): give at least one transition.")
        if observations.ndim == 1:
            observations = observations[:, None]
        if actions.ndim == 1:
            actions = actions[:, None]
        next_observations = np.asarray(next_observations, dtype=np.float32).reshape(observations.shape)
        rewards = np.asarray(rewards, dtype=np.float32).reshape(-1)
        terminals = np.asarray(terminals).reshape(-1).astype(bool)
        timeouts = np.asarray(timeouts).reshape(-1).astype(bool)
        for name, array in zip(_FIELDS, (observations, actions, rewards, next_observations, terminals, timeouts)):
            if len(array) != n:
                raise ValueError(
                    f"The offline dataset's fields differ in length: 'observations' has {n} rows, '{name}' has {len(array)}."
                )
            _check_finite(name, array)
        self.observations = observations
        self.actions = actions
        self.rewards = rewards
        self.next_observations = next_observations
        self.terminals = terminals
        self.timeouts = timeouts
        ends = np.flatnonzero(terminals | timeouts) + 1
        if len(ends) == 0 or ends[-1] != n:
            ends = np.append(ends, n)
        self.episode_ends = ends.astype(np.int64)
        self.ref_min_score = None if ref_min_score is None else float(ref_min_score)
        self.ref_max_score = None if ref_max_score is None else float(ref_max_score)
        self.source = source
        self.source_kwargs = dict(source_kwargs or {})

    # ------------------------------------------------------------------ constructors
    @classmethod
    def from_arrays(
        cls,
        observations: np.ndarray,
        actions: np.ndarray,
        rewards: np.ndarray,
        terminals: np.ndarray,
        timeouts: np.ndarray | None = None,
        next_observations: np.ndarray | None = None,
        ref_min_score: float | None = None,
        ref_max_score: float | None = None,
    ) -> "OfflineDataset":
        """
        Build a dataset from D4RL-style flat arrays.

        Without ``next_observations``, the next observation of a step is the following row's
        observation; the last step of each episode then has no successor, so it is dropped.

        :param observations: shape (N, obs_dim)
        :param actions: shape (N, act_dim)
        :param rewards: shape (N,)
        :param terminals: shape (N,)
        :param timeouts: shape (N,), or None for no timeouts
        :param next_observations: shape (N, obs_dim), or None
        :param ref_min_score: return of a random policy, or None
        :param ref_max_score: return of an expert policy, or None
        :return: the dataset
        """
        observations = np.asarray(observations, dtype=np.float32)
        if len(observations) == 0:
            raise ValueError("The offline dataset is empty (0 transitions): give at least one transition.")
        terminals = np.asarray(terminals).reshape(-1).astype(bool)
        timeouts = np.zeros_like(terminals) if timeouts is None else np.asarray(timeouts).reshape(-1).astype(bool)
        if next_observations is None:
            lengths = {"actions": len(actions), "rewards": len(np.asarray(rewards).reshape(-1))}
            lengths.update(terminals=len(terminals), timeouts=len(timeouts))
            for name, length in lengths.items():
                if length != len(observations):
                    raise ValueError(
                        f"The offline dataset's fields differ in length: 'observations' has {len(observations)} rows, "
                        f"'{name}' has {length}."
                    )
            # a row's successor is the next row; the last row of a time-limited episode has none, so it
            # is dropped (as D4RL's qlearning_dataset does) and the row before it closes the episode
            ends_here = terminals | timeouts
            keep = ~(timeouts & ~terminals)
            keep[-1] = bool(terminals[-1])
            next_observations = np.empty_like(observations)
            next_observations[:-1] = observations[1:]
            # a terminal's successor is never bootstrapped from; keep it inside its own episode
            next_observations[terminals] = observations[terminals]
            next_observations[-1] = observations[-1]
            new_timeouts = np.zeros_like(timeouts)
            new_timeouts[:-1] = ~keep[1:] & ~ends_here[:-1]
            return cls(
                observations[keep],
                np.asarray(actions)[keep],
                np.asarray(rewards).reshape(-1)[keep],
                next_observations[keep],
                terminals[keep],
                new_timeouts[keep],
                ref_min_score,
                ref_max_score,
            )
        return cls(observations, actions, rewards, next_observations, terminals, timeouts, ref_min_score, ref_max_score)

    @classmethod
    def from_npz(cls, path: str | os.PathLike) -> "OfflineDataset":
        """
        Read D4RL-style arrays from an ``.npz`` file: ``observations``, ``actions``, ``rewards``,
        ``terminals`` and optionally ``timeouts``, ``next_observations``, ``ref_min_score``, ``ref_max_score``.

        :param path: the file
        :return: the dataset
        """
        path = os.fspath(path)
        if not os.path.isfile(path):
            raise ValueError(f"No such dataset file: '{path}'. Give the path of an existing .npz file.")
        try:
            with np.load(path, allow_pickle=False) as data:
                arrays = {key: data[key] for key in data.files}
        except Exception as error:
            raise ValueError(f"Could not read '{path}' as an .npz dataset ({type(error).__name__}: {error}).") from error
        missing = [key for key in ("observations", "actions", "rewards", "terminals") if key not in arrays]
        if missing:
            raise ValueError(f"The .npz dataset '{path}' lacks the arrays {missing}; it has {sorted(arrays)}.")
        refs = {key: float(arrays[key]) for key in ("ref_min_score", "ref_max_score") if key in arrays}
        dataset = cls.from_arrays(
            observations=arrays["observations"],
            actions=arrays["actions"],
            rewards=arrays["rewards"],
            terminals=arrays["terminals"],
            timeouts=arrays.get("timeouts"),
            next_observations=arrays.get("next_observations"),
            **refs,
        )
        dataset.source = os.path.abspath(path)
        return dataset

    def to_npz(self, path: str | os.PathLike) -> str:
        """
        Write the dataset as D4RL-style arrays that :meth:`from_npz` reads back.

        :param path: the file to write (``.npz``)
        :return: the path written
        """
        path = os.fspath(path)
        scores = (("ref_min_score", self.ref_min_score), ("ref_max_score", self.ref_max_score))
        np.savez(
            path,
            observations=self.observations,
            actions=self.actions,
            rewards=self.rewards,
            terminals=self.terminals,
            timeouts=self.timeouts,
            next_observations=self.next_observations,
            **{key: value for key, value in scores if value is not None},
        )
        return path

    @classmethod
    def from_minari(cls, dataset_id_or_path: str | os.PathLike, download: bool = False) -> "OfflineDataset":
        """
        Read a Minari dataset from the local store (``MINARI_DATASETS_PATH``, default ``~/.minari/datasets``)
        or from a dataset folder. Nothing is downloaded unless ``download=True``.

        Dict observations (PointMaze, AntMaze, Kitchen) are flattened with ``gymnasium.spaces.flatten``
        over the dataset's observation space, which is what ``gymnasium.wrappers.FlattenObservation``
        does to the matching environment.

        :param dataset_id_or_path: a Minari id such as ``D4RL/door/human-v2``, or a path to a dataset folder
        :param download: when the id is not in the local store, fetch it with Minari's own
            ``minari.download_dataset`` first (needs a network)
        :return: the dataset
        """
        from sb3_road.common.minari_io import read_minari_dataset

        arrays = read_minari_dataset(dataset_id_or_path, download_missing=download)
        source_observation_space = arrays.pop("source_observation_space")
        dataset = cls(**arrays)
        dataset.source_observation_space = source_observation_space  # to name missing Dict keys (build_model)
        return dataset

    @classmethod
    def load(cls, source: "str | os.PathLike | OfflineDataset", download: bool = False) -> "OfflineDataset":
        """
        Resolve a dataset given as an ``OfflineDataset``, an ``.npz`` path or a Minari id / folder.

        :param source: the dataset or where to read it
        :param download: download a Minari id that is not in the local store (see :meth:`from_minari`)
        :return: the dataset
        """
        if isinstance(source, OfflineDataset):
            return source
        if not isinstance(source, (str, os.PathLike)):
            raise ValueError(f"'dataset' must be a Minari id, a path or an OfflineDataset, not {type(source).__name__}.")
        text = os.fspath(source)
        if text.endswith(".npz"):
            return cls.from_npz(text)
        if not text.strip():
            raise ValueError("'dataset' is empty: give a Minari id, a Minari folder or an .npz file.")
        if os.path.isfile(text):  # neither a Minari id nor a folder
            raise ValueError(f"The dataset {text!r} is a file but not an .npz file: give an .npz file, a Minari id or folder.")
        return cls.from_minari(text, download=download)

    # ------------------------------------------------------------------ properties
    def __len__(self) -> int:
        return len(self.observations)

    def __repr__(self) -> str:
        return (
            f"OfflineDataset({len(self)} transitions, {self.num_episodes} episodes, obs {self.observations.shape[1:]}, "
            f"act {self.actions.shape[1:]}, source={self.source!r})"
        )

    @property
    def num_episodes(self) -> int:
        return len(self.episode_ends)

    @property
    def episode_starts(self) -> np.ndarray:
        return np.concatenate([[0], self.episode_ends[:-1]])

    @property
    def has_reference_scores(self) -> bool:
        return self.ref_min_score is not None and self.ref_max_score is not None and self.ref_max_score != self.ref_min_score

    def episode_returns(self) -> np.ndarray:
        """
        :return: the undiscounted return of each episode, as recorded
        """
        return np.add.reduceat(self.rewards.astype(np.float64), self.episode_starts)

    def normalized_score(self, returns: np.ndarray | float) -> np.ndarray | float:
        """
        D4RL's normalized score ``(R - ref_min) / (ref_max - ref_min)``.

        :param returns: undiscounted episode returns
        :return: normalized returns (1.0 is the expert's reference)
        """
        if not self.has_reference_scores:
            raise ValueError(
                f"The dataset {self.source or ''} has no reference scores (ref_min_score={self.ref_min_score}, "
                f"ref_max_score={self.ref_max_score}); give them to the constructor or use raw returns."
            )
        assert self.ref_min_score is not None and self.ref_max_score is not None
        return (np.asarray(returns, dtype=np.float64) - self.ref_min_score) / (self.ref_max_score - self.ref_min_score)

    # ------------------------------------------------------------------ checks
    def check_spaces(self, observation_space: spaces.Space, action_space: spaces.Space) -> None:
        """
        Check that the dataset fits an environment's (flattened) spaces and action bounds.

        :param observation_space: the environment's observation space (a flat ``Box``)
        :param action_space: the environment's action space (a ``Box``)
        """
        if not isinstance(observation_space, spaces.Box) or not isinstance(action_space, spaces.Box):
            raise ValueError(
                "Offline datasets need Box observation and action spaces, got "
                f"{type(observation_space).__name__} and {type(action_space).__name__}. "
                "Wrap Dict observations with gymnasium.wrappers.FlattenObservation."
            )
        obs_shape, act_shape = self.observations.shape[1:], self.actions.shape[1:]
        if obs_shape != observation_space.shape or act_shape != action_space.shape:
            raise ValueError(
                f"The dataset does not match the environment: dataset observations {obs_shape} and actions {act_shape}, "
                f"environment observations {observation_space.shape} and actions {action_space.shape}. "
                "Use the dataset made for this environment (and flatten Dict observations the same way)."
            )
        low, high = action_space.low, action_space.high
        tolerance = 1e-5 * np.maximum(1.0, np.abs(high - low))
        outside = (self.actions < low - tolerance) | (self.actions > high + tolerance)
        if outside.any():
            raise ValueError(
                f"{int(outside.any(axis=1).sum())} dataset actions lie outside the action bounds [{low.min()}, {high.max()}] "
                f"(min {self.actions.min():.4g}, max {self.actions.max():.4g}). Clip them with "
                "`dataset.clip_actions(env.action_space)` if that is what the data means."
            )

    def clip_actions(self, action_space: spaces.Box) -> "OfflineDataset":
        """
        Clip the actions to the bounds of ``action_space``, in place.

        :param action_space: the environment's action space
        :return: this dataset
        """
        np.clip(self.actions, action_space.low, action_space.high, out=self.actions)
        # a saved model reads the source again: it must clip again
        self.source_kwargs["clipped_to"] = (action_space.low.tolist(), action_space.high.tolist())
        return self

    # ------------------------------------------------------------------ pickling: a reference, not the arrays
    def __deepcopy__(self, memo: dict[int, Any]) -> "OfflineDataset":
        # the arrays are never modified after construction (except by clip_actions): copies share them
        return self

    def __reduce__(self):
        if self.source is not None:
            return (_reload_dataset, (self.source, self.source_kwargs))
        return (_missing_dataset, (repr(self),))


def _reload_dataset(source: str, source_kwargs: dict[str, Any]) -> OfflineDataset:
    dataset = OfflineDataset.load(source)
    if source_kwargs.get("clipped_to") is not None:
        low, high = source_kwargs["clipped_to"]
        np.clip(dataset.actions, low, high, out=dataset.actions)
    return dataset


class MissingDataset:
    """
    Stands in for an in-memory dataset that was not saved with a model (it had no file or Minari id).

    :param description: what the dataset was
    """

    def __init__(self, description: str):
        self.description = description

    def __repr__(self) -> str:
        return f"MissingDataset({self.description})"


def _missing_dataset(description: str) -> MissingDataset:
    return MissingDataset(description)
