"""Policies of CQL and Cal-QL: SAC's actor with sampling helpers, and both critics as one batched ensemble."""

import itertools
import math
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import BaseModel
from stable_baselines3.common.preprocessing import get_action_dim
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor, FlattenExtractor
from stable_baselines3.common.type_aliases import PyTorchObs, Schedule
from stable_baselines3.sac.policies import Actor, SACPolicy
from torch import nn

from sb3_road.common.policy_expansion import PolicyExpansion
from sb3_road.common.precision import flush_denormal_enabled

LOG_2 = math.log(2.0)


def tanh_log_abs_det_jacobian(pre_tanh: th.Tensor) -> th.Tensor:
    """
    ``log(1 - tanh(x)^2)`` computed stably as ``2 * (log 2 - x - softplus(-2x))``.

    :param pre_tanh: the Gaussian sample before squashing
    :return: the log-determinant term, elementwise
    """
    return 2.0 * (LOG_2 - pre_tanh - nn.functional.softplus(-2.0 * pre_tanh))


def _linear_pointwise_op() -> Any | None:
    """oneDNN's fused linear (``mkldnn::_linear_pointwise``: matmul with bias and ReLU in one kernel), or None."""
    try:
        if not th.backends.mkldnn.is_available():
            return None
        op = th.ops.mkldnn._linear_pointwise
        x, weight, bias = th.ones(3, 4), th.ones(2, 4), th.zeros(2)
        # the op must agree with a plain matmul, for both dtypes the critic uses
        for dtype in (th.float32, th.bfloat16):
            out = op(x.to(dtype), weight.to(dtype), bias.to(dtype), "relu", [], "")
            if not th.equal(out.float(), th.full((3, 2), 4.0)):
                return None
            residual = op.binary(x.to(dtype), -out, weight.to(dtype), bias.to(dtype), "add")
            if not th.equal(residual.float(), th.zeros(3, 2)):
                return None
        return op
    except (AttributeError, RuntimeError, NotImplementedError):
        return None


_LINEAR_POINTWISE: Any | None = None
_LINEAR_POINTWISE_CHECKED = False


def fused_cpu_kernels_available() -> bool:
    """Whether this PyTorch build has oneDNN's fused linear kernels (checked once, on first use)."""
    global _LINEAR_POINTWISE, _LINEAR_POINTWISE_CHECKED
    if not _LINEAR_POINTWISE_CHECKED:
        _LINEAR_POINTWISE = _linear_pointwise_op()
        _LINEAR_POINTWISE_CHECKED = True
    return _LINEAR_POINTWISE is not None


def split_bf16(weight: th.Tensor) -> th.Tensor:
    """
    An fp32 ``(..., H, 1)`` weight as two bf16 columns ``(..., H, 2)``, high and low part (their sum is the weight to
    about 2^-17).
    """
    high = weight.to(th.bfloat16)
    return th.cat([high, (weight - high.float()).to(th.bfloat16)], dim=-1)


def _output_layer(hidden: th.Tensor, weight_parts: th.Tensor) -> th.Tensor:
    """
    ``hidden @ weight`` as fp32 of shape (N,), for a hidden layer of shape (N, H).

    fp32 hidden: ``weight_parts`` is the (H, 1) weight. bf16 hidden: ``weight_parts`` is :func:`split_bf16`'s
    (H, 2) pair, and the result stays exact to about 2^-17 of |Q| although each kernel writes bf16: a first pass
    gives the rounded products, a second pass the rounding residual, computed in the kernel's fp32 accumulator
    (its ``binary add`` post-op subtracts the first result before the final rounding).
    """
    op = _LINEAR_POINTWISE
    first = op(hidden, weight_parts.T, None, "none", [], "")
    if hidden.dtype == th.float32:
        return first.squeeze(1)
    residual = op.binary(hidden, first.neg(), weight_parts.T, None, "add")
    return (first.float() + residual.float()).sum(dim=1)


_MEMBER_POOL: ThreadPoolExecutor | None = None


def _map_members(function: Callable[[int], Any], n_members: int, parallel: bool) -> list[Any]:
    """``[function(0), ..., function(n - 1)]``, on two threads when ``parallel`` (oneDNN's kernels release the GIL)."""
    global _MEMBER_POOL
    if not parallel or n_members < 2:
        return [function(member) for member in range(n_members)]
    if _MEMBER_POOL is None:
        _MEMBER_POOL = ThreadPoolExecutor(max_workers=2, thread_name_prefix="sb3_road-critic")
    # grad mode is thread-local: the pool's threads run with the caller's (off inside an autograd Function). The
    # OpenMP thread count is per thread too, and a pool thread does not reliably follow the caller's (measured: one
    # of two kept 2 after torch.set_num_threads(1)): each task sets one thread, the caller's count in this mode
    grad_enabled = th.is_grad_enabled()
    # so is the flushing of subnormal numbers (CQL.flush_denormal): the caller's, in each task
    flush = flush_denormal_enabled()

    def run(member: int) -> Any:
        th.set_num_threads(1)
        th.set_flush_denormal(flush)
        with th.set_grad_enabled(grad_enabled):
            return function(member)

    return list(_MEMBER_POOL.map(run, range(n_members)))


def _relu_backward_(grad: th.Tensor, output: th.Tensor) -> th.Tensor:
    """ReLU's backward in place: zero ``grad`` where the ReLU's ``output`` is 0 (no new (B * K, H) tensor)."""
    return th.ops.aten.threshold_backward.grad_input(grad, output, 0, grad_input=grad)


class _FusedEnsembleMLP(th.autograd.Function):
    """
    The critics' MLP for K actions per state on CPU, forward and backward written out with oneDNN kernels.

    Each layer is one fused matmul + bias + ReLU kernel per critic (autograd's version costs a bias broadcast
    copy, a separate ReLU and, under autocast, bf16/fp32 copies of the activations). The first layer takes
    ``[state | action | 1]`` rows (the 1 for the bias), built in the compute dtype (a small copy, far cheaper
    than adding a broadcast state part to the (B * K, H) activations and summing its gradient back). In bf16,
    the output layer stays exact to about 2^-17 of |Q| without an fp32 copy of the last hidden layer (see
    :func:`_output_layer`). Gradients are returned in fp32, for the fp32 master weights. The actions get no
    gradient.
    """

    @staticmethod
    def forward(  # type: ignore[override]
        ctx, features, actions, obs_weight, action_weight, input_bias, out_weight, out_bias, dtype, parallel, n_hidden, *params
    ):
        op = _LINEAR_POINTWISE
        weights, biases = params[:n_hidden], params[n_hidden:]
        batch, n_actions = actions.shape[:2]
        obs_dim = features.shape[1]
        rows = batch * n_actions
        # rows [state | action | 1]: the trailing 1 carries the first layer's bias, whose gradient then comes out of
        # the weight-gradient matmul (no separate sum over the B * K rows)
        action_end = obs_dim + actions.shape[2]
        inputs = th.empty((batch, n_actions, action_end + 1), dtype=dtype, device=features.device)
        inputs[:, :, :obs_dim] = features.unsqueeze(1)
        inputs[:, :, obs_dim:action_end] = actions
        inputs[:, :, action_end] = 1.0
        inputs = inputs.view(rows, -1)
        first_weight = th.cat([obs_weight, action_weight, input_bias], dim=1).to(dtype)
        weights_c = [weight.to(dtype) for weight in weights]
        biases_c = [bias.to(dtype) for bias in biases]
        out_parts = out_weight if dtype == th.float32 else split_bf16(out_weight)
        n_critics = obs_weight.shape[0]

        def member_forward(member: int) -> tuple[th.Tensor, list[th.Tensor]]:
            hidden = op(inputs, first_weight[member].T, None, "relu", [], "")
            hiddens = [hidden]
            for weight, bias in zip(weights_c, biases_c, strict=True):
                hidden = op(hidden, weight[member].T, bias[member, 0], "relu", [], "")
                hiddens.append(hidden)
            return _output_layer(hidden, out_parts[member]) + out_bias[member, 0, 0], hiddens

        results = _map_members(member_forward, n_critics, parallel)
        q_values = [q for q, _ in results]
        saved = [hidden for _, hiddens in results for hidden in hiddens]
        ctx.parallel = parallel
        ctx.dtype = dtype
        ctx.shape = (n_critics, batch, n_actions, obs_dim, n_hidden)
        ctx.save_for_backward(inputs, obs_weight, out_weight, *weights_c, *saved)
        return th.stack(q_values).view(n_critics, batch, n_actions)

    @staticmethod
    def backward(ctx, grad_q):  # type: ignore[override]
        op = _LINEAR_POINTWISE
        n_critics, batch, n_actions, obs_dim, n_hidden = ctx.shape
        dtype = ctx.dtype
        inputs, obs_weight, out_weight, *rest = ctx.saved_tensors
        weights_c, saved = rest[:n_hidden], rest[n_hidden:]
        layers = n_hidden + 1
        rows = batch * n_actions
        width = obs_weight.shape[2]
        grad_q = grad_q.reshape(n_critics, rows, 1)
        out_weight_c = out_weight.to(dtype)
        grad_first = grad_q.new_empty(n_critics, inputs.shape[1], width)
        grad_out_weight = th.empty_like(out_weight)
        grad_weights = [grad_q.new_empty(weight.shape) for weight in weights_c]
        grad_biases = [grad_q.new_empty(n_critics, 1, weight.shape[2]) for weight in weights_c]
        grad_out_bias = grad_q.sum(dim=1, keepdim=True)

        def member_backward(member: int) -> th.Tensor | None:
            hiddens = saved[member * layers : (member + 1) * layers]
            grad = grad_q[member].to(dtype)
            grad_out_weight[member] = (hiddens[-1].T @ grad).float()
            grad_hidden = grad @ out_weight_c[member].T
            for index in range(n_hidden - 1, -1, -1):
                grad_pre = _relu_backward_(grad_hidden, hiddens[index + 1])
                grad_weights[index][member] = (hiddens[index].T @ grad_pre).float()
                grad_biases[index][member, 0] = grad_pre.sum(dim=0)  # accumulates in fp32 (dtype= would copy first)
                grad_hidden = op(grad_pre, weights_c[index][member], None, "none", [], "")
            grad_pre = _relu_backward_(grad_hidden, hiddens[0])
            grad_first[member] = (inputs.T @ grad_pre).float()
            if not ctx.needs_input_grad[0]:
                return None
            return grad_pre.view(batch, n_actions, width).sum(dim=1).float() @ obs_weight[member].T

        per_member = _map_members(member_backward, n_critics, ctx.parallel)
        grad_features = None if per_member[0] is None else th.stack(per_member).sum(dim=0)
        grad_obs_weight, grad_action_weight = grad_first[:, :obs_dim], grad_first[:, obs_dim:-1]
        grad_input_bias = grad_first[:, -1:]
        return (
            grad_features,
            None,
            grad_obs_weight,
            grad_action_weight,
            grad_input_bias,
            grad_out_weight,
            grad_out_bias,
            None,
            None,
            None,
            *grad_weights,
            *grad_biases,
        )


class CQLActor(Actor):
    """
    SAC's squashed-Gaussian actor, with configurable log-std bounds and batched sampling of
    several actions per state (the sampled actions of the CQL regulariser).

    :param log_std_bounds: the log standard deviation is clamped to this range
    :param orthogonal_init: orthogonal initialisation (gain sqrt(2) for hidden layers, 1e-2 for the heads)
    :param log_std_offset: added to the log-std head's output before the clamp. The default -1 is the reference
        implementations' ``log_std_offset`` (JaxCQL, nakamotoo/Cal-QL): a fresh policy starts with a standard
        deviation of about exp(-1) = 0.37 before the tanh, instead of about 1
    """

    def __init__(
        self,
        *args,
        log_std_bounds: tuple[float, float] = (-20.0, 2.0),
        orthogonal_init: bool = False,
        log_std_offset: float = -1.0,
        **kwargs,
    ):
        super().__init__(*args, **kwargs)
        if self.use_sde:
            raise ValueError("CQL and Cal-QL do not support use_sde=True; leave it False.")
        low, high = log_std_bounds
        if not low < high:
            raise ValueError(f"log_std_bounds must be (low, high) with low < high, got {log_std_bounds}.")
        self.log_std_bounds = (float(low), float(high))
        self.log_std_offset = float(log_std_offset)
        self.orthogonal_init = orthogonal_init
        if orthogonal_init:
            for module in self.latent_pi:
                if isinstance(module, nn.Linear):
                    nn.init.orthogonal_(module.weight, gain=math.sqrt(2.0))
                    nn.init.zeros_(module.bias)
            for head in (self.mu, self.log_std):
                nn.init.orthogonal_(head.weight, gain=1e-2)
                nn.init.zeros_(head.bias)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(
            log_std_bounds=self.log_std_bounds, orthogonal_init=self.orthogonal_init, log_std_offset=self.log_std_offset
        )
        return data

    def get_action_dist_params(self, obs: PyTorchObs) -> tuple[th.Tensor, th.Tensor, dict[str, th.Tensor]]:
        features = self.extract_features(obs, self.features_extractor)
        latent_pi = self.latent_pi(features)
        log_std = th.clamp(self.log_std(latent_pi) + self.log_std_offset, *self.log_std_bounds)  # type: ignore[operator]
        return self.mu(latent_pi), log_std, {}

    @staticmethod
    def sample_from_params(
        mean: th.Tensor, log_std: th.Tensor, n_actions: int | None = None, out: th.Tensor | None = None
    ) -> tuple[th.Tensor, th.Tensor]:
        """
        Reparameterised squashed-Gaussian samples and their log-probabilities.

        :param mean: Gaussian means, shape (B, A)
        :param log_std: Gaussian log standard deviations, shape (B, A)
        :param n_actions: draw this many actions per state (shape (B, n, A)); None for one (shape (B, A))
        :param out: optional tensor of the actions' shape to write the actions into
        :return: actions in [-1, 1] and their log-probabilities (shape (B,) or (B, n))
        """
        if n_actions is not None:
            mean, log_std = mean.unsqueeze(1), log_std.unsqueeze(1)
            noise = th.randn((mean.shape[0], n_actions, mean.shape[-1]), device=mean.device, dtype=mean.dtype)
        else:
            noise = th.randn_like(mean)
        pre_tanh = mean + log_std.exp() * noise
        actions = th.tanh(pre_tanh, out=out) if out is not None else th.tanh(pre_tanh)
        gaussian_log_prob = -0.5 * noise.square() - log_std - 0.5 * math.log(2.0 * math.pi)
        log_prob = (gaussian_log_prob - tanh_log_abs_det_jacobian(pre_tanh)).sum(dim=-1)
        return actions, log_prob


class EnsembleCritic(BaseModel):
    """
    ``n_critics`` Q-networks evaluated as one batched network.

    The weights of all critics are stacked, so each layer is one batched matmul. The first layer is
    split into a state part and an action part: when several actions are scored at the same state
    (CQL's sampled actions), the state part is computed once per state and broadcast, instead of
    repeating the state for every action. The output layer runs in fp32 even when the hidden
    layers run in bf16, to keep the precision of large Q-values.

    :param observation_space: observation space
    :param action_space: action space
    :param net_arch: hidden layer sizes
    :param features_extractor: network to extract features
    :param features_dim: number of features
    :param activation_fn: activation function
    :param normalize_images: whether to divide images by 255
    :param n_critics: number of critics
    :param share_features_extractor: whether the features extractor is shared with the actor
    :param orthogonal_init: orthogonal initialisation (gain sqrt(2) for hidden layers, 1e-2 for the output)
    """

    features_extractor: BaseFeaturesExtractor

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        net_arch: list[int],
        features_extractor: BaseFeaturesExtractor,
        features_dim: int,
        activation_fn: type[nn.Module] = nn.ReLU,
        normalize_images: bool = True,
        n_critics: int = 2,
        share_features_extractor: bool = False,
        orthogonal_init: bool = False,
    ):
        super().__init__(
            observation_space, action_space, features_extractor=features_extractor, normalize_images=normalize_images
        )
        if len(net_arch) == 0:
            raise ValueError("EnsembleCritic needs at least one hidden layer in net_arch['qf'].")
        action_dim = get_action_dim(self.action_space)
        self.share_features_extractor = share_features_extractor
        self.n_critics = n_critics
        self.net_arch = list(net_arch)
        self.activation = activation_fn()
        self.orthogonal_init = orthogonal_init
        self.use_bf16 = False
        # oneDNN's fused kernels for the many-action calls on CPU (see _FusedEnsembleMLP); False: plain autograd
        self.fused_kernels = True
        # opt-in: with one torch thread, the fused path runs the critics on two threads (see docs/speed.md)
        self.parallel_members = False
        sizes = [*net_arch, 1]
        self.obs_weight = nn.Parameter(th.empty(n_critics, features_dim, sizes[0]))
        self.action_weight = nn.Parameter(th.empty(n_critics, action_dim, sizes[0]))
        self.input_bias = nn.Parameter(th.empty(n_critics, 1, sizes[0]))
        self.weights = nn.ParameterList(nn.Parameter(th.empty(n_critics, i, o)) for i, o in itertools.pairwise(sizes))
        self.biases = nn.ParameterList(nn.Parameter(th.empty(n_critics, 1, o)) for o in sizes[1:])
        self._init_weights(features_dim + action_dim)

    def _init_weights(self, input_dim: int) -> None:
        with th.no_grad():
            if self.orthogonal_init:
                for member in range(self.n_critics):
                    first = th.empty(self.obs_weight.shape[2], input_dim)
                    nn.init.orthogonal_(first, gain=math.sqrt(2.0))
                    self.obs_weight[member].copy_(first[:, : self.obs_weight.shape[1]].T)
                    self.action_weight[member].copy_(first[:, self.obs_weight.shape[1] :].T)
                    for index, weight in enumerate(self.weights):
                        gain = 1e-2 if index == len(self.weights) - 1 else math.sqrt(2.0)
                        block = th.empty(weight.shape[2], weight.shape[1])
                        nn.init.orthogonal_(block, gain=gain)
                        weight[member].copy_(block.T)
                for bias in [self.input_bias, *self.biases]:
                    bias.zero_()
            else:
                # the distribution of nn.Linear's default initialisation, per member and layer
                bound = 1.0 / math.sqrt(input_dim)
                for tensor in (self.obs_weight, self.action_weight, self.input_bias):
                    tensor.uniform_(-bound, bound)
                for weight, bias in zip(self.weights, self.biases):
                    bound = 1.0 / math.sqrt(weight.shape[1])
                    weight.uniform_(-bound, bound)
                    bias.uniform_(-bound, bound)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(
            net_arch=self.net_arch,
            n_critics=self.n_critics,
            share_features_extractor=self.share_features_extractor,
            orthogonal_init=self.orthogonal_init,
        )
        return data

    def q_values(self, obs: PyTorchObs, actions: th.Tensor) -> th.Tensor:
        """
        Q-values of every critic.

        :param obs: observations, batch of B
        :param actions: actions, shape (B, A), or (B, K, A) for K actions per state
        :return: fp32 Q-values of shape (n_critics, B) or (n_critics, B, K)
        """
        with th.set_grad_enabled(th.is_grad_enabled() and not self.share_features_extractor):
            features = self.extract_features(obs, self.features_extractor)
        batch = features.shape[0]
        if actions.dim() == 3 and self._can_fuse(features, actions):
            return _FusedEnsembleMLP.apply(
                features,
                actions,
                self.obs_weight,
                self.action_weight,
                self.input_bias,
                self.weights[-1],
                self.biases[-1],
                th.bfloat16 if self.use_bf16 else th.float32,
                self.parallel_members and th.get_num_threads() == 1,
                len(self.weights) - 1,
                *self.weights[:-1],
                *self.biases[:-1],
            )
        with th.autocast(device_type=features.device.type, dtype=th.bfloat16, enabled=self.use_bf16):
            state_part = th.baddbmm(self.input_bias, features.unsqueeze(0).expand(self.n_critics, -1, -1), self.obs_weight)
            if actions.dim() == 2:
                hidden = self.activation(state_part + th.matmul(actions, self.action_weight))
            else:
                n_actions = actions.shape[1]
                action_part = th.matmul(actions.reshape(batch * n_actions, -1), self.action_weight)
                hidden = self.activation(state_part.unsqueeze(2) + action_part.view(self.n_critics, batch, n_actions, -1))
                hidden = hidden.view(self.n_critics, batch * n_actions, -1)
            for weight, bias in zip(self.weights[:-1], self.biases[:-1]):
                hidden = self.activation(th.baddbmm(bias, hidden, weight))
        q_values = th.baddbmm(self.biases[-1], hidden.float(), self.weights[-1]).squeeze(-1)
        return q_values.view(self.n_critics, batch, *actions.shape[1:-1])

    def _can_fuse(self, features: th.Tensor, actions: th.Tensor) -> bool:
        """Whether :class:`_FusedEnsembleMLP` computes this call: CPU, ReLU, fp32 inputs, no gradient to the actions."""
        return (
            self.fused_kernels
            and features.device.type == "cpu"
            and features.dtype == th.float32
            and actions.dtype == th.float32
            and not actions.requires_grad
            and type(self.activation) is nn.ReLU
            and fused_cpu_kernels_available()
        )

    def forward(self, obs: PyTorchObs, actions: th.Tensor) -> tuple[th.Tensor, ...]:
        """
        SB3's critic interface: one (B, 1) tensor per critic.

        :param obs: observations
        :param actions: actions, shape (B, A)
        :return: a tuple of Q-values
        """
        return tuple(self.q_values(obs, actions).unsqueeze(-1).unbind(0))

    def q1_forward(self, obs: PyTorchObs, actions: th.Tensor) -> th.Tensor:
        return self.q_values(obs, actions)[0].unsqueeze(-1)


def fused_adam_available() -> bool:
    """Whether this PyTorch has a fused Adam for CPU parameters (PyTorch 2.4 and newer)."""
    try:
        th.optim.Adam([nn.Parameter(th.zeros(1))], fused=True)
    except (TypeError, RuntimeError, ValueError):
        return False
    return True


class CQLPolicy(SACPolicy):
    """
    Policy of CQL and Cal-QL: SAC's policy with :class:`CQLActor` and :class:`EnsembleCritic`.

    The defaults follow the paper's Table 1: policy 256-256, Q-function 256-256-256-256.

    :param observation_space: observation space
    :param action_space: action space
    :param lr_schedule: learning rate schedule (the algorithm sets the actor's and critic's own rates)
    :param net_arch: network sizes, a list for both or ``dict(pi=[...], qf=[...])``
    :param activation_fn: activation function
    :param features_extractor_class: features extractor
    :param features_extractor_kwargs: its keyword arguments
    :param normalize_images: whether to divide images by 255
    :param optimizer_class: optimizer class
    :param optimizer_kwargs: optimizer keyword arguments; None with Adam: ``dict(fused=True)`` where PyTorch has a
        fused Adam (one kernel per parameter instead of several; about 3x faster on CPU for the critics)
    :param n_critics: number of critics
    :param share_features_extractor: share the features extractor between actor and critic
    :param orthogonal_init: orthogonal initialisation of actor and critics
    :param log_std_bounds: clamp range of the actor's log standard deviation
    :param log_std_offset: added to the actor's log-std output (-1: the reference implementations' initial std 0.37)
    :param use_sde: not supported (SB3's algorithms pass it; must be False)
    """

    actor: CQLActor
    critic: EnsembleCritic
    critic_target: EnsembleCritic

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        lr_schedule: Schedule,
        net_arch: list[int] | dict[str, list[int]] | None = None,
        activation_fn: type[nn.Module] = nn.ReLU,
        features_extractor_class: type[BaseFeaturesExtractor] = FlattenExtractor,
        features_extractor_kwargs: dict[str, Any] | None = None,
        normalize_images: bool = True,
        optimizer_class: type[th.optim.Optimizer] = th.optim.Adam,
        optimizer_kwargs: dict[str, Any] | None = None,
        n_critics: int = 2,
        share_features_extractor: bool = False,
        orthogonal_init: bool = False,
        log_std_bounds: tuple[float, float] = (-20.0, 2.0),
        log_std_offset: float = -1.0,
        use_sde: bool = False,
    ):
        if use_sde:
            raise ValueError("CQL and Cal-QL do not support use_sde=True; leave it False.")
        if net_arch is None:
            net_arch = dict(pi=[256, 256], qf=[256, 256, 256, 256])
        if optimizer_kwargs is None and optimizer_class is th.optim.Adam and fused_adam_available():
            optimizer_kwargs = dict(fused=True)
        self.orthogonal_init = orthogonal_init
        self.log_std_bounds = tuple(log_std_bounds)
        self.log_std_offset = float(log_std_offset)
        super().__init__(
            observation_space,
            action_space,
            lr_schedule,
            net_arch=net_arch,
            activation_fn=activation_fn,
            features_extractor_class=features_extractor_class,
            features_extractor_kwargs=features_extractor_kwargs,
            normalize_images=normalize_images,
            optimizer_class=optimizer_class,
            optimizer_kwargs=optimizer_kwargs,
            n_critics=n_critics,
            share_features_extractor=share_features_extractor,
        )
        #: PEX's policy set (set by CQL with ``policy_expansion=True`` when online learning starts); None: the actor acts
        self.expansion: PolicyExpansion | None = None

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        for key in ("use_sde", "log_std_init", "use_expln", "clip_mean"):
            data.pop(key, None)
        data.update(
            orthogonal_init=self.orthogonal_init, log_std_bounds=self.log_std_bounds, log_std_offset=self.log_std_offset
        )
        return data

    def make_actor(self, features_extractor: BaseFeaturesExtractor | None = None) -> CQLActor:
        actor_kwargs = self._update_features_extractor(self.actor_kwargs, features_extractor)
        return CQLActor(
            **actor_kwargs,
            log_std_bounds=self.log_std_bounds,
            orthogonal_init=self.orthogonal_init,
            log_std_offset=self.log_std_offset,
        ).to(self.device)

    def make_critic(self, features_extractor: BaseFeaturesExtractor | None = None) -> EnsembleCritic:  # type: ignore[override]
        critic_kwargs = self._update_features_extractor(self.critic_kwargs, features_extractor)
        return EnsembleCritic(**critic_kwargs, orthogonal_init=self.orthogonal_init).to(self.device)

    def _predict(self, observation: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        if self.expansion is not None:
            # PEX: the offline and the new policy both propose, the critic's Q-values choose
            return self.expansion.act(observation, self.actor, self._min_q_values, deterministic)
        return self.actor(observation, deterministic)

    def _min_q_values(self, observation: PyTorchObs, actions: th.Tensor) -> th.Tensor:
        return self.critic.q_values(observation, actions).min(dim=0).values


MlpPolicy = CQLPolicy


__all__ = ["CQLActor", "CQLPolicy", "EnsembleCritic", "MlpPolicy"]
