"""
Policy expansion (PEX): the composite of a frozen offline policy and a new online policy, and its choice rule.

Paper: "Policy Expansion for Bridging Offline-to-Online Reinforcement Learning", Zhang et al. 2023,
https://arxiv.org/abs/2302.00935. Reference implementation: Haichao-Zhang/PEX (``pex/algorithms/pex.py``), on IQL.
The ROAD paper combines it with CQL and ROAD in Appendix G.
"""

from collections.abc import Callable

import torch as th
from torch import nn

__all__ = ["PEX_BACKUPS", "PolicyExpansion"]

#: the actions at ``s'`` that a PEX model's TD target can take (``CQL(pex_backup=...)``)
PEX_BACKUPS = ("composite", "new")

#: ``q_function(observations (B, ...), actions (B, 2, A)) -> (B, 2)``: the critic's value of both proposals
QFunction = Callable[[th.Tensor, th.Tensor], th.Tensor]


class PolicyExpansion(nn.Module):
    """
    The policy set of PEX: the offline policy, frozen after pre-training, and the new policy that learns online.

    It exists from the expansion on (:meth:`expand`): the trained actor's weights move into :attr:`offline_actor`
    (frozen: no gradient, no optimizer) and the actor itself is re-initialised, so that the new policy starts afresh,
    as in the reference code (it loads the offline policy from a checkpoint and builds a new one). Then, at every
    environment step (:meth:`act`):

    1. both policies propose an action: the offline policy its deterministic one (as the reference code's
       ``policy_offline.act(deterministic=True)``), the new policy a sample (its mean when evaluating);
    2. the critic scores both, ``Q(s, a) = min_i Q_i(s, a)`` (the reference's ``critic.min``);
    3. the new policy's action is taken with probability ``softmax(inv_temperature * [Q(s, a_off), Q(s, a_new)])[1]``
       when acting to learn, and when its Q-value is the larger one when evaluating (greedy in the choice; the
       reference keeps a 10% chance of a sampled choice there).

    How it trains (set in :class:`~sb3_road.cql.CQL` with ``policy_expansion=True``): the new policy is the
    algorithm's actor and is trained by the backbone's own actor loss (CQL / Cal-QL: SAC's
    ``alpha * log pi - Q``), and the critic is trained, as always, on the replay buffer, whose online part is what
    the composite policy did. Where this departs from the IQL-based original: IQL's critic bootstraps from a state
    value ``V(s')`` fitted by expectile regression, so its target needs no policy; a SAC-style backup needs an
    ``a' ~ pi(s')``. With ``pex_backup="composite"`` (the default) that is the composite policy's: the target is
    the expectation of the two proposals' Q-values under the choice probabilities (:meth:`backup_value`), so the
    critic evaluates the policy that acts. With ``pex_backup="new"`` it is the new policy's alone: right after the
    expansion that policy is untrained, the conservative regulariser pushes its actions' values down, and the
    target follows them (on HalfCheetah random with CQL, Q on the data fell from -9 to -128 in 10,000 online steps
    while returns stayed near 0). The CQL regulariser's policy samples are the new policy's in both. The reference
    also trains the new policy by advantage-weighted regression towards the composite's actions; here it follows
    the critic's gradient, as SAC does.

    :param offline_actor: an actor of the same architecture as the learning one; it holds the offline policy's
        weights from :meth:`expand` on (or from the loaded parameters of a saved model)
    :param inv_temperature: inverse temperature of the choice (paper: 10)
    """

    def __init__(self, offline_actor: nn.Module, inv_temperature: float = 10.0) -> None:
        super().__init__()
        inv_temperature = float(inv_temperature)
        if not inv_temperature >= 0.0:
            raise ValueError(f"pex_inv_temperature must be >= 0, got {inv_temperature}.")
        self.offline_actor = offline_actor
        self.offline_actor.requires_grad_(False)
        self.inv_temperature = inv_temperature
        #: choices made while acting to learn since the last :meth:`pop_new_policy_share`
        self.n_choices = 0
        self.n_new_choices = 0

    @th.no_grad()
    def expand(self, actor: nn.Module, fresh_actor: nn.Module) -> None:
        """
        Freeze the offline policy and start the new one.

        :param actor: the learning actor, trained offline so far; it becomes the new policy
        :param fresh_actor: a newly initialised actor of the same architecture, whose weights the new policy takes
        """
        self.offline_actor.load_state_dict(actor.state_dict())
        actor.load_state_dict(fresh_actor.state_dict())

    def choice_probabilities(self, q_values: th.Tensor) -> th.Tensor:
        """
        :param q_values: ``[Q(s, a_offline), Q(s, a_new)]``, shape (B, 2)
        :return: the probabilities of taking each action, ``softmax(inv_temperature * q_values)``, shape (B, 2)
        """
        return th.softmax(self.inv_temperature * q_values, dim=-1)

    @th.no_grad()
    def act(self, observations: th.Tensor, actor: nn.Module, q_function: QFunction, deterministic: bool) -> th.Tensor:
        """
        The composite policy's action.

        :param observations: a batch of observations
        :param actor: the new policy (``actor(obs, deterministic)`` returns actions)
        :param q_function: the critic, as ``q_function(obs, actions (B, 2, A)) -> (B, 2)``
        :param deterministic: evaluate (the new policy's mean, greedy choice) instead of acting to learn
        :return: the chosen actions, shape (B, A)
        """
        offline_actions = self.offline_actor(observations, deterministic=True)
        new_actions = actor(observations, deterministic=deterministic)
        q_values = q_function(observations, th.stack([offline_actions, new_actions], dim=1)).float()
        if deterministic:
            take_new = q_values[:, 1] > q_values[:, 0]
        else:
            take_new = th.bernoulli(self.choice_probabilities(q_values)[:, 1]).bool()
            self.n_choices += int(take_new.numel())
            self.n_new_choices += int(take_new.sum())
        return th.where(take_new.unsqueeze(1), new_actions, offline_actions)

    @th.no_grad()
    def backup_value(
        self, next_observations: th.Tensor, new_q: th.Tensor, q_function: QFunction, new_value: th.Tensor | None = None
    ) -> th.Tensor:
        """
        The composite policy's value at ``s'`` for a TD target: ``p_off * Q(s', a_off') + p_new * V_new``, with
        ``[p_off, p_new] = softmax(inv_temperature * [Q(s', a_off'), Q(s', a_new')])``, the probabilities with which
        the composite would take each proposal there (as :meth:`act` does when acting to learn).

        :param next_observations: the batch's next observations
        :param new_q: ``Q(s', a_new')`` of the new policy's proposal (the backbone's own target Q), shape (B,)
        :param q_function: the critic to score the offline policy's proposal with (the target critic), as
            ``q_function(obs, actions (B, K, A)) -> (B, K)``
        :param new_value: what the new proposal is worth in the target, if not ``new_q`` (``new_q - alpha * log pi``
            with an entropy backup); the choice itself goes by ``new_q``
        :return: the value, shape (B,)
        """
        offline_actions = self.offline_actor(next_observations, deterministic=True)
        offline_q = q_function(next_observations, offline_actions.unsqueeze(1)).float().reshape(-1)
        new_q = new_q.float().reshape(-1)
        p_new = self.choice_probabilities(th.stack([offline_q, new_q], dim=1))[:, 1]
        value = new_q if new_value is None else new_value.float().reshape(-1)
        return (1.0 - p_new) * offline_q + p_new * value

    def pop_new_policy_share(self) -> float | None:
        """:return: the share of choices that took the new policy's action since the last call (None if none)"""
        if self.n_choices == 0:
            return None
        share = self.n_new_choices / self.n_choices
        self.n_choices = self.n_new_choices = 0
        return share
