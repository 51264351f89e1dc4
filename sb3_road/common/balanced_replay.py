"""
Balanced Replay (Lee et al. 2022): one prioritized buffer over offline and online data, and the density-ratio network
whose estimates of ``w(s, a) = d_on(s, a) / d_off(s, a)`` become the priorities.

The two are kept apart, as the mixed buffer and the mixing strategies are: :class:`BalancedReplayBuffer` knows how to
sample in proportion to priorities (a sum-tree), :class:`DensityRatioEstimator` knows how to score a transition, and
:class:`~sb3_road.common.callbacks.BalancedReplayCallback` wires them (it trains the estimator and writes the
priorities of the batches the algorithm sampled).
"""

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.vec_env import VecNormalize
from torch import nn

from sb3_road.common.buffers import MixedReplayBuffer, MixedReplayBufferSamples
from sb3_road.mixing import DENSITY_RATIO_OUTPUTS

__all__ = ["BalancedReplayBuffer", "DensityRatioEstimator", "SumTree"]


class SumTree:
    """
    A binary tree whose leaves hold priorities and whose inner nodes hold the sums of their children, in one flat
    numpy array (node ``i`` has the children ``2i`` and ``2i + 1``, the root is node 1). Updates and draws are
    vectorized over a whole batch: one numpy operation per tree level, no Python loop per sample.

    :param n_leaves: number of priorities
    """

    def __init__(self, n_leaves: int) -> None:
        if n_leaves < 1:
            raise ValueError(f"A SumTree needs at least one leaf, got {n_leaves}.")
        self.n_leaves = int(n_leaves)
        self.depth = max(1, int(np.ceil(np.log2(self.n_leaves))))
        self.first_leaf = 1 << self.depth
        # float64: the sums of a million priorities keep their small leaves
        self.nodes = np.zeros(2 * self.first_leaf, dtype=np.float64)

    @property
    def total(self) -> float:
        """Sum of all priorities."""
        return float(self.nodes[1])

    @property
    def priorities(self) -> np.ndarray:
        """The leaves (a view)."""
        return self.nodes[self.first_leaf : self.first_leaf + self.n_leaves]

    def update(self, indices: np.ndarray, priorities: np.ndarray | float) -> None:
        """
        Set the priorities of some leaves and recompute their ancestors' sums.

        :param indices: leaf indices in ``[0, n_leaves)`` (repeats allowed: the last value wins)
        :param priorities: non-negative finite values, one per index, or one for all
        """
        indices = np.asarray(indices, dtype=np.int64).reshape(-1)
        values = np.broadcast_to(np.asarray(priorities, dtype=np.float64), indices.shape)
        if not np.all(np.isfinite(values)) or np.any(values < 0):
            raise ValueError("Priorities must be finite and non-negative.")
        if indices.size == 0:
            return
        nodes = indices + self.first_leaf
        self.nodes[nodes] = values
        if nodes.size == 1:  # one new online transition per env step: plain indexing beats array operations
            node, tree = int(nodes[0]), self.nodes
            for _ in range(self.depth):
                node >>= 1
                tree[node] = tree[2 * node] + tree[2 * node + 1]
            return
        for _ in range(self.depth):
            nodes = np.unique(nodes >> 1)
            self.nodes[nodes] = self.nodes[2 * nodes] + self.nodes[2 * nodes + 1]

    def set_all(self, priorities: np.ndarray) -> None:
        """
        Replace every leaf and rebuild the tree bottom-up.

        :param priorities: ``n_leaves`` non-negative values
        """
        priorities = np.asarray(priorities, dtype=np.float64)
        if priorities.shape != (self.n_leaves,):
            raise ValueError(f"Expected {self.n_leaves} priorities, got shape {priorities.shape}.")
        self.nodes[:] = 0.0
        self.nodes[self.first_leaf : self.first_leaf + self.n_leaves] = priorities
        for level in range(self.depth - 1, -1, -1):
            start, stop = 1 << level, 2 << level
            self.nodes[start:stop] = self.nodes[2 * start : 2 * stop : 2] + self.nodes[2 * start + 1 : 2 * stop : 2]

    def sample(self, n: int, rng: np.random.Generator | None = None) -> np.ndarray:
        """
        Draw leaves independently with probability proportional to their priorities.

        :param n: number of draws
        :param rng: random generator (default: numpy's global one, which SB3's ``set_random_seed`` seeds)
        :return: leaf indices, shape (n,)
        """
        total = self.total
        if not total > 0.0:
            raise ValueError("Cannot sample from a SumTree whose priorities are all zero.")
        uniform = np.random.random(n) if rng is None else rng.random(n)
        values = uniform * total
        nodes = np.ones(n, dtype=np.int64)
        for _ in range(self.depth):
            left = 2 * nodes
            left_sums = self.nodes[left]
            go_right = values >= left_sums
            values = np.where(go_right, values - left_sums, values)
            nodes = left + go_right
        leaves = nodes - self.first_leaf
        # rounding can, very rarely, step past the last positive leaf into a zero one: draw those again
        stray = (leaves >= self.n_leaves) | (self.nodes[np.minimum(nodes, len(self.nodes) - 1)] <= 0.0)
        if np.any(stray):
            leaves[stray] = self.sample(int(stray.sum()), rng)
        return leaves


class BalancedReplayBuffer(MixedReplayBuffer):
    """
    Balanced Replay's buffer: one prioritized buffer over the offline data and the online data, sampled through a
    :class:`SumTree` in proportion to each transition's priority.

    Paper: "Offline-to-Online Reinforcement Learning via Balanced Replay and Pessimistic Q-Ensemble", Lee et al. 2022,
    https://arxiv.org/abs/2107.00591. Reference implementation: shlee94/Off2OnRL. The ROAD paper compares with it in
    Appendix F.

    The tree has one leaf per offline transition (priority 1 at the start) and one per online slot of SB3's ring
    buffer (``buffer_size * n_envs``, priority 0 until filled). Until the density ratio scores it, an online
    transition has the priority ``M * f / ((1 - f) * N)``, with ``M`` the number of offline transitions, ``N`` the
    number of online transitions stored and ``f = init_online_fraction``; all the unscored transitions share this
    value for the current ``N`` (kept outside the tree, so a new ``N`` costs nothing per transition). So while none
    is scored the online part holds exactly the share ``f`` of the total, however many transitions come before the
    first gradient step (one, or a whole episode). Once drawn, a transition's priority is rewritten from the density
    ratio (:meth:`update_priorities`, called by
    :class:`~sb3_road.common.callbacks.BalancedReplayCallback`).

    Everything else (offline data held once, rewards and returns, ``VecNormalize``, ``offline_only()`` for
    pre-training, pickling the dataset as a reference) is :class:`MixedReplayBuffer`'s. ``offline_fraction`` is
    not used outside ``offline_only()``: the priorities decide the share. The leaf indices of each batch sampled
    since the last :meth:`pop_sampled` are kept, with the batch's offline share, for the callback, and
    :attr:`before_sample`, when set, is called before each draw by priority: the callback rescores the last batch
    there, so that every gradient step draws with the priorities of the step before, whatever ``train_freq`` is.

    :param buffer_size: capacity of the online part
    :param observation_space: observation space (a flat Box)
    :param action_space: action space (a Box)
    :param device: PyTorch device
    :param n_envs: number of parallel environments
    :param optimize_memory_usage: not supported (must be False)
    :param handle_timeout_termination: treat time-limit truncations as non-terminal, as SB3 does
    :param dataset: the offline data: an :class:`OfflineDataset`, a Minari id, or a path (.npz or Minari folder)
    :param init_online_fraction: ``f``, the online share that new online transitions start at, in (0, 1)
    :param kwargs: the other arguments of :class:`MixedReplayBuffer` (``gamma``, ``reward_scale``, ...);
        ``mode`` and ``offline_fraction`` do not apply
    """

    #: the sampling state that a checkpoint keeps besides the online rows (sb3_road.common.checkpoints)
    checkpoint_attributes = ("tree", "_unscored", "_n_unscored", "_sampled", "last_offline_fraction")

    #: the priority tree lives on the host, and so are the batches gathered: no copy of the dataset on the device
    gathers_on_accelerator = False

    def __init__(
        self,
        buffer_size: int,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        device: th.device | str = "auto",
        n_envs: int = 1,
        optimize_memory_usage: bool = False,
        handle_timeout_termination: bool = True,
        dataset: Any = None,
        init_online_fraction: float = 0.5,
        **kwargs: Any,
    ):
        init_online_fraction = float(init_online_fraction)
        if not 0.0 < init_online_fraction < 1.0:
            raise ValueError(f"init_online_fraction must be in (0, 1), got {init_online_fraction}.")
        mode = kwargs.pop("mode", "mixed")
        if mode not in ("mixed", "balanced-replay"):
            raise ValueError(f"BalancedReplayBuffer samples by priority and has no mode {mode!r}; leave `mode` out.")
        self.init_online_fraction = init_online_fraction
        super().__init__(
            buffer_size,
            observation_space,
            action_space,
            device=device,
            n_envs=n_envs,
            optimize_memory_usage=optimize_memory_usage,
            handle_timeout_termination=handle_timeout_termination,
            dataset=dataset,
            mode="mixed",
            **kwargs,
        )
        self.mode = "balanced-replay"
        self._sampled: list[tuple[np.ndarray, float]] = []
        #: the offline share of the last batch drawn by priority
        self.last_offline_fraction: float | None = None
        #: called before each draw by priority (BalancedReplayCallback rescores the batches drawn before); not pickled
        self.before_sample: Callable[[], None] | None = None

    # ------------------------------------------------------------------ the tree
    def set_dataset(self, dataset: Any) -> None:
        super().set_dataset(dataset)
        # batches are gathered on the host (the tree lives there): no second copy of the dataset on the device
        self._offline_on_device = None
        self._reset_tree()
        self._sampled = []  # their leaf indices were those of the old offline part

    def _set_dataset(self, dataset: Any) -> None:
        super()._set_dataset(dataset)
        if not self._offline:  # a missing dataset: an empty offline part
            self._reset_tree()

    def _reset_tree(self, keep_online: bool = True) -> None:
        """Offline leaves at priority 1; the online leaves keep their priorities (0 in a new buffer)."""
        online_leaves = self.buffer_size * self.n_envs
        old = getattr(self, "tree", None)
        priorities = np.zeros(self.offline_size + online_leaves)
        priorities[: self.offline_size] = 1.0
        if keep_online and old is not None:
            priorities[self.offline_size :] = old.priorities[-online_leaves:]
        self.tree = SumTree(len(priorities))
        self.tree.set_all(priorities)
        if not keep_online or not hasattr(self, "_unscored"):
            #: online slots whose priority the density ratio has not written yet (their leaves hold 0)
            self._unscored = np.zeros(online_leaves, dtype=bool)
            self._n_unscored = 0

    def reset(self) -> None:
        super().reset()
        if hasattr(self, "tree"):
            self._reset_tree(keep_online=False)

    @property
    def online_size(self) -> int:
        """Number of online transitions stored."""
        return (self.buffer_size if self.full else self.pos) * self.n_envs

    def new_online_priority(self) -> float:
        """:return: the priority of an online transition not scored yet, ``M * f / ((1 - f) * N)``"""
        f = self.init_online_fraction
        return max(self.offline_size, 1) * f / ((1.0 - f) * max(self.online_size, 1))

    def add(self, obs, next_obs, action, reward, done, infos) -> None:  # type: ignore[no-untyped-def]
        pos = self.pos
        super().add(obs, next_obs, action, reward, done, infos)
        slots = pos * self.n_envs + np.arange(self.n_envs)
        self._n_unscored += int(np.count_nonzero(~self._unscored[slots]))
        self._unscored[slots] = True
        # the unscored transitions share one priority, new_online_priority(): they live outside the tree (leaf 0),
        # so that a new N costs nothing per transition
        self.tree.update(self.offline_size + slots, 0.0)

    def update_priorities(self, leaf_indices: np.ndarray, priorities: np.ndarray) -> None:
        """
        :param leaf_indices: leaves of sampled transitions (as :meth:`pop_sampled` gives them)
        :param priorities: their new priorities (non-negative)
        """
        self.tree.update(leaf_indices, priorities)
        leaf_indices = np.asarray(leaf_indices)
        slots = np.unique(leaf_indices[leaf_indices >= self.offline_size] - self.offline_size)
        self._n_unscored -= int(np.count_nonzero(self._unscored[slots]))
        self._unscored[slots] = False

    def priorities(self) -> np.ndarray:
        """:return: every leaf's priority (a copy), the unscored online transitions' shared one included"""
        priorities = self.tree.priorities.copy()
        priorities[self.offline_size :][self._unscored] = self.new_online_priority()
        return priorities

    def _unscored_mass(self) -> float:
        return self._n_unscored * self.new_online_priority() if self._n_unscored else 0.0

    def online_share_of_priorities(self) -> float:
        """:return: the probability that one draw is an online transition"""
        unscored = self._unscored_mass()
        total = self.tree.total + unscored
        online = float(self.tree.priorities[self.offline_size :].sum()) + unscored
        return online / total if total > 0 else 0.0

    def _draw_leaves(self, n: int) -> np.ndarray:
        """``n`` leaves, each with probability priority / total (the unscored ones at their shared priority)."""
        scored, unscored = self.tree.total, self._unscored_mass()
        n_unscored = int(np.count_nonzero(np.random.random(n) * (scored + unscored) >= scored)) if unscored else 0
        leaves = self.tree.sample(n - n_unscored) if n_unscored < n else np.empty(0, dtype=np.int64)
        if n_unscored:
            slots = np.flatnonzero(self._unscored)
            leaves = np.concatenate([leaves, self.offline_size + slots[np.random.randint(0, len(slots), n_unscored)]])
        return np.sort(leaves)

    def pop_sampled(self) -> list[tuple[np.ndarray, float]]:
        """:return: ``(leaf indices, offline share)`` of each batch drawn by priority since the last call; forgets them"""
        sampled, self._sampled = self._sampled, []
        return sampled

    # ------------------------------------------------------------------ sampling
    def sample(self, batch_size: int, env: VecNormalize | None = None) -> MixedReplayBufferSamples:  # type: ignore[override]
        """
        Draw a batch in proportion to the priorities (uniformly from the offline data inside ``offline_only()`` or
        while the online part is empty).

        :param batch_size: number of transitions
        :param env: a ``VecNormalize`` to normalise observations and rewards with, or None
        :return: the batch, offline rows first
        """
        if self._offline_only or self.online_size == 0:
            return super().sample(batch_size, env)
        if self.before_sample is not None:
            self.before_sample()
        leaves = self._draw_leaves(batch_size)  # sorted: offline rows come first, as in MixedReplayBuffer's batches
        n_offline = int(np.searchsorted(leaves, self.offline_size))
        if n_offline > 0 and not self._offline:
            raise ValueError("The buffer has no offline data: call model.replay_buffer.set_dataset(dataset).")
        self.last_offline_fraction = n_offline / batch_size
        self._sampled.append((leaves, self.last_offline_fraction))
        offline_inds = leaves[:n_offline] if n_offline > 0 else None
        online_flat = leaves[n_offline:] - self.offline_size if n_offline < batch_size else None
        return self._samples(self._gather_on_host(offline_inds, online_flat, batch_size, n_offline, env))

    def state_actions(self, leaf_indices: np.ndarray, env: VecNormalize | None = None) -> tuple[th.Tensor, th.Tensor]:
        """
        The (observation, action) pairs of some leaves, the density-ratio network's input.

        :param leaf_indices: leaves, offline ones first (as :meth:`sample` and :meth:`uniform_leaves` give them)
        :param env: a ``VecNormalize`` to normalise the observations with, or None
        :return: observations (B, obs_dim) and actions (B, act_dim) as float32 tensors on the buffer's device
        """
        leaf_indices = np.asarray(leaf_indices)
        n_offline = int(np.searchsorted(leaf_indices, self.offline_size))
        offline_inds = leaf_indices[:n_offline] if n_offline > 0 else None
        online_flat = leaf_indices[n_offline:] - self.offline_size if n_offline < len(leaf_indices) else None
        observations = self._gather("observations", offline_inds, online_flat, len(leaf_indices))
        if env is not None:
            observations = self._normalize_obs(observations, env).astype(np.float32, copy=False)
        actions = self._gather("actions", offline_inds, online_flat, len(leaf_indices))
        return self._tensor(observations), self._tensor(actions)

    def uniform_leaves(self, n: int, part: str) -> np.ndarray:
        """
        :param n: number of draws
        :param part: ``"offline"`` or ``"online"``
        :return: sorted leaves drawn uniformly from that part (the density-ratio network's training samples)
        """
        if part == "offline":
            return np.sort(np.random.randint(0, self.offline_size, size=n))
        if part == "online":
            return np.sort(self.offline_size + np.random.randint(0, self.online_size, size=n))
        raise ValueError(f"part must be 'offline' or 'online', got {part!r}.")

    # ------------------------------------------------------------------ pickling (save_replay_buffer)
    def __getstate__(self) -> dict[str, Any]:
        state = super().__getstate__()
        state["_priorities"] = self.tree.priorities.copy()
        state.pop("tree", None)
        state["_sampled"] = []
        state["before_sample"] = None
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        priorities = state.pop("_priorities")
        super().__setstate__(state)  # rebuilds the offline part (and a tree) from the dataset's source
        if len(priorities) == self.tree.n_leaves:
            self.tree.set_all(priorities)
        else:  # the offline part could not be restored: the online priorities after an empty offline part
            restored = self.tree.priorities.copy()
            restored[self.offline_size :] = priorities[-self.buffer_size * self.n_envs :]
            self.tree.set_all(restored)


class DensityRatioEstimator(nn.Module):
    """
    Balanced Replay's density-ratio network ``w(s, a) ~ d_on(s, a) / d_off(s, a)`` (Lee et al. 2022, section 4.1,
    likelihood-free estimation from samples of both buffers), with its optimizer.

    An MLP (``net_arch``, ReLU) whose output goes through a ReLU, so ``w >= 0`` (as ``w_activation`` in
    shlee94/Off2OnRL), or through a softplus (``output="softplus"``): a ReLU output can die (``w = 0`` on every
    input, gradient 0, no recovery), a softplus cannot. The loss is the variational form of the Jensen-Shannon
    divergence of the reference code:

        ``mean_off[-log(2 / (w + 1))] - mean_on[log(2 w / (w + 1))]``

    whose minimiser is the density ratio. A transition's priority is ``w^(1/T) / mean(w_off^(1/T))``, normalised by
    the offline training samples of the same step, clipped to ``[1e-3, 1e3]``.

    :param input_dim: observation size plus action size
    :param net_arch: hidden layer sizes (paper: 256, 256)
    :param learning_rate: Adam's learning rate (paper: 3e-4)
    :param temperature: ``T`` of the priorities (paper: 5)
    :param output: the output function, ``relu`` (the reference's) or ``softplus``
    :param device: PyTorch device
    """

    EPS = 1e-10
    PRIORITY_RANGE = (1e-3, 1e3)

    def __init__(
        self,
        input_dim: int,
        net_arch: Sequence[int] = (256, 256),
        learning_rate: float = 3e-4,
        temperature: float = 5.0,
        output: str = "relu",
        device: th.device | str = "cpu",
    ) -> None:
        super().__init__()
        if output not in DENSITY_RATIO_OUTPUTS:
            raise ValueError(f"output must be one of {', '.join(DENSITY_RATIO_OUTPUTS)}, got {output!r}.")
        outputs = {"relu": nn.ReLU, "softplus": nn.Softplus}
        if temperature <= 0:
            raise ValueError(f"temperature must be positive, got {temperature}.")
        if learning_rate <= 0:
            raise ValueError(f"learning_rate must be positive, got {learning_rate}.")
        layers: list[nn.Module] = []
        size = int(input_dim)
        for width in net_arch:
            layers += [nn.Linear(size, int(width)), nn.ReLU()]
            size = int(width)
        layers += [nn.Linear(size, 1), outputs[output]()]
        self.net = nn.Sequential(*layers).to(device)
        self.temperature = float(temperature)
        self.learning_rate = float(learning_rate)
        self.optimizer = th.optim.Adam(self.net.parameters(), lr=self.learning_rate)

    def forward(self, observations: th.Tensor, actions: th.Tensor) -> th.Tensor:
        """
        :param observations: (B, obs_dim)
        :param actions: (B, act_dim)
        :return: ``w(s, a)``, shape (B,)
        """
        return self.net(th.cat([observations, actions], dim=1)).squeeze(1)

    def loss(self, w_offline: th.Tensor, w_online: th.Tensor) -> th.Tensor:
        """
        :param w_offline: ``w`` of offline samples
        :param w_online: ``w`` of online samples
        :return: the JS-style loss to minimise
        """
        offline_term = -th.log(2.0 / (w_offline + 1.0) + self.EPS)
        online_term = th.log(2.0 * w_online / (w_online + 1.0) + self.EPS)
        return offline_term.mean() - online_term.mean()

    def update(
        self,
        offline: tuple[th.Tensor, th.Tensor],
        online: tuple[th.Tensor, th.Tensor],
        batch: tuple[th.Tensor, th.Tensor] | None = None,
    ) -> tuple[np.ndarray | None, dict[str, float]]:
        """
        Score a sampled batch, then take one gradient step on uniform offline and online samples. Both use the
        network as it is before the step, as in the reference code.

        :param offline: offline observations and actions (uniform samples)
        :param online: online observations and actions (uniform samples)
        :param batch: observations and actions of the batch the algorithm drew, or None
        :return: the batch's new priorities ``w^(1/T) / mean(w_off^(1/T))`` clipped to ``[1e-3, 1e3]`` (None without a
            batch), and the step's ``loss``, ``w_offline``, ``w_online`` (means before the step)
        """
        w_offline = self(*offline)
        w_online = self(*online)
        priorities = None
        if batch is not None:
            with th.no_grad():
                offline_norm = w_offline.detach().pow(1.0 / self.temperature).mean()
                priorities = self.priorities(*batch, offline_norm)
        loss = self.loss(w_offline, w_online)
        self.optimizer.zero_grad()
        loss.backward()
        self.optimizer.step()
        values = th.stack([loss.detach(), w_offline.detach().mean(), w_online.detach().mean()]).tolist()
        return priorities, dict(zip(("loss", "w_offline", "w_online"), values, strict=True))

    @th.no_grad()
    def priorities(self, observations: th.Tensor, actions: th.Tensor, offline_norm: float | th.Tensor) -> np.ndarray:
        """
        :param observations: the sampled batch's observations
        :param actions: its actions
        :param offline_norm: ``mean(w_off^(1/T))`` over offline samples
        :return: ``w^(1/T) / offline_norm`` clipped to ``[1e-3, 1e3]``, as a float64 numpy array
        """
        w = self(observations, actions).pow(1.0 / self.temperature)
        priorities = (w / (offline_norm + self.EPS)).clamp(*self.PRIORITY_RANGE)
        return priorities.double().cpu().numpy()

    def state_dict_with_optimizer(self) -> dict[str, Any]:
        """:return: the network's and the optimizer's state"""
        return {"net": self.net.state_dict(), "optimizer": self.optimizer.state_dict()}

    def load_state_dict_with_optimizer(self, state: dict[str, Any]) -> None:
        """:param state: what :meth:`state_dict_with_optimizer` returned"""
        self.net.load_state_dict(state["net"])
        self.optimizer.load_state_dict(state["optimizer"])
