"""The fast paths of the critic compute what the plain autograd path computes (issue 6: learning must not change)."""

import numpy as np
import pytest
import torch as th

from sb3_road import CQL, CalQL
from sb3_road.common.precision import resolve_precision
from sb3_road.cql.policies import fused_cpu_kernels_available

needs_fused = pytest.mark.skipif(not fused_cpu_kernels_available(), reason="this PyTorch build has no oneDNN fused linear")


def _model(cls, env, dataset, precision="fp32", net_arch=(32, 32), **kwargs):
    return cls(
        "MlpPolicy",
        env,
        replay_buffer_kwargs=dict(dataset=dataset),
        policy_kwargs=dict(net_arch=list(net_arch)),
        precision=precision,
        seed=0,
        device="cpu",
        **kwargs,
    )


def _inputs(batch=16, n_actions=7, seed=0):
    rng = np.random.default_rng(seed)
    obs = th.as_tensor(rng.standard_normal((batch, 2)).astype(np.float32))
    actions = th.as_tensor(rng.uniform(-1, 1, (batch, n_actions, 2)).astype(np.float32))
    return obs, actions


def _q_and_grads(critic, obs, actions, fused: bool, bf16: bool):
    critic.fused_kernels, critic.use_bf16 = fused, bf16
    critic.zero_grad()
    q = critic.q_values(obs, actions)
    # a loss that weighs every Q-value differently, so that every gradient path is exercised
    weights = th.linspace(-1.0, 2.0, q.numel()).view_as(q)
    (q * weights).sum().backward()
    return q.detach().clone(), [p.grad.clone() for p in critic.parameters()]


@needs_fused
@pytest.mark.parametrize("net_arch", [(16,), (32, 32), (8, 16, 8)])
def test_fused_fp32_path_equals_autograd(point_env, point_dataset, net_arch):
    critic = _model(CQL, point_env, point_dataset, net_arch=net_arch).critic
    obs, actions = _inputs()
    q_plain, grads_plain = _q_and_grads(critic, obs, actions, fused=False, bf16=False)
    q_fused, grads_fused = _q_and_grads(critic, obs, actions, fused=True, bf16=False)
    np.testing.assert_allclose(q_fused.numpy(), q_plain.numpy(), rtol=1e-5, atol=1e-6)
    for fused, plain in zip(grads_fused, grads_plain, strict=True):
        np.testing.assert_allclose(fused.numpy(), plain.numpy(), rtol=1e-4, atol=1e-5)


@needs_fused
def test_fused_path_gives_features_their_gradient(point_env, point_dataset):
    critic = _model(CQL, point_env, point_dataset).critic
    obs, actions = _inputs()
    grads = []
    for fused in (False, True):
        critic.fused_kernels = fused
        features = obs.clone().requires_grad_(True)
        # observations that need a gradient stand for a trainable features extractor's output
        q = critic.q_values(features, actions)
        q.sum().backward()
        grads.append(features.grad.clone())
    np.testing.assert_allclose(grads[1].numpy(), grads[0].numpy(), rtol=1e-4, atol=1e-5)


@needs_fused
def test_bf16_q_values_keep_fp32_resolution_at_large_values(point_env, point_dataset):
    # Q-values near -500, where bf16's own resolution is 2: the fused path's output stays fp32-accurate
    critic = _model(CQL, point_env, point_dataset, net_arch=(64, 64)).critic
    obs, actions = _inputs(batch=64)
    with th.no_grad():
        # the last layer alone brings Q near -500 (the bias, added in fp32 anyway, stays 0)
        critic.fused_kernels, critic.use_bf16 = False, False
        critic.biases[-1].zero_()
        critic.weights[-1].copy_(-critic.weights[-1].abs())
        critic.weights[-1].mul_(500.0 / critic.q_values(obs, actions).abs().mean())
        reference = critic.q_values(obs, actions)
        critic.fused_kernels, critic.use_bf16 = True, True
        fast = critic.q_values(obs, actions)
    assert fast.dtype == th.float32 and 400 < fast.abs().mean() < 600
    # bf16's step near 500 is 2: a bf16 output layer would put every Q on that grid
    assert (fast - fast.to(th.bfloat16).float()).abs().max() > 0.2
    # (the remaining difference to fp32 comes from the bf16 hidden layers; all weights of one sign add it up)
    assert (fast - reference).abs().max() < 0.02 * 500


@needs_fused
def test_bf16_output_layer_is_exact_to_fp32_resolution():
    from sb3_road.cql.policies import _output_layer, split_bf16

    rng = np.random.default_rng(0)
    hidden = th.as_tensor(np.maximum(rng.standard_normal((4096, 256)), 0)).to(th.bfloat16)
    weight = th.as_tensor(-np.abs(rng.standard_normal((256, 1)))).float()
    weight *= 500.0 / (hidden.double() @ weight.double()).abs().mean().float()
    exact = (hidden.double() @ weight.double()).squeeze(1)
    q = _output_layer(hidden, split_bf16(weight))
    assert q.dtype == th.float32
    # exact to ~2^-17 of |Q|, where one bf16 rounding alone is off by up to 2^-9 |Q| (~1 at 500)
    assert (q.double() - exact).abs().max() < 2e-5 * exact.abs().max()
    one_pass = (hidden @ split_bf16(weight)).float().sum(dim=1)
    assert (one_pass.double() - exact).abs().max() > 0.1


@pytest.mark.parametrize("cls", [CQL, CalQL])
def test_loss_terms_of_one_batch_agree_between_fp32_and_bf16(point_env, point_dataset, cls):
    """
    The CQL loss terms of one batch, fp32 (reference) against the bf16 fast path, same weights and same sampled
    actions. Stated tolerance: 2% of the term's scale (bf16 keeps 8 bits of mantissa in the hidden layers).
    """
    fp32 = _model(cls, point_env, point_dataset, net_arch=(64, 64), cql_n_actions=10)
    bf16 = _model(cls, point_env, point_dataset, precision="bf16", net_arch=(64, 64), cql_n_actions=10)
    bf16.critic.load_state_dict(fp32.critic.state_dict())
    rng = np.random.default_rng(1)
    n, batch = 10, 64
    obs = th.as_tensor(rng.standard_normal((batch, 2)).astype(np.float32))
    scored = th.as_tensor(rng.uniform(-1, 1, (batch, 1 + 3 * n, 2)).astype(np.float32))
    log_pi_current = th.as_tensor(rng.standard_normal((batch, n)).astype(np.float32))
    log_pi_next = th.as_tensor(rng.standard_normal((batch, n)).astype(np.float32))
    td_target = th.as_tensor(rng.standard_normal(batch).astype(np.float32))
    mc_returns = th.as_tensor(rng.standard_normal((batch, 1)).astype(np.float32))
    terms = {}
    for name, model in (("fp32", fp32), ("bf16", bf16)):
        q = model.critic.q_values(obs, scored)
        difference, q_ood, _ = model._conservative_penalty(q, log_pi_current, log_pi_next, mc_returns)
        td_loss = (q[:, :, 0] - td_target).square().mean(dim=1).sum()
        terms[name] = {"q": q, "td_loss": td_loss, "cql_difference": difference, "q_ood": q_ood}
    for key, reference in terms["fp32"].items():
        scale = reference.abs().max().item() + 1e-3
        assert (terms["bf16"][key] - reference).abs().max().item() <= 0.02 * scale, key
    # and the bf16 model did compute in bf16: its Q-values are off fp32's by far more than fp32 rounding
    assert bf16.critic.use_bf16 and not fp32.critic.use_bf16
    assert (terms["bf16"]["q"] - terms["fp32"]["q"]).abs().max().item() > 1e-4 * terms["fp32"]["q"].abs().max().item()


def _cpu_advertises_bf16() -> bool | None:
    try:
        with open("/proc/cpuinfo") as cpuinfo:
            flags = set(cpuinfo.read().split())
    except OSError:
        return None
    return bool({"amx_bf16", "avx512_bf16"} & flags)


def test_auto_precision_picks_bf16_only_on_a_cpu_with_native_bf16(point_env, point_dataset):
    native = _cpu_advertises_bf16()
    if native is None:
        pytest.skip("no /proc/cpuinfo to read the CPU's flags from")
    # the model's critic, built with "auto", runs bf16 exactly where the CPU's flags say its matmuls are bf16
    model = _model(CQL, point_env, point_dataset, precision="auto")
    assert model.critic.use_bf16 is native and model.critic_target.use_bf16 is native
    assert _model(CQL, point_env, point_dataset, precision="fp32").critic.use_bf16 is False
    assert _model(CQL, point_env, point_dataset, precision="bf16").critic.use_bf16 is True


@pytest.mark.parametrize("native", [True, False])
def test_auto_precision_follows_what_torch_reports_of_the_cpu(monkeypatch, native):
    # PyTorch's CPU feature report is the input of the decision: a CPU without AMX and AVX512-BF16 gets fp32
    monkeypatch.setattr(th.cpu, "_is_amx_tile_supported", lambda: native)
    monkeypatch.setattr(th.cpu, "_is_avx512_bf16_supported", lambda: native)
    assert resolve_precision("auto", th.device("cpu")) is native
    assert resolve_precision("fp32", th.device("cpu")) is False
    assert resolve_precision("bf16", th.device("cpu")) is True
    assert resolve_precision("auto", th.device("meta")) is False


@needs_fused
@pytest.mark.parametrize("bf16", [True, False])
def test_critics_on_two_threads_compute_the_same(point_env, point_dataset, bf16):
    critic = _model(CQL, point_env, point_dataset, net_arch=(32, 32)).critic
    obs, actions = _inputs()
    threads = th.get_num_threads()
    th.set_num_threads(1)  # the two-thread path is used with one torch thread only
    try:
        results = []
        for parallel in (False, True):
            critic.parallel_members = parallel
            results.append(_q_and_grads(critic, obs, actions, fused=True, bf16=bf16))
    finally:
        th.set_num_threads(threads)
    (q_serial, grads_serial), (q_parallel, grads_parallel) = results
    assert th.equal(q_serial, q_parallel)
    for serial, parallel in zip(grads_serial, grads_parallel, strict=True):
        assert th.equal(serial, parallel)


def test_default_adam_is_fused_where_available_and_user_kwargs_win(point_env, point_dataset):
    from sb3_road.cql.policies import fused_adam_available

    model = _model(CQL, point_env, point_dataset, train_freq=1, gradient_steps=1)
    assert model.critic.optimizer.defaults["fused"] is (True if fused_adam_available() else None)
    assert model.actor.optimizer.defaults["fused"] is (True if fused_adam_available() else None)
    before = [p.detach().clone() for p in model.critic.parameters()]
    model.learn(8)
    assert model._n_updates == 8
    # the fused optimizer stepped every critic weight
    for old, new in zip(before, model.critic.parameters(), strict=True):
        assert not th.equal(old, new.detach())
    custom = CQL(
        "MlpPolicy",
        point_env,
        replay_buffer_kwargs=dict(dataset=point_dataset),
        policy_kwargs=dict(net_arch=[32, 32], optimizer_kwargs=dict(eps=1e-5)),
        device="cpu",
    )
    assert not custom.critic.optimizer.defaults["fused"]
    assert custom.critic.optimizer.defaults["eps"] == 1e-5


def _flush_supported() -> bool:
    supported = th.set_flush_denormal(True)
    th.set_flush_denormal(False)
    return supported


needs_flush = pytest.mark.skipif(not _flush_supported(), reason="this CPU cannot flush subnormal floats (no DAZ)")
SUBNORMAL = 2.0**-140  # below fp32's smallest normal number, 2^-126


@needs_flush
def test_flushing_denormals_flushes_inside_and_restores_the_previous_mode():
    from sb3_road.common.precision import flush_denormal_enabled, flushing_denormals, subnormal_count

    values = th.tensor([SUBNORMAL, 1.0, 0.0, -SUBNORMAL, 2.0**-126])
    assert subnormal_count(values) == 2 and not flush_denormal_enabled()
    with flushing_denormals():
        assert flush_denormal_enabled()
        assert subnormal_count(values * 1.0) == 0 and (values * 1.0)[1] == 1.0
    assert not flush_denormal_enabled() and subnormal_count(values * 1.0) == 2
    with flushing_denormals(enabled=False):
        assert not flush_denormal_enabled()
    th.set_flush_denormal(True)  # a caller that flushes already keeps flushing after the block
    try:
        with flushing_denormals():
            assert flush_denormal_enabled()
        assert flush_denormal_enabled()
    finally:
        th.set_flush_denormal(False)


class _ModeRecordingBuffer:
    """A MixedReplayBuffer subclass's mixin: records at each sample() whether subnormals are flushed."""

    modes: list

    def sample(self, batch_size, env=None):
        from sb3_road.common.precision import flush_denormal_enabled

        self.modes.append(flush_denormal_enabled())
        return super().sample(batch_size, env)


@needs_flush
@pytest.mark.parametrize("flush", [True, False])
def test_gradient_steps_flush_subnormals_unless_turned_off(point_env, point_dataset, flush):
    from sb3_road import MixedReplayBuffer
    from sb3_road.common.precision import flush_denormal_enabled

    class RecordingBuffer(_ModeRecordingBuffer, MixedReplayBuffer):
        modes: list = []

    RecordingBuffer.modes = []
    model = _model(CalQL, point_env, point_dataset, replay_buffer_class=RecordingBuffer, flush_denormal=flush)
    model.pretrain(3)
    model.learn(40)  # online gradient steps too
    assert len(RecordingBuffer.modes) > 3 and set(RecordingBuffer.modes) == {flush}
    assert not flush_denormal_enabled()  # the caller's mode is back


@needs_flush
def test_critic_threads_follow_the_callers_flush_mode():
    from sb3_road.common.precision import flush_denormal_enabled, flushing_denormals
    from sb3_road.cql.policies import _map_members

    with flushing_denormals():
        assert _map_members(lambda member: flush_denormal_enabled(), 2, parallel=True) == [True, True]
    # the same pool threads, now with a caller that does not flush
    assert _map_members(lambda member: flush_denormal_enabled(), 2, parallel=True) == [False, False]
