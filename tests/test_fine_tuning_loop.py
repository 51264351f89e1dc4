"""The online fine-tuning loop of CQL / Cal-QL: by default the Cal-QL authors' one (collect a whole episode, then one
gradient step per step collected), so that the first mixed batches do not replay the first few online rows over and over."""

from collections import Counter

import numpy as np
import pytest

from sb3_road import CQL, CalQL
from tests.conftest import PointEnv

TINY = dict(net_arch=[16, 16])


def _model(cls, dataset, **kwargs):
    return cls(
        "MlpPolicy",
        PointEnv(max_steps=200),
        replay_buffer_kwargs=dict(dataset=dataset, offline_fraction=0.1),
        policy_kwargs=TINY,
        batch_size=64,
        cql_n_actions=2,
        precision="fp32",
        seed=0,
        device="cpu",
        **kwargs,
    )


def _record_batches(model, n_batches):
    """Wrap the buffer's sample() to keep the online rows (they follow the offline rows) of the first batches."""
    buffer = model.replay_buffer
    original = buffer.sample
    batches = []

    def sample(batch_size, env=None):
        data = original(batch_size, env)
        if len(batches) < n_batches:
            n_offline = round(buffer.offline_fraction * batch_size)
            rows = np.concatenate([data.observations.numpy(), data.actions.numpy()], axis=1)[n_offline:]
            batches.append((int(buffer.pos), [row.tobytes() for row in rows]))
        return data

    buffer.sample = sample
    return batches


@pytest.mark.parametrize("cls", [CQL, CalQL])
def test_default_loop_is_the_authors_one(cls, point_dataset):
    model = _model(cls, point_dataset)
    assert model.train_freq.frequency == 1 and model.train_freq.unit.value == "episode"
    assert model.gradient_steps == -1


def test_no_online_row_is_replayed_many_times_in_the_first_batches(point_dataset):
    model = _model(CalQL, point_dataset)
    batches = _record_batches(model, n_batches=5)
    model.learn(200)
    assert len(batches) == 5
    for online_rows_held, rows in batches:
        assert online_rows_held >= 100  # training started only after a whole episode was collected
        assert max(Counter(rows).values()) <= 5
    # one gradient step per environment step collected
    assert model._n_updates == model.num_timesteps


def test_step_by_step_loop_replays_the_first_rows(point_dataset):
    """The check above can fail: with train_freq=1 the first batch holds the single online row 58 times."""
    model = _model(CalQL, point_dataset, train_freq=1, gradient_steps=1)
    batches = _record_batches(model, n_batches=5)
    model.learn(20)
    online_rows_held, rows = batches[0]
    assert online_rows_held == 1 and max(Counter(rows).values()) == len(rows) == 58


@pytest.mark.parametrize("orthogonal_init", [True, False])
def test_initial_policy_std_is_the_references(orthogonal_init, point_dataset):
    """log_std_offset=-1 (JaxCQL / Cal-QL): a fresh policy's std before the tanh is about exp(-1), not about 1."""
    import torch as th

    observations = th.as_tensor(point_dataset.observations[:256])
    std = {}
    for offset in (-1.0, 0.0):
        model = CalQL(
            "MlpPolicy",
            PointEnv(),
            replay_buffer_kwargs=dict(dataset=point_dataset),
            policy_kwargs=dict(net_arch=[16, 16], orthogonal_init=orthogonal_init, log_std_offset=offset),
            seed=0,
            device="cpu",
        )
        with th.no_grad():
            _, log_std, _ = model.actor.get_action_dist_params(observations)
        std[offset] = log_std.exp().mean().item()
    default = CalQL("MlpPolicy", PointEnv(), replay_buffer_kwargs=dict(dataset=point_dataset), seed=0, device="cpu")
    assert default.actor.log_std_offset == -1.0
    assert std[-1.0] == pytest.approx(std[0.0] * np.exp(-1.0), rel=1e-5)
    if orthogonal_init:  # heads start near zero: the offset sets the std
        assert std[-1.0] == pytest.approx(np.exp(-1.0), abs=0.02)
