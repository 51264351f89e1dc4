import collections
import math
from typing import Any, ClassVar, TypeVar

import torch as th
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.noise import ActionNoise
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule
from stable_baselines3.common.utils import FloatSchedule, configure_logger, polyak_update, update_learning_rate
from stable_baselines3.sac import SAC

from sb3_road.common.allocator import keep_freed_memory
from sb3_road.common.buffers import MixedReplayBuffer
from sb3_road.common.policy_expansion import PEX_BACKUPS, PolicyExpansion
from sb3_road.common.precision import flushing_denormals, resolve_precision
from sb3_road.common.progress import describe
from sb3_road.common.progress import progress_bar as make_progress_bar
from sb3_road.cql.policies import CQLActor, CQLPolicy, MlpPolicy

SelfCQL = TypeVar("SelfCQL", bound="CQL")


class CQL(SAC):
    """
    Conservative Q-Learning (CQL) on top of SAC.

    Paper: "Conservative Q-Learning for Offline Reinforcement Learning", Kumar et al. 2020,
    https://arxiv.org/abs/2006.04779. The update follows the CQL(H) variant of the reference
    implementations young-geng/JaxCQL and nakamotoo/Cal-QL (``conservative_sac.py``): the regulariser
    is a log-sum-exp over ``cql_n_actions`` uniform random actions and policy actions sampled at
    ``s`` and at ``s'``, all scored at ``s``, minus the Q-value of the dataset action.

    Offline pre-training is :meth:`pretrain`; ``learn()`` then fine-tunes online. With a
    :class:`~sb3_road.common.buffers.MixedReplayBuffer` (the default), each online batch mixes the
    offline dataset and the online data by the buffer's ``offline_fraction``.

    :param policy: the policy model (``"MlpPolicy"`` or a :class:`CQLPolicy` subclass)
    :param env: the environment
    :param learning_rate: SB3's base learning rate, used where one of the two below is None
    :param actor_learning_rate: learning rate of the actor and of the entropy coefficient (paper: 1e-4, as JaxCQL's
        alpha); None uses ``learning_rate``
    :param critic_learning_rate: learning rate of the critics and of the Lagrange multiplier (paper: 3e-4);
        None uses ``learning_rate``
    :param buffer_size: size of the online replay buffer
    :param learning_starts: environment steps before online training starts (SB3 acts randomly before it,
        so fine-tuning usually keeps 0)
    :param batch_size: minibatch size
    :param tau: soft update coefficient of the target critics
    :param gamma: discount factor
    :param train_freq: update the model every ``train_freq`` steps, or ``(n, "episode")`` every n episodes. The
        default ``(1, "episode")`` with ``gradient_steps=-1`` is the Cal-QL authors' online loop: collect one whole
        episode, then take one gradient step per step collected (see docs/core.md)
    :param gradient_steps: gradient steps per rollout (-1: as many as environment steps)
    :param action_noise: action noise for exploration
    :param replay_buffer_class: replay buffer class; defaults to :class:`MixedReplayBuffer`
    :param replay_buffer_kwargs: keyword arguments of the buffer (for the default: ``dataset`` and ``offline_fraction``);
        ``gamma``, ``reward_scale`` and ``reward_bias`` are passed to a MixedReplayBuffer from this algorithm
    :param ent_coef: entropy coefficient (``"auto"`` to learn it, as in the reference implementations)
    :param target_update_interval: target network update interval in gradient steps
    :param target_entropy: target entropy of the learned entropy coefficient
    :param cql_n_actions: number of sampled actions of each kind in the regulariser
    :param cql_importance_sample: importance-weight the sampled actions by their densities (CQL(H) with IS)
    :param cql_temp: temperature of the log-sum-exp
    :param cql_min_q_weight: weight of the regulariser (alpha in the CQL paper)
    :param cql_lagrange: learn the regulariser's multiplier (alpha') by dual gradient descent
    :param cql_target_action_gap: target gap of the Lagrange variant
    :param cql_max_target_backup: TD target from the best of ``cql_n_actions`` next actions
    :param backup_entropy: subtract the entropy term in the TD target (off in the reference implementations)
    :param cql_clip_diff_min: lower clip of the regulariser's per-sample difference
    :param cql_clip_diff_max: upper clip of the regulariser's per-sample difference
    :param reward_scale: multiplies every reward, offline and online
    :param reward_bias: added to every scaled reward, offline and online
    :param offline_steps: offline gradient steps that ``learn()`` runs first (if not done yet), so that a plain
        ``learn(n)`` (rl-zoo3's) does pre-training then fine-tuning
    :param precision: ``"auto"`` (bf16 critic where the hardware has native bf16), ``"fp32"`` or ``"bf16"``;
        master weights, the output layer and all losses stay fp32
    :param flush_denormal: on CPU, flush subnormal floats to zero during the gradient steps
        (:func:`~sb3_road.common.precision.flushing_denormals`): the regulariser's log-sum-exp makes such numbers as
        training goes on, and x86 CPUs compute on them many times slower (``benchmarks/denormals.py``); no value
        above 1.2e-38 changes. The calling thread's previous mode is restored after each ``train()``
    :param policy_expansion: PEX (Zhang et al. 2023, :class:`~sb3_road.common.policy_expansion.PolicyExpansion`):
        when online learning starts, freeze the pre-trained policy, add a new one (freshly initialised) that the
        actor loss trains, and act with the two composed by the critic's Q-values
    :param pex_inv_temperature: inverse temperature of PEX's choice between the two policies' actions (paper: 10)
    :param pex_backup: the action at ``s'`` of PEX's TD target: ``"composite"`` (the two proposals weighted by the
        composite's choice probabilities, :meth:`~sb3_road.common.policy_expansion.PolicyExpansion.backup_value`) or
        ``"new"`` (the new policy's alone, as without PEX)
    :param stats_window_size: window size for the rollout logging
    :param tensorboard_log: the log location for tensorboard
    :param policy_kwargs: keyword arguments of the policy (``net_arch``, ``orthogonal_init``, ``log_std_bounds``, ...)
    :param verbose: verbosity level
    :param seed: random seed
    :param device: device
    :param _init_setup_model: whether or not to build the network at the creation of the instance
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"MlpPolicy": MlpPolicy}
    policy: CQLPolicy
    actor: CQLActor

    def __init__(
        self,
        policy: str | type[CQLPolicy],
        env: GymEnv | str,
        learning_rate: float | Schedule = 3e-4,
        actor_learning_rate: float | Schedule | None = 1e-4,
        critic_learning_rate: float | Schedule | None = 3e-4,
        buffer_size: int = 1_000_000,
        learning_starts: int = 0,
        batch_size: int = 256,
        tau: float = 0.005,
        gamma: float = 0.99,
        train_freq: int | tuple[int, str] = (1, "episode"),
        gradient_steps: int = -1,
        action_noise: ActionNoise | None = None,
        replay_buffer_class: type[ReplayBuffer] | None = None,
        replay_buffer_kwargs: dict[str, Any] | None = None,
        ent_coef: str | float = "auto",
        target_update_interval: int = 1,
        target_entropy: str | float = "auto",
        cql_n_actions: int = 10,
        cql_importance_sample: bool = True,
        cql_temp: float = 1.0,
        cql_min_q_weight: float = 5.0,
        cql_lagrange: bool = False,
        cql_target_action_gap: float = 0.8,
        cql_max_target_backup: bool = False,
        backup_entropy: bool = False,
        cql_clip_diff_min: float = -math.inf,
        cql_clip_diff_max: float = math.inf,
        reward_scale: float = 1.0,
        reward_bias: float = 0.0,
        offline_steps: int = 0,
        precision: str = "auto",
        flush_denormal: bool = True,
        policy_expansion: bool = False,
        pex_inv_temperature: float = 10.0,
        pex_backup: str = "composite",
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        _init_setup_model: bool = True,
    ):
        if cql_n_actions < 1:
            raise ValueError(f"cql_n_actions must be at least 1, got {cql_n_actions}.")
        if cql_temp <= 0:
            raise ValueError(f"cql_temp must be positive, got {cql_temp}.")
        if cql_clip_diff_min > cql_clip_diff_max:
            raise ValueError(f"cql_clip_diff_min ({cql_clip_diff_min}) exceeds cql_clip_diff_max ({cql_clip_diff_max}).")
        if offline_steps < 0:
            raise ValueError(f"offline_steps must be >= 0, got {offline_steps}.")
        if not pex_inv_temperature >= 0:
            raise ValueError(f"pex_inv_temperature must be >= 0, got {pex_inv_temperature}.")
        if pex_backup not in PEX_BACKUPS:
            raise ValueError(f"pex_backup must be one of {', '.join(PEX_BACKUPS)}, got {pex_backup!r}.")
        super().__init__(
            policy,
            env,
            learning_rate=learning_rate,
            buffer_size=buffer_size,
            learning_starts=learning_starts,
            batch_size=batch_size,
            tau=tau,
            gamma=gamma,
            train_freq=train_freq,
            gradient_steps=gradient_steps,
            action_noise=action_noise,
            replay_buffer_class=MixedReplayBuffer if replay_buffer_class is None else replay_buffer_class,
            replay_buffer_kwargs=replay_buffer_kwargs,
            ent_coef=ent_coef,
            target_update_interval=target_update_interval,
            target_entropy=target_entropy,
            stats_window_size=stats_window_size,
            tensorboard_log=tensorboard_log,
            policy_kwargs=policy_kwargs,
            verbose=verbose,
            seed=seed,
            device=device,
            _init_setup_model=False,
        )
        self.actor_learning_rate = actor_learning_rate
        self.critic_learning_rate = critic_learning_rate
        self.cql_n_actions = cql_n_actions
        self.cql_importance_sample = cql_importance_sample
        self.cql_temp = cql_temp
        self.cql_min_q_weight = cql_min_q_weight
        self.cql_lagrange = cql_lagrange
        self.cql_target_action_gap = cql_target_action_gap
        self.cql_max_target_backup = cql_max_target_backup
        self.backup_entropy = backup_entropy
        self.cql_clip_diff_min = cql_clip_diff_min
        self.cql_clip_diff_max = cql_clip_diff_max
        self.reward_scale = reward_scale
        self.reward_bias = reward_bias
        self.offline_steps = offline_steps
        self.precision = precision
        self.flush_denormal = bool(flush_denormal)
        self.policy_expansion = bool(policy_expansion)
        self.pex_inv_temperature = float(pex_inv_temperature)
        self.pex_backup = str(pex_backup)
        self._pex_expanded = False
        self.log_alpha_prime: th.Tensor | None = None
        self.alpha_prime_optimizer: th.optim.Adam | None = None
        self._n_offline_updates = 0
        if _init_setup_model:
            self._setup_model()

    # ------------------------------------------------------------------ set-up
    def _setup_model(self) -> None:
        if self.replay_buffer_class is not None and issubclass(self.replay_buffer_class, MixedReplayBuffer):
            # the buffer's returns and rewards follow the algorithm's discount and reward transform
            self.replay_buffer_kwargs = {
                **self.replay_buffer_kwargs,
                "gamma": self.gamma,
                "reward_scale": self.reward_scale,
                "reward_bias": self.reward_bias,
            }
        elif self.reward_scale != 1.0 or self.reward_bias != 0.0:
            raise ValueError("reward_scale and reward_bias need replay_buffer_class=MixedReplayBuffer, which applies them.")
        super()._setup_model()
        self.actor_lr_schedule = FloatSchedule(
            self.learning_rate if self.actor_learning_rate is None else self.actor_learning_rate
        )
        self.critic_lr_schedule = FloatSchedule(
            self.learning_rate if self.critic_learning_rate is None else self.critic_learning_rate
        )
        if self.cql_lagrange:
            # log(alpha') starts at 1.0, as JaxCQL's and Cal-QL's Scalar(1.0)
            self.log_alpha_prime = th.ones(1, device=self.device, requires_grad=True)
            self.alpha_prime_optimizer = th.optim.Adam([self.log_alpha_prime], lr=self.critic_lr_schedule(1))
        use_bf16 = resolve_precision(self.precision, self.device)
        if self.device.type == "cpu":
            # the step's activations are freed and reallocated every step: keep that memory mapped (no page faults)
            keep_freed_memory()
        self.critic.use_bf16 = use_bf16
        self.critic_target.use_bf16 = use_bf16
        if self.policy_expansion and self._pex_expanded:
            # a saved model that had expanded: the frozen offline policy's weights are among the loaded parameters
            self.policy.expansion = PolicyExpansion(self.policy.make_actor(), self.pex_inv_temperature)

    def _min_target_q_values(self, observations: th.Tensor, actions: th.Tensor) -> th.Tensor:
        return self.critic_target.q_values(observations, actions).min(dim=0).values

    def _expand_policy(self) -> None:
        """
        PEX, once, when online learning starts: freeze the pre-trained policy and start a new one. Until then the
        policy has no expansion, so a model pre-trained with or without ``policy_expansion`` has the same parameters.
        """
        if self._pex_expanded:
            raise ValueError("The policy set is already expanded; PEX freezes the offline policy once.")
        expansion = PolicyExpansion(self.policy.make_actor(), self.pex_inv_temperature)
        expansion.expand(self.actor, self.policy.make_actor())
        self.policy.expansion = expansion
        self._pex_expanded = True
        # the Adam moments were the offline policy's
        self.actor.optimizer.state = collections.defaultdict(dict)

    def _update_learning_rates(self) -> None:
        progress = self._current_progress_remaining
        actor_lr, critic_lr = self.actor_lr_schedule(progress), self.critic_lr_schedule(progress)
        update_learning_rate(self.actor.optimizer, actor_lr)
        update_learning_rate(self.critic.optimizer, critic_lr)
        if self.ent_coef_optimizer is not None:
            update_learning_rate(self.ent_coef_optimizer, actor_lr)
        if self.alpha_prime_optimizer is not None:
            update_learning_rate(self.alpha_prime_optimizer, critic_lr)
        self.logger.record("train/actor_learning_rate", actor_lr)
        self.logger.record("train/critic_learning_rate", critic_lr)

    # ------------------------------------------------------------------ the update
    def _bound_policy_q_values(self, q_policy: th.Tensor, mc_returns: th.Tensor | None) -> tuple[th.Tensor, th.Tensor | None]:
        """
        Hook for Cal-QL: CQL leaves the Q-values of the policy-sampled actions as they are.

        :param q_policy: Q-values of the policy actions sampled at s and s', shape (n_critics, B, 2 * n)
        :param mc_returns: Monte-Carlo returns-to-go of the batch, shape (B, 1)
        :return: the (possibly bounded) Q-values, and the share of them that the bound raised (None here)
        """
        return q_policy, None

    def _conservative_penalty(
        self, q_values: th.Tensor, log_pi_current: th.Tensor, log_pi_next: th.Tensor, mc_returns: th.Tensor | None
    ) -> tuple[th.Tensor, th.Tensor, th.Tensor | None]:
        """
        The CQL regulariser ``logsumexp(Q(s, a_sampled)) - Q(s, a_data)``, per critic.

        :param q_values: Q-values at s of [data action | n random | n policy at s | n policy at s'],
            shape (n_critics, B, 1 + 3n)
        :param log_pi_current: log-probabilities of the policy actions sampled at s, shape (B, n)
        :param log_pi_next: log-probabilities of the policy actions sampled at s', shape (B, n)
        :param mc_returns: returns-to-go (B, 1), for Cal-QL's bound
        :return: the clipped difference averaged over the batch (n_critics,), the log-sum-exp term (n_critics, B),
            and the share of policy Q-values the Cal-QL bound raised (or None)
        """
        n = self.cql_n_actions
        q_data = q_values[:, :, 0]
        q_random = q_values[:, :, 1 : 1 + n]
        q_policy, bound_rate = self._bound_policy_q_values(q_values[:, :, 1 + n :], mc_returns)
        if self.cql_importance_sample:
            random_log_density = -self.action_space.shape[0] * math.log(2.0)  # type: ignore[index]  # uniform on [-1, 1]^A
            log_pi = th.cat([log_pi_current, log_pi_next], dim=1)
            sampled = th.cat([q_random - random_log_density, q_policy - log_pi], dim=2)
        else:
            sampled = th.cat([q_random, q_data.unsqueeze(-1), q_policy], dim=2)
        q_ood = th.logsumexp(sampled / self.cql_temp, dim=2) * self.cql_temp
        difference = th.clamp(q_ood - q_data, self.cql_clip_diff_min, self.cql_clip_diff_max).mean(dim=1)
        return difference, q_ood, bound_rate

    def train(self, gradient_steps: int, batch_size: int = 64) -> None:
        with flushing_denormals(self.flush_denormal and self.device.type == "cpu"):
            self._gradient_steps(gradient_steps, batch_size)

    def _gradient_steps(self, gradient_steps: int, batch_size: int) -> None:
        self.policy.set_training_mode(True)
        self._update_learning_rates()
        n = self.cql_n_actions
        metrics: dict[str, list[th.Tensor]] = {}

        def record(name: str, value: th.Tensor) -> None:
            metrics.setdefault(name, []).append(value.detach())

        for _ in range(gradient_steps):
            replay_data = self.replay_buffer.sample(batch_size, env=self._vec_normalize_env)  # type: ignore[union-attr]
            obs, next_obs = replay_data.observations, replay_data.next_observations
            mc_returns = getattr(replay_data, "mc_returns", None)
            discounts = replay_data.discounts if replay_data.discounts is not None else self.gamma

            # policy at s (with gradient, for the actor and entropy losses) and at s' (without)
            mean, log_std, _ = self.actor.get_action_dist_params(obs)
            actions_pi, log_prob = self.actor.sample_from_params(mean, log_std)
            with th.no_grad():
                next_mean, next_log_std, _ = self.actor.get_action_dist_params(next_obs)

            # entropy coefficient
            if self.ent_coef_optimizer is not None and self.log_ent_coef is not None:
                ent_coef = th.exp(self.log_ent_coef.detach())
                ent_coef_loss = -(self.log_ent_coef * (log_prob + self.target_entropy).detach()).mean()
                record("ent_coef_loss", ent_coef_loss)
                self.ent_coef_optimizer.zero_grad()
                ent_coef_loss.backward()
                self.ent_coef_optimizer.step()
            else:
                ent_coef = self.ent_coef_tensor
            record("ent_coef", ent_coef)

            with th.no_grad():
                # TD target
                if self.cql_max_target_backup:
                    next_actions, next_log_prob = self.actor.sample_from_params(next_mean, next_log_std, n)
                    target_q = self.critic_target.q_values(next_obs, next_actions).min(dim=0).values
                    target_q, best = target_q.max(dim=1)
                    next_log_prob = next_log_prob.gather(1, best.unsqueeze(1)).squeeze(1)
                else:
                    next_actions, next_log_prob = self.actor.sample_from_params(next_mean, next_log_std)
                    target_q = self.critic_target.q_values(next_obs, next_actions).min(dim=0).values
                target_q, next_log_prob = target_q.reshape(-1), next_log_prob.reshape(-1)
                expansion = self.policy.expansion
                if expansion is not None and self.pex_backup == "composite":
                    new_value = target_q - ent_coef * next_log_prob if self.backup_entropy else None
                    target_q = expansion.backup_value(next_obs, target_q, self._min_target_q_values, new_value)
                elif self.backup_entropy:
                    target_q = target_q - ent_coef * next_log_prob
                td_target = replay_data.rewards.squeeze(1) + (1 - replay_data.dones.squeeze(1)) * discounts * target_q.view(-1)

                # the actions scored by the regulariser, written into one tensor (no concatenation copies):
                # [dataset action | n uniform | n policy at s | n policy at s']
                scored = th.empty((batch_size, 1 + 3 * n, mean.shape[1]), device=self.device)
                scored[:, 0] = replay_data.actions
                scored[:, 1 : 1 + n].uniform_(-1.0, 1.0)
                _, log_pi_current = self.actor.sample_from_params(
                    mean.detach(), log_std.detach(), n, out=scored[:, 1 + n : 1 + 2 * n]
                )
                _, log_pi_next = self.actor.sample_from_params(next_mean, next_log_std, n, out=scored[:, 1 + 2 * n :])

            q_values = self.critic.q_values(obs, scored)
            q_data = q_values[:, :, 0]
            td_loss = (q_data - td_target.unsqueeze(0)).square().mean(dim=1).sum()
            difference, q_ood, bound_rate = self._conservative_penalty(q_values, log_pi_current, log_pi_next, mc_returns)
            if self.cql_lagrange:
                assert self.log_alpha_prime is not None and self.alpha_prime_optimizer is not None
                alpha_prime = th.clamp(self.log_alpha_prime.exp(), 0.0, 1e6)
                gap = difference - self.cql_target_action_gap
                cql_loss = (alpha_prime.detach() * self.cql_min_q_weight * gap).sum()
                alpha_prime_loss = -(alpha_prime * self.cql_min_q_weight * gap.detach()).mean()
                self.alpha_prime_optimizer.zero_grad()
                alpha_prime_loss.backward()
                self.alpha_prime_optimizer.step()
                record("alpha_prime_loss", alpha_prime_loss)
            else:
                alpha_prime = q_values.new_ones(1)
                cql_loss = (self.cql_min_q_weight * difference).sum()
            critic_loss = td_loss + cql_loss
            self.critic.optimizer.zero_grad()
            critic_loss.backward()
            self.critic.optimizer.step()

            # actor: the critics' weights need no gradient here
            self.critic.requires_grad_(False)
            q_pi = self.critic.q_values(obs, actions_pi).min(dim=0).values
            self.critic.requires_grad_(True)
            actor_loss = (ent_coef * log_prob - q_pi).mean()
            self.actor.optimizer.zero_grad()
            actor_loss.backward()
            self.actor.optimizer.step()

            self._n_updates += 1
            if self._n_updates % self.target_update_interval == 0:
                polyak_update(self.critic.parameters(), self.critic_target.parameters(), self.tau)

            record("critic_loss", critic_loss)
            record("td_loss", td_loss)
            record("cql_loss", cql_loss)
            record("cql_difference", difference.mean())
            record("actor_loss", actor_loss)
            record("q_data", q_data.mean())
            record("q_ood", q_ood.mean())
            record("q_pi", q_pi.mean())
            record("td_target", td_target.mean())
            record("alpha_prime", alpha_prime.squeeze())
            if bound_rate is not None:
                record("calql_bound_rate", bound_rate)
            if mc_returns is not None:
                finite = th.isfinite(mc_returns)
                record("mc_return", th.where(finite, mc_returns, 0.0).sum() / finite.sum().clamp(min=1))

        # one host synchronisation per train() call, not one per gradient step
        names = list(metrics)
        means = th.stack([th.stack(metrics[name]).float().mean() for name in names]).tolist() if names else []
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        for name, value in zip(names, means):
            self.logger.record(f"train/{name}", value)

    # ------------------------------------------------------------------ offline pre-training
    def pretrain(self: SelfCQL, gradient_steps: int, progress_bar: bool = False, log_interval: int = 1000) -> SelfCQL:
        """
        Train on the offline dataset alone (offline pre-training). Works before any ``learn()``.

        :param gradient_steps: number of gradient steps
        :param progress_bar: show a progress bar
        :param log_interval: dump the logs every this many gradient steps
        :return: this model
        """
        if gradient_steps < 0:
            raise ValueError(f"gradient_steps must be >= 0, got {gradient_steps}.")
        if log_interval < 1:
            raise ValueError(f"log_interval must be >= 1, got {log_interval}.")
        buffer = self.replay_buffer
        if not isinstance(buffer, MixedReplayBuffer):
            raise ValueError(
                "pretrain() needs offline data: use replay_buffer_class=MixedReplayBuffer with "
                "replay_buffer_kwargs=dict(dataset=...)."
            )
        if buffer.offline_size == 0:
            raise ValueError("pretrain() needs offline data, but the buffer's dataset is missing: call set_dataset().")
        venv = self._vec_normalize_env
        if venv is not None and venv.norm_obs and self.num_timesteps == 0 and venv.obs_rms.count < 1:
            # the statistics would be unfitted (mean 0, var 1, then clipping): fit them to the offline data
            venv.obs_rms.update(buffer.dataset.observations)  # type: ignore[union-attr]
        if not self._custom_logger:
            # one logger for both phases, so that pre-training and fine-tuning share a log folder
            self.set_logger(configure_logger(self.verbose, self.tensorboard_log, self.__class__.__name__, True))
        bar = None
        if progress_bar:
            bar = make_progress_bar(gradient_steps, describe("offline pre-training", 1.0))
        done = 0
        with buffer.offline_only():
            while done < gradient_steps:
                chunk = min(log_interval - self._n_offline_updates % log_interval, gradient_steps - done)
                self.train(gradient_steps=chunk, batch_size=self.batch_size)
                done += chunk
                self._n_offline_updates += chunk
                if bar is not None:
                    bar.update(chunk)
                if self._n_offline_updates % log_interval == 0 or done == gradient_steps:
                    self.logger.record("time/offline_gradient_steps", self._n_offline_updates)
                    self.logger.dump(step=self._n_offline_updates)
        if bar is not None:
            bar.close()
        return self

    def _setup_learn(
        self,
        total_timesteps: int,
        callback: MaybeCallback = None,
        reset_num_timesteps: bool = True,
        tb_log_name: str = "run",
        progress_bar: bool = False,
    ):
        resets_env = reset_num_timesteps or self._last_obs is None
        result = super()._setup_learn(total_timesteps, callback, reset_num_timesteps, tb_log_name, progress_bar)
        if resets_env and isinstance(self.replay_buffer, MixedReplayBuffer):
            self.replay_buffer.abandon_episodes()
        return result

    def learn(
        self: SelfCQL,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 4,
        tb_log_name: str = "CQL",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfCQL:
        if self._n_offline_updates < self.offline_steps:
            self.pretrain(self.offline_steps - self._n_offline_updates, progress_bar=progress_bar)
        if self.policy_expansion and not self._pex_expanded:
            self._expand_policy()
        return super().learn(
            total_timesteps=total_timesteps,
            callback=callback,
            log_interval=log_interval,
            tb_log_name=tb_log_name,
            reset_num_timesteps=reset_num_timesteps,
            progress_bar=progress_bar,
        )

    def _on_step(self) -> None:
        super()._on_step()
        if self.policy.expansion is not None:
            share = self.policy.expansion.pop_new_policy_share()
            if share is not None:
                self.logger.record_mean("pex/new_policy_share", share)

    # ------------------------------------------------------------------ saving
    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "actor_lr_schedule", "critic_lr_schedule"]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        state_dicts, variables = super()._get_torch_save_params()
        if self.alpha_prime_optimizer is not None:
            state_dicts.append("alpha_prime_optimizer")
            variables.append("log_alpha_prime")
        return state_dicts, variables


__all__ = ["CQL"]
