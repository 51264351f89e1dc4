"""
Guards that stop a run that has gone wrong, with a message that says what, where and what to do.

- :class:`NonFiniteGuard` reads the values the algorithm logged (``train/critic_loss``, ``train/q_data``, ...)
  and raises :class:`DivergenceError` on a NaN or an infinity, or on a Q-value statistic above ``max_q``. As a
  logger output (an SB3 ``KVWriter``) it sees every dumped row (every ``log_interval`` gradient steps offline);
  online, :meth:`NonFiniteGuard.check` is also called on the logger's pending values after each ``train()``. It
  reads numbers already on the host (CQL and Cal-QL average each ``train()`` call's statistics with one host
  synchronisation), so it adds no host sync to the gradient step.
- :func:`check_finite_parameters` looks at every weight, once per checkpoint, so that a checkpoint never holds a
  diverged model.
"""

import math
from typing import Any

import torch as th
from stable_baselines3.common.logger import KVWriter

__all__ = ["Q_KEYS", "DivergenceError", "NonFiniteGuard", "TrainingStopped", "check_finite_parameters"]

#: The logged statistics that ``max_q`` bounds (CQL and Cal-QL log them).
Q_KEYS = ("train/q_data", "train/q_pi", "train/q_ood", "train/td_target")


class TrainingStopped(RuntimeError):
    """A run stopped on purpose by a guard (divergence, a failing environment, a full disk)."""


class DivergenceError(TrainingStopped):
    """
    A logged statistic is not finite, or above ``max_q``.

    :param key: the logged name (``train/critic_loss``)
    :param value: its value
    :param step: the logger's step (offline gradient steps while pre-training, environment steps online)
    :param reason: what is wrong with it
    """

    def __init__(self, key: str, value: float, step: int, reason: str) -> None:
        self.key, self.value, self.step = key, value, step
        super().__init__(f"{key} = {value} at step {step} ({reason})")


class NonFiniteGuard(KVWriter):
    """
    Stop training when a logged training statistic is NaN or infinite, or a Q-value statistic exceeds ``max_q``.

    :param max_q: bound on the absolute value of :data:`Q_KEYS` (None: no bound)
    :param prefixes: which logged names are checked
    """

    def __init__(self, max_q: float | None = None, prefixes: tuple[str, ...] = ("train/",)) -> None:
        if max_q is not None and not (isinstance(max_q, (int, float)) and math.isfinite(max_q) and max_q > 0):
            raise ValueError(f"max_q must be a positive number, got {max_q!r}.")
        self.max_q = None if max_q is None else float(max_q)
        self.prefixes = prefixes

    def write(self, key_values: dict[str, Any], key_excluded: dict[str, tuple[str, ...]], step: int = 0) -> None:
        self.check(key_values, step)

    def check(self, key_values: dict[str, Any], step: int) -> None:
        """
        :param key_values: logged values (a dumped row, or the logger's values not yet dumped)
        :param step: the step to name in the message
        :raises DivergenceError: on the first bad value
        """
        for key, value in key_values.items():
            if not key.startswith(self.prefixes) or isinstance(value, bool):
                continue
            if isinstance(value, th.Tensor) and value.numel() == 1:
                value = value.item()
            if not isinstance(value, (int, float)):
                continue
            if not math.isfinite(value):
                raise DivergenceError(key, value, step, "not finite: training diverged")
            if self.max_q is not None and key in Q_KEYS and abs(value) > self.max_q:
                raise DivergenceError(key, value, step, f"above --max-q {self.max_q:g}")

    def close(self) -> None:
        pass


def check_finite_parameters(model: Any) -> None:
    """
    :param model: an SB3 algorithm
    :raises DivergenceError: when a weight of its policy is NaN or infinite
    """
    for name, parameter in model.policy.named_parameters():
        if not bool(th.isfinite(parameter).all()):
            raise DivergenceError(f"weights {name}", math.nan, int(model.num_timesteps), "not finite: training diverged")
