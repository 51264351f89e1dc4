"""
Callbacks that wire a mixing strategy (:mod:`sb3_road.mixing`) to a :class:`~sb3_road.common.buffers.MixedReplayBuffer`.

ROAD (Adaptive Offline Data Replay in Offline-to-Online Reinforcement Learning, Algorithm 1) as an SB3 callback:
the environment steps of an interval are collected (line 4-6), the mean return of the episodes that ended in it
is handed to the bandit (Eq. 1-2, line 7), and the bandit's next fraction is written into the buffer before the
next gradient step (line 8-10). The update runs in ``_on_step`` at the step that ends the interval: in SB3's
off-policy ``collect_rollouts`` that is before the episode's ``dump_logs`` and before ``train()``.
"""

import json
import os
import warnings
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.callbacks import BaseCallback

from sb3_road.common.balanced_replay import BalancedReplayBuffer, DensityRatioEstimator
from sb3_road.common.buffers import MixedReplayBuffer
from sb3_road.mixing import DEFAULT_BONUS, DENSITY_RATIO_OUTPUTS, PAPER_ARMS, UCB, MixingStrategy, TrainingProgress

__all__ = ["BalancedReplayCallback", "MixingCallback", "ROADCallback"]


class MixingCallback(BaseCallback):
    """
    Choose the offline fraction of a :class:`~sb3_road.common.buffers.MixedReplayBuffer` with a mixing strategy.

    Between two updates the callback collects the episodes that end (Monitor's ``info["episode"]``); at the end
    of an interval it averages their rewards (Eq. 1), hands the mean to ``strategy.update()`` and writes
    ``strategy.choose()`` into ``model.replay_buffer.offline_fraction``. An interval in which no episode ended
    makes no update and the fraction stays. The update runs at the env step that ends the interval (in
    ``_on_step``), so the new fraction is in the buffer before the next ``train()`` and the values it logs go
    out with that episode's ``dump_logs``; per step the callback only checks ``dones`` (and, with
    ``update_every_steps``, compares two integers).

    Logged at every update: ``road/mixing_ratio``, ``road/reward`` and, for strategies with arms,
    ``road/value/<arm>`` and ``road/count/<arm>``. :attr:`history` keeps one ``(step, m, reward)`` per update:
    the env step at which the interval ended, the fraction that was in play during it and the reward it got.

    :param strategy: the mixing strategy (e.g. :class:`sb3_road.mixing.UCB`)
    :param update_every_episodes: update after this many finished episodes (default 1 when
        ``update_every_steps`` is not given)
    :param update_every_steps: update every this many environment steps instead
    :param reward: what an episode is worth: ``"return"`` (Monitor's ``r``), ``"normalized_return"`` (with the
        dataset's reference scores), ``"success"`` (``info["is_success"]`` at the episode's end), or None for
        ``"normalized_return"`` when the buffer's dataset has reference scores and ``"return"`` otherwise
    :param verbose: 1 to print every update
    """

    REWARDS = ("return", "normalized_return", "success")

    def __init__(
        self,
        strategy: MixingStrategy,
        update_every_episodes: int | None = None,
        update_every_steps: int | None = None,
        reward: str | None = None,
        verbose: int = 0,
    ) -> None:
        super().__init__(verbose)
        if not isinstance(strategy, MixingStrategy):
            raise ValueError(f"`strategy` must be a sb3_road.mixing.MixingStrategy, got {type(strategy).__name__}")
        if update_every_episodes is not None and update_every_steps is not None:
            raise ValueError("Give either `update_every_episodes` or `update_every_steps`, not both")
        for name, value in (("update_every_episodes", update_every_episodes), ("update_every_steps", update_every_steps)):
            if value is not None and (isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value <= 0):
                raise ValueError(f"`{name}` must be a positive integer, got {value!r}")
        if update_every_episodes is None and update_every_steps is None:
            update_every_episodes = 1
        if reward is not None and reward not in self.REWARDS:
            raise ValueError(f"`reward` must be one of {self.REWARDS} or None, got {reward!r}")
        self.strategy = strategy
        self.update_every_episodes = None if update_every_episodes is None else int(update_every_episodes)
        self.update_every_steps = None if update_every_steps is None else int(update_every_steps)
        self.requested_reward = reward
        #: the reward in use, resolved from ``reward`` when learn() starts
        self.reward = reward
        #: one ``(step, m, reward)`` per update
        self.history: list[tuple[int, float, float]] = []
        #: the fraction in play
        self.mixing_ratio: float | None = None
        self._episode_rewards: list[float] = []
        self._one_env = True
        arms = strategy.arms or ()
        self._arm_keys = [(f"road/value/{arm:g}", f"road/count/{arm:g}") for arm in arms]
        self._interval_start = -1  # env step at which the interval began; -1 before the first learn()
        self._resumed = False  # set by load_state_dict(resumed=True): the next learn() continues a checkpoint
        self._saved_reward: str | None = None  # the reward of a loaded state

    # --- wiring -------------------------------------------------------------------------------------------------

    def _init_callback(self) -> None:
        buffer = getattr(self.model, "replay_buffer", None)
        if not isinstance(buffer, MixedReplayBuffer):
            raise ValueError(
                f"MixingCallback needs a model whose replay buffer is a MixedReplayBuffer, got {type(buffer).__name__}; "
                "pass replay_buffer_class=MixedReplayBuffer, replay_buffer_kwargs=dict(dataset=...) to the algorithm"
            )
        if buffer.mode != "mixed":
            raise ValueError(
                f"The replay buffer is in mode {buffer.mode!r} (the Buffer baseline, or Balanced Replay's priorities), "
                "which ignores offline_fraction; use mode='mixed' with a MixingCallback, or no MixingCallback for "
                "those baselines"
            )
        has_refs = bool(buffer.dataset.has_reference_scores)
        self.reward = self.requested_reward
        if self.reward is None:
            self.reward = "normalized_return" if has_refs else "return"
        elif self.reward == "normalized_return" and not has_refs:
            raise ValueError(
                "`reward='normalized_return'` needs the dataset's reference scores (ref_min_score, ref_max_score), "
                "and this buffer's dataset has none; use reward='return' or give the dataset its reference scores"
            )
        self._buffer = buffer
        self._check_reward(self._saved_reward)  # a state loaded before learn() resolved the reward

    def _progress(self) -> TrainingProgress:
        return TrainingProgress(int(self.model.num_timesteps), int(getattr(self.model, "_total_timesteps", 0)))

    def _set_fraction(self, m: float) -> None:
        self.mixing_ratio = float(m)
        self._buffer.offline_fraction = self.mixing_ratio

    def _on_training_start(self) -> None:
        if self._resumed and self.mixing_ratio is not None:
            # a checkpoint's state goes on with the fraction in play when it was written (a schedule such as
            # Decreasing would choose anew from the current progress), and logs nothing the saved run did not
            self._set_fraction(self.mixing_ratio)
        else:
            # choose() is idempotent between updates: a fresh strategy makes its first choice,
            # a restored one returns the choice it had made before it was saved
            self._set_fraction(self.strategy.choose(self._progress()))
            self.logger.record("road/mixing_ratio", self.mixing_ratio)
        self._resumed = False
        self._one_env = self.training_env.num_envs == 1
        num_timesteps = int(self.model.num_timesteps)
        if self._interval_start < 0 or self._interval_start > num_timesteps:
            self._interval_start = num_timesteps

    # --- per step: look at `dones` (and count steps) ---------------------------------------------------------------

    def _on_step(self) -> bool:
        dones = self.locals["dones"]
        # with one env, indexing costs ~20x less than ndarray.any(), which dominated the per-step cost
        if dones[0] if self._one_env else dones.any():
            self._collect(dones)
            if self.update_every_episodes is not None and len(self._episode_rewards) >= self.update_every_episodes:
                self._end_interval()
        if self.update_every_steps is not None and self.num_timesteps - self._interval_start >= self.update_every_steps:
            self._end_interval()
        return True

    def _collect(self, dones: np.ndarray) -> None:
        infos = self.locals["infos"]
        for idx in np.flatnonzero(dones):
            info = infos[idx]
            if self.reward == "success":
                if "is_success" not in info:
                    raise ValueError(
                        "`reward='success'` needs info['is_success'] at the end of each episode, and the env gives none; "
                        "use reward='return' or an env that reports is_success"
                    )
                self._episode_rewards.append(float(info["is_success"]))
            else:
                episode = info.get("episode")
                if episode is None:
                    raise ValueError(
                        "MixingCallback reads episode returns from info['episode']: wrap the env with "
                        "stable_baselines3.common.monitor.Monitor (make_vec_env does it)"
                    )
                self._episode_rewards.append(float(episode["r"]))

    # --- at the end of an interval: update ----------------------------------------------------------------------

    def _interval_reward(self) -> float:
        reward = sum(self._episode_rewards) / len(self._episode_rewards)  # Eq. 1
        if self.reward == "normalized_return":
            # the normalisation is affine: the mean of normalised returns is the normalised mean
            reward = float(self._buffer.dataset.normalized_score(reward))
        return reward

    def _end_interval(self) -> None:
        step = int(self.model.num_timesteps)
        if self.update_every_steps is not None:
            # on the grid start + k N: with several envs a step adds n_envs, and restarting the count at `step`
            # would make every interval longer than N (12 steps for N=10 and 4 envs)
            self._interval_start = step - (step - self._interval_start) % self.update_every_steps
        else:
            self._interval_start = step
        if not self._episode_rewards:
            return  # no finished episode: no update, m stays
        reward = self._interval_reward()
        self._episode_rewards = []
        assert self.mixing_ratio is not None
        self.history.append((step, self.mixing_ratio, reward))
        self.strategy.update(reward)
        self._set_fraction(self.strategy.choose(self._progress()))
        self._log(reward)

    def _log(self, reward: float) -> None:
        self.logger.record("road/mixing_ratio", self.mixing_ratio)
        self.logger.record("road/reward", reward)
        if self._arm_keys:
            values, counts = self.strategy.arm_values(), self.strategy.arm_counts()
            assert values is not None and counts is not None
            for (value_key, count_key), value, count in zip(self._arm_keys, values, counts, strict=True):
                self.logger.record(value_key, value)
                self.logger.record(count_key, count)
        if self.verbose >= 1:
            print(f"step {self.model.num_timesteps}: reward {reward:.4g}, next offline fraction {self.mixing_ratio:g}")

    # --- state ---------------------------------------------------------------------------------------------------

    def state_dict(self) -> dict[str, Any]:
        """:return: the callback's and its strategy's whole state, as JSON-friendly Python objects."""
        return {
            "strategy": self.strategy.state_dict(),
            "history": [list(item) for item in self.history],
            "mixing_ratio": self.mixing_ratio,
            "episode_rewards": list(self._episode_rewards),
            "interval_start": self._interval_start,
            "reward": self.reward,
            "update_every_episodes": self.update_every_episodes,
            "update_every_steps": self.update_every_steps,
        }

    def load_state_dict(self, state: dict[str, Any], resumed: bool = False) -> None:
        """
        Restore a state made by :meth:`state_dict`; the next ``learn()`` then goes on as the saved run would.

        :param state: the state
        :param resumed: the next ``learn()`` continues the very step at which the state was saved (a checkpoint
            of an interrupted run): it keeps the fraction in play instead of asking the strategy again
        """
        self.check_state_dict(state)
        self._saved_reward = state.get("reward")
        self.strategy.load_state_dict(state["strategy"])
        self.history = [(int(step), float(m), float(reward)) for step, m, reward in state["history"]]
        self.mixing_ratio = state["mixing_ratio"]
        self._episode_rewards = [float(r) for r in state["episode_rewards"]]
        self._interval_start = state["interval_start"]
        self._resumed = bool(resumed)

    def check_state_dict(self, state: dict[str, Any]) -> None:
        """
        Check, without changing anything, that :meth:`load_state_dict` can take ``state``: the same interval, the
        same reward (once this callback has resolved its own), and a strategy that can take the saved one's state.

        :param state: a state made by :meth:`state_dict`
        :raises ValueError: naming what differs
        """
        for key in ("update_every_episodes", "update_every_steps"):
            if state[key] != getattr(self, key):
                raise ValueError(
                    f"The saved state has {key}={state[key]}, this callback {key}={getattr(self, key)}; build the callback "
                    "with the saved run's arguments"
                )
        self._check_reward(state.get("reward"))
        self.strategy.check_state_dict(state["strategy"])

    def _check_reward(self, saved: str | None) -> None:
        if saved is not None and self.reward is not None and saved != self.reward:
            raise ValueError(
                f"The saved state's rewards are {saved!r}, this callback's {self.reward!r}: its arm values would mix the "
                f"two; build the callback with reward={saved!r}"
            )

    def save_mixing_state(self, path: str | os.PathLike) -> None:
        """
        Write :meth:`state_dict` to a JSON file.

        :param path: the file
        """
        with open(path, "w") as file_handler:
            json.dump(self.state_dict(), file_handler)

    def load_mixing_state(self, path: str | os.PathLike) -> None:
        """
        Read a file written by :meth:`save_mixing_state`.

        :param path: the file
        """
        with open(path) as file_handler:
            self.load_state_dict(json.load(file_handler))


class ROADCallback(MixingCallback):
    """
    ROAD with the paper's defaults: a :class:`MixingCallback` driven by :class:`sb3_road.mixing.UCB`
    over the arms 0.1, ..., 0.5 with ``c = 1`` (section 5.1).

    The bonus is UCB1's, ``sqrt(c ln(sum N) / N[m])``, unless ``bonus="paper"`` asks for Eq. 3 as printed,
    ``sqrt(c sum(N) / N[m])``. The study (``benchmarks/study/README.md``) found the two within noise of each other in every RL
    cell it ran (mean final score, printed and UCB1's: Cal-QL on PointMaze medium and large 0.78 for both over the two tasks,
    on door-cloned 0.24 and 0.07, on pen-cloned 0.45 and 0.46, on door-cloned-low 0.10 and 0.27; CQL on PointMaze medium 0.93
    and 0.95, on PointMaze large 0.03 and 0.05; over the seven cells 0.47 and 0.48, probability that the printed one does
    better 0.49, interval 0.37-0.62), while the printed bonus never concentrates: in its bandit simulation the best of five
    arms got 0.22 of 5,000 pulls with it (uniform: 0.20) and 0.78 with UCB1's. ROAD as the paper describes it (section 5.2,
    Appendix E) converges, so UCB1's is the default.

    :param arms: the candidate fractions
    :param c: UCB's exploration parameter
    :param bonus: ``"ucb1"`` (the default) or ``"paper"`` (Eq. 3 as printed)
    :param seed: seed of the bandit's RNG (first pick, tie breaks)
    :param kwargs: the other arguments of :class:`MixingCallback` (``update_every_episodes``, ``reward``, ...)
    """

    def __init__(
        self,
        arms: tuple[float, ...] = PAPER_ARMS,
        c: float = 1.0,
        bonus: str = DEFAULT_BONUS,
        seed: int | None = None,
        **kwargs: Any,
    ) -> None:
        super().__init__(UCB(arms=arms, c=c, bonus=bonus, seed=seed), **kwargs)


class BalancedReplayCallback(BaseCallback):
    """
    Balanced Replay's update (Lee et al. 2022; shlee94/Off2OnRL): trains the density-ratio network and turns its
    estimates into the priorities of a :class:`~sb3_road.common.balanced_replay.BalancedReplayBuffer`.

    Before each draw by priority (the buffer's ``before_sample`` hook, so once per gradient step, whatever
    ``train_freq`` and ``gradient_steps`` are) it takes the batch drawn before. It draws ``batch_size`` offline and
    ``batch_size`` online transitions uniformly, sets the drawn batch's priorities to ``w^(1/T) / mean(w_off^(1/T))``
    (clipped to [1e-3, 1e3]) with the network as it is, then takes one gradient step of the network on the uniform
    samples. The reference code does the same within its training step, after the RL update; here it happens just
    before the next batch is drawn, which gives the same sequence of draws and priorities. The last batch of a
    ``learn()`` is rescored when training ends.

    Logged (averaged between two log dumps): ``br/offline_fraction`` (the offline share of the drawn batches, to set
    beside ROAD's ``road/mixing_ratio``), ``br/weight_loss``, ``br/w_offline``, ``br/w_online`` and
    ``br/online_priority_share`` (the probability that a draw is online) and ``br/dead_estimator`` (the share of
    updates on which the network gave ``w = 0`` to every sample: its final ReLU is dead and cannot recover; a
    ``RuntimeWarning`` says so the first time).

    :param temperature: ``T`` of the priorities (paper: 5)
    :param learning_rate: the network's learning rate (paper: 3e-4)
    :param batch_size: offline and online samples per network update (paper: 256 of each)
    :param net_arch: the network's hidden layers (paper: 256, 256)
    :param output: the network's output function, ``relu`` (the reference's) or ``softplus`` (cannot die)
    :param verbose: verbosity
    """

    def __init__(
        self,
        temperature: float = 5.0,
        learning_rate: float = 3e-4,
        batch_size: int = 256,
        net_arch: Sequence[int] = (256, 256),
        output: str = "relu",
        verbose: int = 0,
    ) -> None:
        super().__init__(verbose)
        if isinstance(batch_size, bool) or not isinstance(batch_size, (int, np.integer)) or batch_size < 1:
            raise ValueError(f"`batch_size` must be a positive integer, got {batch_size!r}")
        if not float(temperature) > 0:
            raise ValueError(f"`temperature` must be positive, got {temperature!r}")
        if output not in DENSITY_RATIO_OUTPUTS:
            raise ValueError(f"`output` must be one of {', '.join(DENSITY_RATIO_OUTPUTS)}, got {output!r}")
        self.temperature = float(temperature)
        self.learning_rate = float(learning_rate)
        self.batch_size = int(batch_size)
        self.net_arch = tuple(int(width) for width in net_arch)
        self.output = str(output)
        self.estimator: DensityRatioEstimator | None = None
        self._pending_state: dict[str, Any] | None = None
        self._warned_dead = False

    def _init_callback(self) -> None:
        buffer = getattr(self.model, "replay_buffer", None)
        if not isinstance(buffer, BalancedReplayBuffer):
            raise ValueError(
                f"BalancedReplayCallback needs a BalancedReplayBuffer, got {type(buffer).__name__}; pass "
                "replay_buffer_class=BalancedReplayBuffer, replay_buffer_kwargs=dict(dataset=...) to the algorithm"
            )
        self._buffer = buffer
        if self.estimator is None:
            input_dim = int(np.prod(buffer.obs_shape)) + int(buffer.action_dim)
            self.estimator = DensityRatioEstimator(
                input_dim, self.net_arch, self.learning_rate, self.temperature, self.output, device=self.model.device
            )
            if self._pending_state is not None:
                self.estimator.load_state_dict_with_optimizer(self._pending_state)
                self._pending_state = None
        buffer.pop_sampled()  # batches drawn outside this learn() are not rescored
        buffer.before_sample = self._update

    def _on_step(self) -> bool:
        return True

    def _on_training_end(self) -> None:
        self._update()
        self._buffer.before_sample = None

    def _update(self) -> None:
        batches = self._buffer.pop_sampled()
        if not batches:
            return
        assert self.estimator is not None
        venv = getattr(self.model, "_vec_normalize_env", None)
        for leaves, offline_fraction in batches:
            offline = self._buffer.state_actions(self._buffer.uniform_leaves(self.batch_size, "offline"), venv)
            online = self._buffer.state_actions(self._buffer.uniform_leaves(self.batch_size, "online"), venv)
            priorities, stats = self.estimator.update(offline, online, self._buffer.state_actions(leaves, venv))
            assert priorities is not None
            self._buffer.update_priorities(leaves, priorities)
            self.logger.record_mean("br/offline_fraction", offline_fraction)
            self.logger.record_mean("br/weight_loss", stats["loss"])
            self.logger.record_mean("br/w_offline", stats["w_offline"])
            self.logger.record_mean("br/w_online", stats["w_online"])
            if stats["w_offline"] == 0.0 and stats["w_online"] == 0.0 and not self._warned_dead:
                self._warned_dead = True
                warnings.warn(
                    f"Balanced Replay's density-ratio network outputs w = 0 on every sample (step {self.num_timesteps}): "
                    "its last ReLU is dead, so its gradient is 0 and it cannot recover. From now on every scored "
                    "transition gets the lowest priority (1e-3), and the batches come almost only from the offline data "
                    "and the online transitions not scored yet. The study saw this in 2 of 5 seeds on PointMaze medium "
                    "(docs/balanced_replay_pex.md). A softplus output cannot die: `--mixing balanced-replay:output=softplus`.",
                    RuntimeWarning,
                    stacklevel=2,
                )
            self.logger.record_mean("br/dead_estimator", float(stats["w_offline"] == 0.0 and stats["w_online"] == 0.0))
        self.logger.record("br/online_priority_share", self._buffer.online_share_of_priorities())

    # --- state ---------------------------------------------------------------------------------------------------

    def state_dict(self) -> dict[str, Any]:
        """:return: the network's and its optimizer's state (None entries before the first ``learn()``)"""
        if self.estimator is None:
            return {"estimator": self._pending_state}
        return {"estimator": self.estimator.state_dict_with_optimizer()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """:param state: what :meth:`state_dict` returned; applied now, or when ``learn()`` builds the network"""
        if state.get("estimator") is None:
            return
        if self.estimator is None:
            self._pending_state = state["estimator"]
        else:
            self.estimator.load_state_dict_with_optimizer(state["estimator"])

    def save_state(self, path: str | os.PathLike) -> None:
        """:param path: a file for :meth:`state_dict` (``torch.save``)"""
        th.save(self.state_dict(), path)

    def load_state(self, path: str | os.PathLike) -> None:
        """:param path: a file written by :meth:`save_state`"""
        self.load_state_dict(th.load(path, map_location="cpu", weights_only=True))
