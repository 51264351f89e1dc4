from typing import TypeVar

import torch as th
from stable_baselines3.common.type_aliases import MaybeCallback

from sb3_road.common.buffers import MixedReplayBuffer
from sb3_road.cql.cql import CQL

SelfCalQL = TypeVar("SelfCalQL", bound="CalQL")


class CalQL(CQL):
    """
    Calibrated Q-Learning (Cal-QL): CQL whose regulariser does not push the Q-values of policy actions
    below a reference value, the Monte-Carlo return-to-go of the behaviour that collected the data.

    Paper: "Cal-QL: Calibrated Offline RL Pre-Training for Efficient Online Fine-Tuning", Nakamoto et al. 2023,
    https://arxiv.org/abs/2303.05479. Reference implementation: nakamotoo/Cal-QL. The one difference from
    :class:`~sb3_road.cql.CQL` is :meth:`_bound_policy_q_values`: in the regulariser, the Q-values of the
    actions sampled from the policy at s and at s' become ``max(Q, mc_return)`` before their log-probabilities
    are subtracted; the uniform random actions are not bounded.

    As in the authors' code, the calibration stays on during online fine-tuning: the
    :class:`~sb3_road.common.buffers.MixedReplayBuffer` gives each online transition its return-to-go when its
    episode ends; until then the transition's ``mc_returns`` is ``-inf`` and no bound applies to it.

    Takes the same parameters as :class:`~sb3_road.cql.CQL`, and needs a MixedReplayBuffer.
    """

    def _setup_model(self) -> None:
        if self.replay_buffer_class is None or not issubclass(self.replay_buffer_class, MixedReplayBuffer):
            raise ValueError(
                "CalQL needs Monte-Carlo returns from replay_buffer_class=MixedReplayBuffer, got "
                f"{getattr(self.replay_buffer_class, '__name__', self.replay_buffer_class)}."
            )
        venv = self._vec_normalize_env
        if venv is not None and venv.norm_reward:
            raise ValueError(
                "CalQL with VecNormalize(norm_reward=True) would bound normalised Q-values by unnormalised Monte-Carlo "
                "returns; use norm_reward=False (reward_scale / reward_bias rescale rewards consistently)."
            )
        super()._setup_model()

    def _bound_policy_q_values(self, q_policy: th.Tensor, mc_returns: th.Tensor | None) -> tuple[th.Tensor, th.Tensor | None]:
        assert mc_returns is not None
        lower_bound = mc_returns.view(1, -1, 1)
        bound_rate = (q_policy < lower_bound).float().mean()
        return th.maximum(q_policy, lower_bound), bound_rate

    def learn(
        self: SelfCalQL,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 4,
        tb_log_name: str = "CalQL",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfCalQL:
        return super().learn(total_timesteps, callback, log_interval, tb_log_name, reset_num_timesteps, progress_bar)


__all__ = ["CalQL"]
