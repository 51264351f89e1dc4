"""The mixed replay buffer: an offline dataset held once, SB3's online ring buffer, and batches that mix both."""

import contextlib
import os
import warnings
from collections.abc import Iterator
from typing import Any, NamedTuple

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.vec_env import VecNormalize

from sb3_road.common.datasets import MissingDataset, OfflineDataset
from sb3_road.common.returns import discounted_returns_to_go, episode_returns_to_go

BUFFER_MODES = ("mixed", "buffer")


class MixedReplayBufferSamples(NamedTuple):
    """
    SB3's ``ReplayBufferSamples`` with two more fields.

    ``mc_returns`` is each transition's Monte-Carlo return-to-go (``-inf`` for an online transition
    whose episode has not ended yet, so that no lower bound applies to it), and ``is_offline`` says
    which rows came from the offline dataset.
    """

    observations: th.Tensor
    actions: th.Tensor
    next_observations: th.Tensor
    dones: th.Tensor
    rewards: th.Tensor
    discounts: th.Tensor | None = None
    mc_returns: th.Tensor | None = None
    is_offline: th.Tensor | None = None


def _take_rows(source: np.ndarray, indices: np.ndarray, out: np.ndarray) -> None:
    """
    ``out[:] = source[indices]`` without a temporary. The indices come from ``sample()``, always in range: mode="clip"
    lets ``np.take`` write into ``out`` directly (its default mode="raise" goes through a buffer). Sources of another
    dtype than ``out`` (e.g. uint8 images) are converted by a plain assignment.
    """
    if source.dtype == out.dtype:
        np.take(source, indices, axis=0, out=out, mode="clip")
    else:
        out[...] = source[indices]


class MixedReplayBuffer(ReplayBuffer):
    """
    A replay buffer that serves batches mixing an offline dataset with online experience.

    In ``mode="mixed"``, each batch of size ``B`` holds exactly ``round(offline_fraction * B)``
    offline transitions and the rest online ones (all offline while the online part is empty).
    ``offline_fraction`` may be changed at any time, e.g. by a mixing strategy's callback.
    In ``mode="buffer"`` (the "Buffer" baseline), sampling is uniform over the union of the
    offline data and the online data, as if the online buffer had been filled with the dataset;
    the offline data is never evicted.

    The offline part is read once and held in memory as the dataset's own arrays (no copy); the online part is
    SB3's ring buffer. A batch is gathered from both straight into one array per field. On an accelerator, the
    offline arrays are also copied to the device once, and offline rows are drawn and gathered there.
    Observations and rewards are stored raw and normalised at sample time when a ``VecNormalize`` is given, as
    SB3 does. Offline actions are rescaled to [-1, 1] like the actions SB3 stores. Rewards of both parts are transformed
    identically at sample time: ``reward_scale * r + reward_bias``.

    Monte-Carlo returns-to-go (for Cal-QL) are computed for the offline data once, and for each
    online episode when it ends. Until then, its transitions carry ``mc_returns = -inf``.

    :param buffer_size: capacity of the online part
    :param observation_space: observation space (a flat Box)
    :param action_space: action space (a Box)
    :param device: PyTorch device
    :param n_envs: number of parallel environments
    :param optimize_memory_usage: not supported (must be False)
    :param handle_timeout_termination: treat time-limit truncations as non-terminal, as SB3 does
    :param dataset: the offline data: an :class:`OfflineDataset`, a Minari id, or a path (.npz or Minari folder)
    :param offline_fraction: share of each batch drawn from the offline data, in [0, 1]
    :param mode: ``"mixed"`` or ``"buffer"``
    :param gamma: discount of the Monte-Carlo returns
    :param reward_scale: multiplies every reward (offline and online)
    :param reward_bias: added to every scaled reward (offline and online)
    :param failure_reward: raw reward of a failed step of a sparse task, for the all-failure rule of the
        returns (see :func:`~sb3_road.common.returns.discounted_returns_to_go`); ``"auto"`` uses 0.0 when
        every dataset reward is 0 or 1 and disables the rule otherwise; None disables it
    :param timeout_bootstrap: bootstrap the return of a time-limited episode with its last reward
    """

    #: draw batches from a copy of the offline data on the accelerator (False: gather them on the host)
    gathers_on_accelerator = True

    def __init__(
        self,
        buffer_size: int,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        device: th.device | str = "auto",
        n_envs: int = 1,
        optimize_memory_usage: bool = False,
        handle_timeout_termination: bool = True,
        dataset: "OfflineDataset | str | os.PathLike | MissingDataset | None" = None,
        offline_fraction: float = 0.5,
        mode: str = "mixed",
        gamma: float = 0.99,
        reward_scale: float = 1.0,
        reward_bias: float = 0.0,
        failure_reward: float | str | None = "auto",
        timeout_bootstrap: bool = False,
    ):
        if optimize_memory_usage:
            raise ValueError("MixedReplayBuffer does not support optimize_memory_usage=True; leave it False.")
        if not isinstance(observation_space, spaces.Box) or not isinstance(action_space, spaces.Box):
            raise ValueError(
                "MixedReplayBuffer needs Box observation and action spaces, got "
                f"{type(observation_space).__name__} and {type(action_space).__name__}. "
                "Wrap Dict observations with gymnasium.wrappers.FlattenObservation."
            )
        if mode not in BUFFER_MODES:
            raise ValueError(f"Unknown MixedReplayBuffer mode '{mode}': use one of {BUFFER_MODES}.")
        if dataset is None:
            raise ValueError(
                "MixedReplayBuffer needs an offline dataset: replay_buffer_kwargs=dict(dataset=<Minari id | path | "
                "OfflineDataset>)."
            )
        if not 0.0 < gamma <= 1.0:
            raise ValueError(f"gamma must be in (0, 1], got {gamma}.")
        super().__init__(
            buffer_size,
            observation_space,
            action_space,
            device=device,
            n_envs=n_envs,
            optimize_memory_usage=False,
            handle_timeout_termination=handle_timeout_termination,
        )
        self.mode = mode
        self.offline_fraction = offline_fraction
        self.gamma = float(gamma)
        self.reward_scale = float(reward_scale)
        self.reward_bias = float(reward_bias)
        self.timeout_bootstrap = bool(timeout_bootstrap)
        self._failure_reward_setting = failure_reward
        self._offline_only = False
        # online returns-to-go, filled when an episode ends
        self.mc_returns = np.full((self.buffer_size, self.n_envs), -np.inf, dtype=np.float32)
        self._episode_lengths = np.zeros(self.n_envs, dtype=np.int64)
        self._set_dataset(dataset)

    # ------------------------------------------------------------------ offline part
    def _set_dataset(self, dataset: "OfflineDataset | str | os.PathLike | MissingDataset") -> None:
        if isinstance(dataset, MissingDataset):
            warnings.warn(
                f"The offline dataset of this model was not saved with it ({dataset.description}): the buffer has no "
                "offline data. Pass it again with load(..., custom_objects={'replay_buffer_kwargs': {...}}) or "
                "model.replay_buffer.set_dataset(dataset) before training with offline data."
            )
            self.dataset: OfflineDataset | MissingDataset = dataset
            self.failure_reward = None
            self._offline = {}
            self._offline_on_device: dict[str, th.Tensor] | None = None
            self._offline_device = None
            return
        self.set_dataset(OfflineDataset.load(dataset))

    def set_dataset(self, dataset: OfflineDataset) -> None:
        """
        Use ``dataset`` as the offline part (checked against the buffer's spaces).

        :param dataset: the offline data
        """
        assert isinstance(self.observation_space, spaces.Box) and isinstance(self.action_space, spaces.Box)
        dataset.check_spaces(self.observation_space, self.action_space)
        self.dataset = dataset
        setting = self._failure_reward_setting
        if setting == "auto":
            setting = 0.0 if np.isin(dataset.rewards, (0.0, 1.0)).all() else None
        self.failure_reward = None if setting is None else float(setting) * self.reward_scale + self.reward_bias
        scaled_rewards = dataset.rewards * self.reward_scale + self.reward_bias
        mc_returns = episode_returns_to_go(
            scaled_rewards, dataset.episode_ends, dataset.terminals, self.gamma, self.failure_reward, self.timeout_bootstrap
        )
        low, high = self.action_space.low, self.action_space.high
        actions = dataset.actions
        if not (np.all(low == -1.0) and np.all(high == 1.0)):
            actions = (2.0 * (actions - low) / (high - low) - 1.0).astype(np.float32)
        tensors = {
            "observations": dataset.observations,
            "actions": actions,
            "next_observations": dataset.next_observations,
            "dones": dataset.terminals.astype(np.float32)[:, None],
            "rewards": dataset.rewards[:, None],
            "mc_returns": mc_returns[:, None],
        }
        # the dataset's own arrays (no copy, except rescaled actions): the offline data is held once on the host
        self._offline: dict[str, np.ndarray] = {key: np.ascontiguousarray(value) for key, value in tensors.items()}
        # and once more on an accelerator, where batches are then drawn (see _gather_on_device): made at the first
        # batch, on the device the buffer has then (SB3's load_replay_buffer sets it after unpickling)
        self._offline_on_device = None
        self._offline_device: th.device | None = None

    def _place_offline_copy(self) -> None:
        """Keep the offline copy on the buffer's accelerator (made once; made again if the buffer moved), none on a CPU."""
        if self._offline_device == self.device:
            return
        if self.device.type != "cpu" and self._offline and self.gathers_on_accelerator:
            self._offline_on_device, self._offline_device = self._offline_tensors(self.device), self.device
        elif self._offline_device is not None:  # moved to the CPU: the accelerator's copy goes
            self._offline_on_device, self._offline_device = None, None

    def _offline_tensors(self, device: th.device) -> dict[str, th.Tensor]:
        """The offline arrays as tensors on ``device``."""
        return {key: th.as_tensor(value, device=device) for key, value in self._offline.items()}

    @property
    def offline_size(self) -> int:
        """Number of offline transitions."""
        return len(self._offline["observations"]) if self._offline else 0

    @property
    def offline_fraction(self) -> float:
        """Share of each batch drawn from the offline data (mode "mixed")."""
        return self._offline_fraction

    @offline_fraction.setter
    def offline_fraction(self, value: float) -> None:
        value = float(value)
        if not 0.0 <= value <= 1.0:
            raise ValueError(f"offline_fraction must be in [0, 1], got {value}.")
        self._offline_fraction = value

    @contextlib.contextmanager
    def offline_only(self) -> Iterator[None]:
        """Within this context, every batch is drawn from the offline data alone (offline pre-training)."""
        previous, self._offline_only = self._offline_only, True
        try:
            yield
        finally:
            self._offline_only = previous

    # ------------------------------------------------------------------ online part
    def add(
        self,
        obs: np.ndarray,
        next_obs: np.ndarray,
        action: np.ndarray,
        reward: np.ndarray,
        done: np.ndarray,
        infos: list[dict[str, Any]],
    ) -> None:
        pos = self.pos
        self.mc_returns[pos] = -np.inf
        super().add(obs, next_obs, action, reward, done, infos)
        self._episode_lengths += 1
        done = np.asarray(done, dtype=bool).reshape(-1)
        for env_idx in np.flatnonzero(done):
            self._close_episode(int(env_idx), pos)

    def _close_episode(self, env_idx: int, last_pos: int) -> None:
        length = int(min(self._episode_lengths[env_idx], self.buffer_size))
        indices = (last_pos - length + 1 + np.arange(length)) % self.buffer_size
        rewards = self.rewards[indices, env_idx] * self.reward_scale + self.reward_bias
        terminated = not bool(self.timeouts[last_pos, env_idx])
        self.mc_returns[indices, env_idx] = discounted_returns_to_go(
            rewards, terminated, self.gamma, self.failure_reward, self.timeout_bootstrap
        )
        self._episode_lengths[env_idx] = 0

    def abandon_episodes(self) -> None:
        """
        Forget the episodes in progress, when the environments are reset without a done (a new ``learn()``):
        their transitions keep ``mc_returns = -inf`` instead of taking the next episode's returns.
        """
        self._episode_lengths.fill(0)

    def reset(self) -> None:
        super().reset()
        if hasattr(self, "mc_returns"):
            self.mc_returns.fill(-np.inf)
            self._episode_lengths.fill(0)

    # ------------------------------------------------------------------ sampling
    def _batch_split(self, batch_size: int) -> tuple[int, np.ndarray | None, np.ndarray | None]:
        """How many offline rows, and the online (row, env) indices, of the next batch."""
        online_size = self.buffer_size if self.full else self.pos
        if self._offline_only or online_size == 0:
            return batch_size, None, None
        if self.mode == "buffer":
            # uniform over every stored transition: each online row holds n_envs of them
            draws = np.random.randint(0, self.offline_size + online_size * self.n_envs, size=batch_size)
            online = draws[draws >= self.offline_size] - self.offline_size
            return batch_size - len(online), online // self.n_envs, online % self.n_envs
        n_offline = round(self._offline_fraction * batch_size)
        n_online = batch_size - n_offline
        return n_offline, np.random.randint(0, online_size, size=n_online), np.random.randint(0, self.n_envs, size=n_online)

    def sample(self, batch_size: int, env: VecNormalize | None = None) -> MixedReplayBufferSamples:  # type: ignore[override]
        """
        Sample a mixed batch.

        :param batch_size: number of transitions
        :param env: a ``VecNormalize`` to normalise observations and rewards with, or None
        :return: the batch, offline rows first
        """
        n_offline, online_rows, online_envs = self._batch_split(batch_size)
        if not self._offline:
            raise ValueError(
                "The buffer has no offline data (its dataset was not saved with the model), and it draws every batch, "
                "online rows too, against the dataset's fields: call model.replay_buffer.set_dataset(dataset) first."
            )
        flat = None if online_rows is None else online_rows * self.n_envs + online_envs
        self._place_offline_copy()
        # each field is gathered straight into one array: offline rows [:n_offline], online rows after them
        if self._offline_on_device is not None and env is None:
            fields = self._gather_on_device(batch_size, n_offline, flat)
        else:
            offline_inds = np.random.randint(0, self.offline_size, size=n_offline) if n_offline > 0 else None
            fields = self._gather_on_host(offline_inds, flat, batch_size, n_offline, env)
        return self._samples(fields)

    def _gather_on_host(
        self,
        offline_inds: np.ndarray | None,
        online_flat: np.ndarray | None,
        batch_size: int,
        n_offline: int,
        env: VecNormalize | None,
    ) -> dict[str, th.Tensor]:
        """
        Gather a batch on the host: the offline rows ``offline_inds`` first, then the online rows ``online_flat``.

        :return: the batch's fields as tensors, rewards scaled and biased, with the ``is_offline`` column
        """
        arrays = {name: self._gather(name, offline_inds, online_flat, batch_size) for name in self._offline}
        if env is not None:
            for name in ("observations", "next_observations"):
                arrays[name] = self._normalize_obs(arrays[name], env).astype(np.float32, copy=False)
            arrays["rewards"] = self._normalize_reward(arrays["rewards"], env).astype(np.float32, copy=False)
        # on the host, numpy's small operations cost less than torch's
        arrays["rewards"] = arrays["rewards"] * np.float32(self.reward_scale) + np.float32(self.reward_bias)
        is_offline = np.zeros((batch_size, 1), dtype=bool)
        is_offline[:n_offline] = True
        arrays["is_offline"] = is_offline
        return {name: self._tensor(array) for name, array in arrays.items()}

    @staticmethod
    def _samples(fields: dict[str, th.Tensor]) -> MixedReplayBufferSamples:
        return MixedReplayBufferSamples(
            fields["observations"],
            fields["actions"],
            fields["next_observations"],
            fields["dones"],
            fields["rewards"],
            None,
            fields["mc_returns"],
            fields["is_offline"],
        )

    def _online_rows(self, name: str, online_flat: np.ndarray, out: np.ndarray) -> None:
        """The online rows of one field into ``out``; ``dones`` ends the bootstrap on terminations only, not time limits
        (as SB3's ``handle_timeout_termination``)."""
        # SB3's (buffer_size, n_envs, ...) arrays as rows shaped like the offline field's
        _take_rows(getattr(self, name).reshape(-1, *self._offline[name].shape[1:]), online_flat, out)
        if name == "dones":
            out *= 1.0 - self.timeouts.reshape(-1, 1)[online_flat]

    def _gather(self, name: str, offline_inds: np.ndarray | None, online_flat: np.ndarray | None, size: int) -> np.ndarray:
        """One field of a batch on the host: the offline rows, then the online rows, in one float32 array."""
        offline = self._offline[name]
        out = np.empty((size, *offline.shape[1:]), dtype=np.float32)
        n_offline = 0
        if offline_inds is not None:
            n_offline = len(offline_inds)
            _take_rows(offline, offline_inds, out[:n_offline])
        if online_flat is not None and n_offline < size:
            self._online_rows(name, online_flat, out[n_offline:])
        return out

    def _gather_on_device(self, size: int, n_offline: int, online_flat: np.ndarray | None) -> dict[str, th.Tensor]:
        """
        Every field of a batch on an accelerator: the offline rows are drawn and gathered where the dataset's copy
        lives (no host-device copy while pre-training), the online rows (at most ``size - n_offline``) are gathered on
        the host and copied.
        """
        assert self._offline_on_device is not None
        offline_inds = th.randint(0, self.offline_size, (n_offline,), device=self.device) if n_offline > 0 else None
        fields = {}
        for name, offline in self._offline_on_device.items():
            out = th.empty((size, *offline.shape[1:]), dtype=th.float32, device=self.device)
            if offline_inds is not None:
                th.index_select(offline, 0, offline_inds, out=out[:n_offline])
            if online_flat is not None and n_offline < size:
                rows = np.empty((size - n_offline, *offline.shape[1:]), dtype=np.float32)
                self._online_rows(name, online_flat, rows)
                out[n_offline:].copy_(th.from_numpy(rows))
            fields[name] = out
        fields["rewards"] = fields["rewards"] * self.reward_scale + self.reward_bias
        fields["is_offline"] = th.zeros((size, 1), dtype=th.bool, device=self.device)
        fields["is_offline"][:n_offline] = True
        return fields

    def _tensor(self, array: np.ndarray) -> th.Tensor:
        # the batch arrays are fresh: share them with torch instead of copying (SB3's to_torch copies)
        tensor = th.from_numpy(array)
        return tensor if self.device.type == "cpu" else tensor.to(self.device)

    # ------------------------------------------------------------------ pickling (save_replay_buffer)
    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        # the dataset pickles as a reference to its source; the tensors are rebuilt from it
        state.pop("_offline", None)
        state.pop("_offline_on_device", None)
        state.pop("_offline_device", None)
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._set_dataset(self.dataset)
