"""
Mixing strategies: who chooses the offline fraction ``m`` of each online batch.

ROAD (Adaptive Offline Data Replay in Offline-to-Online Reinforcement Learning, section 4.1, Algorithm 1)
treats a small set of candidate fractions as the arms of a bandit and picks the next ``m`` with UCB;
the baselines of section 5.1 (Fixed, Decreasing, Uniform) and the variants of Appendix B
(DiscountedUCB, SlidingWindowUCB, DelayedUCB) share the same interface:

- ``choose(progress)`` returns the ``m`` to use until the next update. Between two updates it returns
  the same value (only the schedules that read ``progress`` change with it), so that calling it again,
  or after a resume, never consumes randomness.
- ``update(reward)`` hands the strategy the reward observed while the last chosen ``m`` was in play
  (ROAD: the mean return of the episodes that ended in the interval, Eq. 1).
- ``state_dict()`` / ``load_state_dict()`` hold everything (values, counts, history, RNG state) as
  JSON-friendly Python objects, so that a resumed run makes the same next choice as an uninterrupted one.

The strategies know nothing of buffers; :class:`sb3_road.common.callbacks.MixingCallback` wires them to a
:class:`sb3_road.common.buffers.MixedReplayBuffer`.
"""

import difflib
import inspect
import math
from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

__all__ = [
    "DEFAULT_BONUS",
    "STRATEGIES",
    "UCB",
    "BalancedReplaySettings",
    "Decreasing",
    "DelayedUCB",
    "DiscountedUCB",
    "Fixed",
    "MixingStrategy",
    "SlidingWindowUCB",
    "TrainingProgress",
    "Uniform",
    "make_strategy",
    "parse_mixing_spec",
]

PAPER_ARMS = (0.1, 0.2, 0.3, 0.4, 0.5)
# The bonus of ROAD's UCB and its variants when a spec or a constructor names none: UCB1's ``sqrt(c ln(sum N) / N)``.
# The printed Eq. 3, ``sqrt(c sum(N) / N)``, stays reachable as ``bonus="paper"`` (``road:bonus=paper``). Chosen by
# the study of issue 10 (benchmarks/study/README.md, "Verdict"): the two readings are within
# noise of each other in every RL cell run there (seven cells; over them P(printed > UCB1) 0.49, interval 0.37-0.62),
# and only UCB1's concentrates its pulls on the best arm, as the paper's section 5.2 and the proof of its Appendix E
# describe ROAD.
DEFAULT_BONUS = "ucb1"


@dataclass(frozen=True)
class TrainingProgress:
    """
    Where the online phase stands.

    :param num_timesteps: environment steps done so far
    :param total_timesteps: environment steps of the whole run
    """

    num_timesteps: int
    total_timesteps: int

    @property
    def fraction(self) -> float:
        """:return: ``num_timesteps / total_timesteps`` clipped to [0, 1] (0 when the total is unknown)."""
        if self.total_timesteps <= 0:
            return 0.0
        return min(max(self.num_timesteps / self.total_timesteps, 0.0), 1.0)


def _check_fraction(name: str, value: float) -> float:
    try:
        value = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"`{name}` must be a number in [0, 1], got {value!r}") from None
    if not (0.0 <= value <= 1.0):
        raise ValueError(f"`{name}` must be in [0, 1], got {value}")
    return value


def _check_arms(arms: Sequence[float]) -> tuple[float, ...]:
    if isinstance(arms, (str, bytes)) or (not isinstance(arms, Sequence) and not isinstance(arms, np.ndarray)):
        raise ValueError(f"`arms` must be a sequence of fractions in [0, 1], got {arms!r}")
    if len(arms) == 0:
        raise ValueError("`arms` is empty: give at least one candidate fraction, e.g. arms=(0.1, 0.2, 0.3, 0.4, 0.5)")
    checked = tuple(_check_fraction("arms", arm) for arm in arms)
    if len(set(checked)) != len(checked):
        raise ValueError(f"`arms` holds the same fraction twice: {checked}; give each candidate once")
    return checked


def _check_c(c: float) -> float:
    try:
        c = float(c)
    except (TypeError, ValueError):
        raise ValueError(f"`c` must be a non-negative number, got {c!r}") from None
    if not math.isfinite(c) or c < 0:
        raise ValueError(f"`c` (the UCB exploration parameter) must be finite and >= 0, got {c}")
    return c


def _check_positive_int(name: str, value: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value <= 0:
        raise ValueError(f"`{name}` must be a positive integer, got {value!r}")
    return int(value)


def _check_reward(reward: float) -> float:
    try:
        reward = float(reward)
    except (TypeError, ValueError):
        raise ValueError(f"`reward` must be a finite number, got {reward!r}") from None
    if not math.isfinite(reward):
        raise ValueError(f"`reward` must be finite, got {reward}")
    return reward


def _progress_fraction(progress: "TrainingProgress | float | None", who: str) -> float:
    if progress is None:
        raise ValueError(
            f"{who} reads the training progress: call choose(progress) with a TrainingProgress or a float in [0, 1]"
        )
    if isinstance(progress, TrainingProgress):
        return progress.fraction
    return _check_fraction("progress", progress)


class MixingStrategy(ABC):
    """
    Base class of the strategies that choose the offline fraction ``m``.

    Subclasses implement :meth:`choose` and :meth:`update`, and extend :meth:`state_dict` /
    :meth:`load_state_dict` when they hold state beyond ``history``.
    """

    #: name in the registry :data:`STRATEGIES` and in state dicts
    name: ClassVar[str] = ""

    def __init__(self) -> None:
        #: one ``[m, reward]`` pair per :meth:`update`: the fraction that was in play and the reward it got
        self.history: list[list[float]] = []
        self._last_choice: float | None = None

    @abstractmethod
    def choose(self, progress: TrainingProgress | float | None = None) -> float:
        """
        :param progress: the training progress (a :class:`TrainingProgress`, or the fraction of env steps done)
        :return: the offline fraction to use until the next update
        """

    def update(self, reward: float) -> None:
        """
        Take the reward observed while the last chosen fraction was in play.

        :param reward: e.g. the mean return of the episodes that ended since the last choice (Eq. 1)
        """
        reward = _check_reward(reward)
        if self._last_choice is None:
            raise ValueError(f"{type(self).__name__}.update() was called before choose(): choose an m first")
        self.history.append([self._last_choice, reward])

    @property
    def arms(self) -> tuple[float, ...] | None:
        """:return: the candidate fractions of a bandit strategy, None for a schedule."""
        return None

    def arm_values(self) -> list[float] | None:
        """:return: the value estimate of each arm (same order as :attr:`arms`), None for a schedule."""
        return None

    def arm_counts(self) -> list[int] | None:
        """:return: how many times each arm was chosen and updated, None for a schedule."""
        return None

    def settings(self) -> dict[str, Any]:
        """
        :return: the constructor's arguments but the seed, as the strategy holds them (an argument it keeps under
            another name is left out), JSON-friendly: what a restored state must have been saved with
        """
        settings: dict[str, Any] = {}
        for name, parameter in inspect.signature(type(self).__init__).parameters.items():
            if name in ("self", "seed") or parameter.kind in (parameter.VAR_POSITIONAL, parameter.VAR_KEYWORD):
                continue
            value = getattr(self, name, None)
            if isinstance(value, (tuple, list, np.ndarray)):
                value = [v.item() if isinstance(v, np.generic) else v for v in value]
            elif isinstance(value, np.generic):
                value = value.item()
            if value is None or isinstance(value, (bool, int, float, str, list)):
                settings[name] = value
        return settings

    def state_dict(self) -> dict[str, Any]:
        """:return: the whole state as JSON-friendly Python objects."""
        return {
            "strategy": self.name,
            "settings": self.settings(),
            "history": [list(item) for item in self.history],
            "last_choice": self._last_choice,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """
        Restore a state made by :meth:`state_dict` of a strategy built with the same arguments.

        :param state: the state
        :raises ValueError: as :meth:`check_state_dict`
        """
        self.check_state_dict(state)
        self.history = [list(item) for item in state["history"]]
        self._last_choice = state["last_choice"]

    def check_state_dict(self, state: dict[str, Any]) -> None:
        """
        Check, without changing anything, that :meth:`load_state_dict` can take ``state``.

        :param state: a state made by :meth:`state_dict`
        :raises ValueError: for another strategy's state, or one saved with other settings (``c``, ``bonus``,
            ``window``, Decreasing's ``total_timesteps``, ...). States saved before the settings were recorded are
            not checked.
        """
        if state.get("strategy") != self.name:
            raise ValueError(
                f"`state` belongs to strategy {state.get('strategy')!r}, cannot load it into {self.name!r}; "
                "build the same strategy as the saved run"
            )
        mine = self.settings()
        saved = state.get("settings") or {}
        differ = sorted(key for key in saved.keys() & mine.keys() if saved[key] != mine[key])
        if differ:
            raise ValueError(
                f"`state` was saved by {self.name!r} with {', '.join(f'{k}={saved[k]!r}' for k in differ)}; this one has "
                f"{', '.join(f'{k}={mine[k]!r}' for k in differ)}: build the same strategy as the saved run"
            )

    def __repr__(self) -> str:
        return f"{type(self).__name__}()"


class Fixed(MixingStrategy):
    """
    The Fixed baseline of section 5.1: the same offline fraction for the whole online phase.

    :param m: the offline fraction, in [0, 1]
    """

    name = "fixed"

    def __init__(self, m: float = 0.5) -> None:
        super().__init__()
        self.m = _check_fraction("m", m)

    def choose(self, progress: TrainingProgress | float | None = None) -> float:
        self._last_choice = self.m
        return self.m

    def __repr__(self) -> str:
        return f"Fixed(m={self.m})"


class Decreasing(MixingStrategy):
    """
    The Decreasing baseline of section 5.1: a linear schedule with a floor,
    ``m = max(start + (end - start) * t / T, floor)``; the defaults give the paper's
    ``m = max(0.5 * (1 - t / T), 0.1)`` with ``t`` the env steps done and ``T`` the run's env steps.

    :param start: the fraction at ``t = 0``
    :param end: the fraction the line reaches at ``t = T`` (before the floor)
    :param floor: the smallest fraction used
    :param total_timesteps: ``T``; None reads it from the progress passed to :meth:`choose`
    """

    name = "decreasing"

    def __init__(self, start: float = 0.5, end: float = 0.0, floor: float = 0.1, total_timesteps: int | None = None) -> None:
        super().__init__()
        self.start = _check_fraction("start", start)
        self.end = _check_fraction("end", end)
        self.floor = _check_fraction("floor", floor)
        self.total_timesteps = None if total_timesteps is None else _check_positive_int("total_timesteps", total_timesteps)

    def choose(self, progress: TrainingProgress | float | None = None) -> float:
        if self.total_timesteps is not None and isinstance(progress, TrainingProgress):
            fraction = min(max(progress.num_timesteps / self.total_timesteps, 0.0), 1.0)
        else:
            fraction = _progress_fraction(progress, "Decreasing")
        m = max(self.start + (self.end - self.start) * fraction, self.floor)
        self._last_choice = m
        return m

    def __repr__(self) -> str:
        return f"Decreasing(start={self.start}, end={self.end}, floor={self.floor}, total_timesteps={self.total_timesteps})"


class _ArmStrategy(MixingStrategy):
    """
    A strategy that picks one of a finite set of arms: keeps counts, running means, the chosen arm and a seeded RNG.

    :param arms: the candidate fractions
    :param seed: seed of the RNG (first pick, tie breaks); None for a random seed
    """

    def __init__(self, arms: Sequence[float] = PAPER_ARMS, seed: int | None = None) -> None:
        super().__init__()
        self._arms = _check_arms(arms)
        if seed is not None and (isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0):
            raise ValueError(f"`seed` must be None or a non-negative integer, got {seed!r}")
        self.seed = None if seed is None else int(seed)
        self.rng = np.random.default_rng(self.seed)
        n_arms = len(self._arms)
        # Eq. 2's statistics: N[m] pulls and R[m] the running mean of the rewards of arm m
        self.counts = np.zeros(n_arms, dtype=np.int64)
        self.values = np.zeros(n_arms, dtype=np.float64)
        self.current: int | None = None  # index of the arm in play
        self._needs_choice = True

    @property
    def arms(self) -> tuple[float, ...]:
        return self._arms

    def arm_values(self) -> list[float]:
        return [float(v) for v in self.values]

    def arm_counts(self) -> list[int]:
        return [int(n) for n in self.counts]

    def _random_arm(self) -> int:
        return int(self.rng.integers(len(self._arms)))

    def _pick(self) -> int:
        """:return: the index of the next arm (called once per update)."""
        return self._random_arm()

    def choose(self, progress: TrainingProgress | float | None = None) -> float:
        if self._needs_choice:
            # Algorithm 1, line 2: the first m is a random arm
            self.current = self._random_arm() if self.current is None else self._pick()
            self._needs_choice = False
        assert self.current is not None
        self._last_choice = self._arms[self.current]
        return self._last_choice

    def update(self, reward: float) -> None:
        super().update(reward)
        reward = float(reward)
        assert self.current is not None
        arm = self.current
        # Eq. 2 with the increment the printed text lacks: N[m] += 1, then R[m] += (r - R[m]) / N[m]
        self.counts[arm] += 1
        self.values[arm] += (reward - self.values[arm]) / self.counts[arm]
        self._record(arm, reward)
        self._needs_choice = True

    def _record(self, arm: int, reward: float) -> None:
        """Hook for the statistics of a variant (discounted, windowed, delayed)."""

    def _choose_among(self, candidates: list[int]) -> int:
        if len(candidates) == 1:
            return candidates[0]
        return candidates[int(self.rng.integers(len(candidates)))]

    def state_dict(self) -> dict[str, Any]:
        state = super().state_dict()
        state.update(
            arms=list(self._arms),
            counts=self.arm_counts(),
            values=self.arm_values(),
            current=self.current,
            needs_choice=self._needs_choice,
            rng=self.rng.bit_generator.state,
        )
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        super().load_state_dict(state)
        if tuple(state["arms"]) != self._arms:
            raise ValueError(f"`state` was saved with arms {tuple(state['arms'])}, this strategy has arms {self._arms}")
        self.counts = np.asarray(state["counts"], dtype=np.int64)
        self.values = np.asarray(state["values"], dtype=np.float64)
        self.current = state["current"]
        self._needs_choice = state["needs_choice"]
        self.rng.bit_generator.state = state["rng"]


class Uniform(_ArmStrategy):
    """
    The Uniform baseline of section 5.1: a uniformly random arm at each update.

    :param arms: the candidate fractions
    :param seed: seed of the RNG; None for a random seed
    """

    name = "uniform"

    def __repr__(self) -> str:
        return f"Uniform(arms={self._arms}, seed={self.seed})"


class UCB(_ArmStrategy):
    """
    ROAD's bandit: "Adaptive Offline Data Replay in Offline-to-Online Reinforcement Learning", section 4.1,
    Eq. 1-3 and Algorithm 1. It follows the printed text, with the two fixes below.

    After an update of the arm in play (Eq. 2: ``N[m] += 1``, ``R[m] += (r - R[m]) / N[m]``), the next arm is

    - an arm never updated, if there is one (ties broken by the seeded RNG);
    - else the classical UCB1 index ``R[m'] + sqrt(c * ln(sum(N)) / N[m'])`` (``bonus="ucb1"``, the default: the
      index of the proof of Appendix E, there with ``c = 2``), or Eq. 3 as printed,
      ``argmax_m' R[m'] + sqrt(c * sum(N) / N[m'])`` (``bonus="paper"``); ties broken by the seeded RNG.

    The first arm is random (Algorithm 1, line 2).

    Note: the printed bonus grows like ``sqrt(t)``: on rewards in [0, 1] with ``c = 1`` it keeps pulling every
    arm a fixed share of the time (its regret is linear). UCB1's ``ln`` bonus concentrates on the best arm, which
    is why it is the default (:data:`DEFAULT_BONUS`).

    :param arms: the candidate fractions (the paper: 0.1, 0.2, 0.3, 0.4, 0.5)
    :param c: the exploration parameter (the paper: 1.0)
    :param bonus: ``"ucb1"`` (the default) or ``"paper"`` (Eq. 3 as printed)
    :param seed: seed of the RNG (first pick, tie breaks); None for a random seed
    """

    name = "ucb"
    BONUSES: ClassVar[tuple[str, ...]] = ("paper", "ucb1")

    def __init__(
        self, arms: Sequence[float] = PAPER_ARMS, c: float = 1.0, bonus: str = DEFAULT_BONUS, seed: int | None = None
    ) -> None:
        super().__init__(arms, seed)
        self.c = _check_c(c)
        if bonus not in self.BONUSES:
            raise ValueError(f"`bonus` must be one of {self.BONUSES}, got {bonus!r}")
        self.bonus = bonus

    def _statistics(self) -> tuple[np.ndarray, np.ndarray]:
        """:return: (value estimate, effective count) of each arm, the inputs of the index."""
        return self.values, self.counts.astype(np.float64)

    def _index(self) -> list[float]:
        # plain Python: a handful of arms, called once per update, where numpy's per-call cost dominates
        means, counts = (values.tolist() for values in self._statistics())
        total = sum(counts)
        if self.bonus == "paper":
            numerator = self.c * total
        else:
            numerator = self.c * math.log(total) if total > 1 else 0.0
        return [
            mean + math.sqrt(numerator / count) if count > 0 else math.inf for mean, count in zip(means, counts, strict=True)
        ]

    def ucb_values(self) -> np.ndarray:
        """:return: the index of each arm (``inf`` for an arm without data)."""
        return np.array(self._index())

    def _pick(self) -> int:
        index = self._index()
        best = max(index)
        if best == math.inf:
            candidates = [i for i, value in enumerate(index) if value == math.inf]
        else:
            tolerance = 1e-12 * max(1.0, abs(best))
            candidates = [i for i, value in enumerate(index) if value >= best - tolerance]
        return self._choose_among(candidates)

    def __repr__(self) -> str:
        return f"{type(self).__name__}(arms={self._arms}, c={self.c}, bonus={self.bonus!r}, seed={self.seed})"


class DiscountedUCB(UCB):
    """
    Discounted UCB (Garivier & Moulines 2008, "On upper-confidence bound policies for non-stationary bandit
    problems"), one of ROAD's variants in Appendix B.

    Every update first multiplies all discounted counts ``N_g`` and discounted reward sums ``S_g`` by ``gamma``,
    then adds 1 and the reward to the arm in play. The index is ``S_g / N_g`` plus the bonus of :class:`UCB`
    computed on the discounted counts. ``gamma = 1`` is plain UCB.

    :param arms: the candidate fractions
    :param c: the exploration parameter
    :param gamma: the discount, in (0, 1]
    :param bonus: ``"ucb1"`` (the default) or ``"paper"``, as in :class:`UCB`
    :param seed: seed of the RNG; None for a random seed
    """

    name = "discounted-ucb"

    def __init__(
        self,
        arms: Sequence[float] = PAPER_ARMS,
        c: float = 1.0,
        gamma: float = 0.95,
        bonus: str = DEFAULT_BONUS,
        seed: int | None = None,
    ) -> None:
        super().__init__(arms, c, bonus, seed)
        try:
            gamma = float(gamma)
        except (TypeError, ValueError):
            raise ValueError(f"`gamma` must be a number in (0, 1], got {gamma!r}") from None
        if not (0.0 < gamma <= 1.0):
            raise ValueError(f"`gamma` (the discount) must be in (0, 1], got {gamma}")
        self.gamma = gamma
        self.discounted_counts = np.zeros(len(self._arms))
        self.discounted_sums = np.zeros(len(self._arms))

    def _record(self, arm: int, reward: float) -> None:
        self.discounted_counts *= self.gamma
        self.discounted_sums *= self.gamma
        self.discounted_counts[arm] += 1.0
        self.discounted_sums[arm] += reward

    def _statistics(self) -> tuple[np.ndarray, np.ndarray]:
        counts = self.discounted_counts
        means = np.divide(self.discounted_sums, counts, out=np.zeros_like(counts), where=counts > 0)
        return means, counts

    def arm_values(self) -> list[float]:
        return [float(v) for v in self._statistics()[0]]

    def state_dict(self) -> dict[str, Any]:
        state = super().state_dict()
        state.update(discounted_counts=self.discounted_counts.tolist(), discounted_sums=self.discounted_sums.tolist())
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        super().load_state_dict(state)
        self.discounted_counts = np.asarray(state["discounted_counts"], dtype=np.float64)
        self.discounted_sums = np.asarray(state["discounted_sums"], dtype=np.float64)

    def __repr__(self) -> str:
        return f"DiscountedUCB(arms={self._arms}, c={self.c}, gamma={self.gamma}, bonus={self.bonus!r}, seed={self.seed})"


class SlidingWindowUCB(UCB):
    """
    Sliding-window UCB (Garivier & Moulines 2011, "On upper-confidence bound policies for switching bandit
    problems"), one of ROAD's variants in Appendix B.

    Values and counts are computed over the last ``window`` updates only; an arm that has left the window
    counts as never pulled and comes first again. The bonus is that of :class:`UCB` on the window's counts.

    :param arms: the candidate fractions
    :param c: the exploration parameter
    :param window: how many recent updates to keep, a positive integer
    :param bonus: ``"ucb1"`` (the default) or ``"paper"``, as in :class:`UCB`
    :param seed: seed of the RNG; None for a random seed
    """

    name = "sliding-window-ucb"

    def __init__(
        self,
        arms: Sequence[float] = PAPER_ARMS,
        c: float = 1.0,
        window: int = 50,
        bonus: str = DEFAULT_BONUS,
        seed: int | None = None,
    ) -> None:
        super().__init__(arms, c, bonus, seed)
        self.window = _check_positive_int("window", window)
        self.recent: list[list[float]] = []  # [arm index, reward] of the last `window` updates

    def _record(self, arm: int, reward: float) -> None:
        self.recent.append([arm, reward])
        if len(self.recent) > self.window:
            del self.recent[0]

    def _statistics(self) -> tuple[np.ndarray, np.ndarray]:
        counts = np.zeros(len(self._arms))
        sums = np.zeros(len(self._arms))
        for arm, reward in self.recent:
            counts[int(arm)] += 1.0
            sums[int(arm)] += reward
        means = np.divide(sums, counts, out=np.zeros_like(counts), where=counts > 0)
        return means, counts

    def arm_values(self) -> list[float]:
        return [float(v) for v in self._statistics()[0]]

    def state_dict(self) -> dict[str, Any]:
        state = super().state_dict()
        state.update(recent=[list(item) for item in self.recent])
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        super().load_state_dict(state)
        self.recent = [[int(arm), float(reward)] for arm, reward in state["recent"]]

    def __repr__(self) -> str:
        return f"SlidingWindowUCB(arms={self._arms}, c={self.c}, window={self.window}, bonus={self.bonus!r}, seed={self.seed})"


class DelayedUCB(UCB):
    """
    UCB with delayed feedback, ROAD's variant of Appendix B (after Grover et al. 2018, "Best arm identification
    in multi-armed bandits with delayed feedback", and Vernade et al. 2020, "Linear bandits with stochastic
    delayed feedback").

    Delay model: the effect of the fraction in play during interval ``k`` shows in the reward of interval
    ``k + D`` with ``D`` geometric on {0, 1, 2, ...}, ``P(D = j) = (1 - q) q**j``, ``q = d / (1 + d)`` for the
    mean delay ``d = mean_delay`` (in update intervals), truncated at ``max_delay``. In expectation the reward
    observed at update ``k`` is then ``sum_j w_j mu(a_{k-j})`` with ``w_j = q**j / sum_{i<=J} q**i``
    (``J = min(max_delay, k)``): a mixture of the arms pulled in the last intervals.

    Estimator: each observed reward is split among the arms pulled in the last ``J + 1`` intervals, arm
    ``a_{k-j}`` receiving credit ``w_j`` (the credits of one reward sum to 1). An arm's value is its
    credit-weighted mean reward ``S[a] / W[a]``, its effective count the credit ``W[a]`` it has received; the
    index is that of :class:`UCB` on these (arms without credit first). ``mean_delay = 0`` is plain UCB.

    :param arms: the candidate fractions
    :param c: the exploration parameter
    :param mean_delay: ``d``, the mean delay in update intervals, >= 0
    :param max_delay: ``J``, the longest delay credited, in update intervals, >= 0
    :param bonus: ``"ucb1"`` (the default) or ``"paper"``, as in :class:`UCB`
    :param seed: seed of the RNG; None for a random seed
    """

    name = "delayed-ucb"

    def __init__(
        self,
        arms: Sequence[float] = PAPER_ARMS,
        c: float = 1.0,
        mean_delay: float = 1.0,
        max_delay: int = 4,
        bonus: str = DEFAULT_BONUS,
        seed: int | None = None,
    ) -> None:
        super().__init__(arms, c, bonus, seed)
        try:
            mean_delay = float(mean_delay)
        except (TypeError, ValueError):
            raise ValueError(f"`mean_delay` must be a number >= 0, got {mean_delay!r}") from None
        if not math.isfinite(mean_delay) or mean_delay < 0:
            raise ValueError(f"`mean_delay` must be finite and >= 0, got {mean_delay}")
        if isinstance(max_delay, bool) or not isinstance(max_delay, (int, np.integer)) or max_delay < 0:
            raise ValueError(f"`max_delay` must be a non-negative integer, got {max_delay!r}")
        self.mean_delay = mean_delay
        self.max_delay = int(max_delay)
        q = mean_delay / (1.0 + mean_delay)
        self._delay_weights = q ** np.arange(self.max_delay + 1)
        self.recent_arms: list[int] = []  # the arms of the last max_delay + 1 intervals, newest last
        self.credits = np.zeros(len(self._arms))
        self.credited_sums = np.zeros(len(self._arms))

    def delay_weights(self, n_available: int) -> np.ndarray:
        """
        :param n_available: how many past intervals (the current one included) can take credit
        :return: the credit of the arm pulled ``j`` intervals ago, ``j = 0, 1, ...``, summing to 1
        """
        weights = self._delay_weights[: max(1, min(n_available, self.max_delay + 1))]
        return weights / weights.sum()

    def _record(self, arm: int, reward: float) -> None:
        self.recent_arms.append(arm)
        if len(self.recent_arms) > self.max_delay + 1:
            del self.recent_arms[0]
        weights = self.delay_weights(len(self.recent_arms))
        for lag, weight in enumerate(weights):
            past_arm = self.recent_arms[-1 - lag]
            self.credits[past_arm] += weight
            self.credited_sums[past_arm] += weight * reward

    def _statistics(self) -> tuple[np.ndarray, np.ndarray]:
        counts = self.credits
        means = np.divide(self.credited_sums, counts, out=np.zeros_like(counts), where=counts > 0)
        return means, counts

    def arm_values(self) -> list[float]:
        return [float(v) for v in self._statistics()[0]]

    def state_dict(self) -> dict[str, Any]:
        state = super().state_dict()
        state.update(
            recent_arms=list(self.recent_arms), credits=self.credits.tolist(), credited_sums=self.credited_sums.tolist()
        )
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        super().load_state_dict(state)
        self.recent_arms = [int(arm) for arm in state["recent_arms"]]
        self.credits = np.asarray(state["credits"], dtype=np.float64)
        self.credited_sums = np.asarray(state["credited_sums"], dtype=np.float64)

    def __repr__(self) -> str:
        return (
            f"DelayedUCB(arms={self._arms}, c={self.c}, mean_delay={self.mean_delay}, max_delay={self.max_delay}, "
            f"bonus={self.bonus!r}, seed={self.seed})"
        )


#: strategy names (as in configurations and on the command line) -> classes; "road" is ROAD's UCB
STRATEGIES: dict[str, type[MixingStrategy]] = {
    "fixed": Fixed,
    "decreasing": Decreasing,
    "uniform": Uniform,
    "road": UCB,
    "ucb": UCB,
    "discounted-ucb": DiscountedUCB,
    "sliding-window-ucb": SlidingWindowUCB,
    "delayed-ucb": DelayedUCB,
}

#: the name of the paper's Buffer baseline: not a strategy but the buffer mode "buffer" of MixedReplayBuffer
BUFFER_SPEC = "buffer"
#: the name of Balanced Replay (Appendix F): not a strategy but a buffer, BalancedReplayBuffer, sampled by priority
BALANCED_REPLAY_SPEC = "balanced-replay"


@dataclass(frozen=True)
class BalancedReplaySettings:
    """
    What the spec ``balanced-replay[:init_online_fraction=f][:temperature=T][:output=relu|softplus]`` selects:
    Balanced Replay (Lee et al. 2022), in which no strategy chooses ``m``; a prioritized buffer
    (:class:`~sb3_road.common.balanced_replay.BalancedReplayBuffer`, with ``init_online_fraction``) and the
    density-ratio update (:class:`~sb3_road.common.callbacks.BalancedReplayCallback`, with ``temperature``) do.

    :param init_online_fraction: the online share new online transitions start at, in (0, 1) (default 0.5)
    :param temperature: ``T`` of the priorities ``w^(1/T)``, > 0 (default 5)
    :param output: the density-ratio network's output function: ``relu`` (the reference's, default) or
        ``softplus``, which keeps ``w > 0`` and a gradient everywhere, so that the network cannot die
    """

    init_online_fraction: float = 0.5
    temperature: float = 5.0
    output: str = "relu"

    def __post_init__(self) -> None:
        if not 0.0 < self.init_online_fraction < 1.0:
            raise ValueError(f"`init_online_fraction` must be in (0, 1), got {self.init_online_fraction}")
        if not self.temperature > 0.0 or not math.isfinite(self.temperature):
            raise ValueError(f"`temperature` must be a positive number, got {self.temperature}")
        if self.output not in DENSITY_RATIO_OUTPUTS:
            raise _unknown("`output` of 'balanced-replay'", self.output, DENSITY_RATIO_OUTPUTS)


#: the output functions of Balanced Replay's density-ratio network (``w >= 0``)
DENSITY_RATIO_OUTPUTS = ("relu", "softplus")


def _parse_balanced_replay(spec: str, fields: list[str]) -> BalancedReplaySettings:
    known = ("init_online_fraction", "temperature", "output")
    kwargs: dict[str, Any] = {}
    for position, field in enumerate(fields):
        if "=" in field:
            arg, text = (part.strip() for part in field.split("=", 1))
        elif position == 0:
            arg, text = "init_online_fraction", field
        else:
            raise ValueError(f"Only the first field of a mixing spec may be a bare value, got {field!r} in {spec!r}")
        if arg not in known:
            raise _unknown(f"argument of {BALANCED_REPLAY_SPEC!r}", arg, list(known))
        if arg in kwargs:
            raise ValueError(f"`{arg}` is given twice in the mixing spec {spec!r}")
        kwargs[arg] = _convert(arg, text)
    return BalancedReplaySettings(**kwargs)


# the argument a bare value sets in a spec such as "fixed:0.3"
_POSITIONAL: dict[type[MixingStrategy], str] = {
    Fixed: "m",
    Decreasing: "start",
    Uniform: "arms",
    UCB: "c",
    DiscountedUCB: "gamma",
    SlidingWindowUCB: "window",
    DelayedUCB: "mean_delay",
}


def positional_argument(name: str) -> str | None:
    """
    :param name: a strategy's name in a mixing spec (``road``, ``fixed``, ...)
    :return: the argument that a bare first value sets (``c`` for ``road:0.5``), or None for an unknown name
    """
    cls = STRATEGIES.get(name.strip().lower())
    return None if cls is None else _POSITIONAL.get(cls)


def _unknown(kind: str, value: str, known: Sequence[str]) -> ValueError:
    close = difflib.get_close_matches(value, known, n=1)
    hint = f" Did you mean {close[0]!r}?" if close else ""
    return ValueError(f"Unknown {kind} {value!r}.{hint} Known: {', '.join(known)}")


def _strategy_parameters(cls: type[MixingStrategy]) -> dict[str, inspect.Parameter]:
    return {name: p for name, p in inspect.signature(cls.__init__).parameters.items() if name != "self"}


def make_strategy(name: str, **kwargs: Any) -> MixingStrategy:
    """
    Build a strategy from its registry name.

    :param name: a key of :data:`STRATEGIES`
    :param kwargs: the constructor's arguments
    :return: the strategy
    """
    key = name.strip().lower()
    if key not in STRATEGIES:
        raise _unknown("mixing strategy", name, [*STRATEGIES, BUFFER_SPEC, BALANCED_REPLAY_SPEC])
    cls = STRATEGIES[key]
    parameters = _strategy_parameters(cls)
    for arg in kwargs:
        if arg not in parameters:
            raise _unknown(f"argument of {key!r}", arg, list(parameters))
    return cls(**kwargs)


def _convert(arg: str, text: str) -> Any:
    text = text.strip()
    try:
        if arg == "arms":
            return tuple(float(item) for item in text.replace("/", ",").split(",") if item.strip())
        if arg in ("bonus", "output"):
            return text
        if arg in ("seed", "total_timesteps"):
            return None if text.lower() == "none" else int(text)
        if arg in ("window", "max_delay"):
            return int(text)
        return float(text)
    except ValueError:
        raise ValueError(f"Cannot read `{arg}` from {text!r} in the mixing spec") from None


def _split_spec(spec: str) -> tuple[str, list[str]]:
    """
    :param spec: a mixing spec, ``name[:value][:key=value...]``
    :return: its strategy's name in lower case and the fields after it, stripped
    """
    name, *fields = [field.strip() for field in spec.split(":")]
    return name.lower(), fields


def parse_mixing_spec(spec: str, seed: int | None = None) -> tuple[MixingStrategy | BalancedReplaySettings | None, str]:
    """
    Read a mixing configuration such as ``"road"``, ``"road:c=0.5"``, ``"fixed:0.3"``,
    ``"uniform:arms=0.1,0.3,0.5"`` or ``"buffer"``.

    Grammar: ``name[:value][:key=value...]``; the bare ``value`` sets the strategy's main argument
    (fixed: ``m``, decreasing: ``start``, uniform: ``arms``, road/ucb: ``c``, discounted-ucb: ``gamma``,
    sliding-window-ucb: ``window``, delayed-ucb: ``mean_delay``). ``arms`` is a comma-separated list.

    :param spec: the configuration string
    :param seed: seed given to strategies that take one, unless the spec sets ``seed``
    :return: ``(strategy, buffer_mode)``: ``(None, "buffer")`` for the Buffer baseline,
        ``(BalancedReplaySettings(...), "balanced-replay")`` for Balanced Replay, else ``(strategy, "mixed")``
    """
    if not isinstance(spec, str) or not spec.strip():
        raise ValueError(f"`spec` must be a non-empty string such as 'road' or 'fixed:0.3', got {spec!r}")
    name, fields = _split_spec(spec)
    if name == BUFFER_SPEC:
        if fields:
            raise ValueError(f"The 'buffer' baseline takes no arguments, got {spec!r}")
        return None, "buffer"
    if name == BALANCED_REPLAY_SPEC:
        return _parse_balanced_replay(spec, fields), BALANCED_REPLAY_SPEC
    cls, texts = _strategy_arguments(spec, name, fields)
    kwargs: dict[str, Any] = {arg: _convert(arg, text) for arg, text in texts.items()}
    if "seed" in _strategy_parameters(cls) and "seed" not in kwargs and seed is not None:
        kwargs["seed"] = seed
    return cls(**kwargs), "mixed"


def _strategy_arguments(spec: str, name: str, fields: list[str]) -> tuple[type[MixingStrategy], dict[str, str]]:
    """
    :param spec: the whole spec, for the messages
    :param name: its strategy's name, lower case
    :param fields: the fields after the name, stripped
    :return: the strategy's class and the text of each argument the spec sets
    :raises ValueError: for an unknown strategy or argument, a bare value after the first field, an argument given twice
    """
    if name not in STRATEGIES:
        raise _unknown("mixing strategy", name, [*STRATEGIES, BUFFER_SPEC, BALANCED_REPLAY_SPEC])
    cls = STRATEGIES[name]
    parameters = _strategy_parameters(cls)
    texts: dict[str, str] = {}
    for position, field in enumerate(fields):
        if "=" in field:
            arg, text = (part.strip() for part in field.split("=", 1))
        elif position == 0:
            arg, text = _POSITIONAL[cls], field
        else:
            raise ValueError(f"Only the first field of a mixing spec may be a bare value, got {field!r} in {spec!r}")
        if arg not in parameters:
            raise _unknown(f"argument of {name!r}", arg, list(parameters))
        if arg in texts:
            raise ValueError(f"`{arg}` is given twice in the mixing spec {spec!r}")
        texts[arg] = text
    return cls, texts


def leaves_open(spec: str, parameter: str) -> bool:
    """
    :param spec: a mixing spec (``discounted-ucb``, ``discounted-ucb:0.9``, ``buffer``, ...)
    :param parameter: an argument name (``gamma``)
    :return: whether the strategy the spec names takes ``parameter`` and the spec does not set it (False for
        ``buffer``, ``balanced-replay`` and a spec that does not parse)
    """
    if not isinstance(spec, str):
        return False
    try:
        cls, texts = _strategy_arguments(spec, *_split_spec(spec))
    except ValueError:
        return False
    return parameter in _strategy_parameters(cls) and parameter not in texts
