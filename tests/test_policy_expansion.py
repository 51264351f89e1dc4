import copy
import csv
import os

import numpy as np
import pytest
import torch as th
from stable_baselines3.common.logger import configure

from sb3_road import CQL, CalQL, ROADCallback
from sb3_road.cli import main
from sb3_road.common.policy_expansion import PolicyExpansion
from tests.conftest import POINT_ENV_ID, PointEnv, make_point_dataset

th.set_num_threads(1)


def _model(cls=CalQL, dataset=None, **kwargs):
    return cls(
        "MlpPolicy",
        PointEnv(),
        replay_buffer_kwargs=dict(dataset=make_point_dataset() if dataset is None else dataset),
        policy_expansion=True,
        batch_size=32,
        cql_n_actions=2,
        policy_kwargs=dict(net_arch=[16, 16]),
        seed=0,
        **kwargs,
    )


def _state(module):
    return {name: value.clone() for name, value in module.state_dict().items()}


def test_the_choice_probabilities_are_the_softmax_of_the_two_q_values():
    expansion = PolicyExpansion(th.nn.Linear(1, 1), inv_temperature=10.0)
    q = th.tensor([[0.0, 0.0], [0.1, 0.0], [1.0, 1.3], [-2.0, 5.0]])
    probabilities = expansion.choice_probabilities(q)
    expected_new = 1.0 / (1.0 + np.exp(-10.0 * (q[:, 1] - q[:, 0]).numpy()))
    np.testing.assert_allclose(probabilities[:, 1].numpy(), expected_new, rtol=1e-6)
    np.testing.assert_allclose(probabilities.sum(dim=1).numpy(), 1.0, rtol=1e-6)


class _ConstantActor(th.nn.Module):
    def __init__(self, action):
        super().__init__()
        self.action = th.tensor(action)

    def forward(self, observations, deterministic=False):
        return self.action.expand(len(observations), -1)


@pytest.mark.parametrize("inv_temperature", [0.0, 10.0, 1e4])
def test_the_composite_backup_weights_the_two_proposals_by_the_choice_probabilities(inv_temperature):
    expansion = PolicyExpansion(_ConstantActor([0.5]), inv_temperature=inv_temperature)
    next_observations = th.linspace(-1, 1, 7).unsqueeze(1)

    def q_function(obs, actions):  # (B, K, A) -> (B, K): depends on the state and the action
        return obs[:, :1] * 2.0 + actions.sum(dim=-1)

    offline_q = next_observations[:, 0] * 2.0 + 0.5
    new_q = th.tensor([0.3, -1.0, 2.0, 0.0, 1.1, -0.2, 0.9])
    p_new = th.sigmoid(inv_temperature * (new_q - offline_q))
    value = expansion.backup_value(next_observations, new_q, q_function)
    th.testing.assert_close(value, (1 - p_new) * offline_q + p_new * new_q)
    if inv_temperature == 0.0:
        th.testing.assert_close(value, (offline_q + new_q) / 2)
    if inv_temperature == 1e4:
        th.testing.assert_close(value, th.maximum(offline_q, new_q))
    # an entropy backup changes what the new proposal is worth, not the choice
    new_value = new_q - 0.1
    th.testing.assert_close(
        expansion.backup_value(next_observations, new_q, q_function, new_value), (1 - p_new) * offline_q + p_new * new_value
    )


@pytest.mark.parametrize("backup", ["composite", "new"])
def test_the_td_target_asks_the_offline_policy_only_with_the_composite_backup(backup):
    model = _model(cls=CQL, pex_backup=backup)
    model.pretrain(5)
    model._expand_policy()
    model.set_logger(configure(None, [""]))
    model.replay_buffer.add(  # one online row, so that fixed:0.5-style batches have online rows to draw
        np.zeros((1, 2), np.float32), np.ones((1, 2), np.float32), np.zeros((1, 2), np.float32),
        np.zeros(1, np.float32), np.zeros(1, bool), [{}],
    )  # fmt: skip
    seen = []
    hook = model.policy.expansion.offline_actor.register_forward_hook(lambda module, args, out: seen.append(args[0]))
    model.train(gradient_steps=2, batch_size=32)
    hook.remove()
    if backup == "composite":
        assert [len(observations) for observations in seen] == [32, 32]  # the batch's next observations, each step
    else:
        assert seen == []
    with pytest.raises(ValueError, match="pex_backup"):
        _model(pex_backup="offline")


@pytest.mark.parametrize("inv_temperature", [10.0, 200.0])
def test_acting_chooses_by_the_softmax_of_the_critics_q_values(inv_temperature):
    model = _model(pex_inv_temperature=inv_temperature)
    model.pretrain(20)
    model._expand_policy()
    expansion = model.policy.expansion
    expansion.inv_temperature = inv_temperature
    th.manual_seed(0)
    observations = th.rand(20_000, 2) * 2 - 0.5
    offline_actions = expansion.offline_actor(observations, deterministic=True)
    seen = []

    def q_function(obs, actions):
        q = model.policy._min_q_values(obs, actions)
        seen.append((actions.clone(), q.clone()))
        return q

    actions = expansion.act(observations, model.actor, q_function, deterministic=False)
    ((proposals, q_values),) = seen
    assert th.equal(proposals[:, 0], offline_actions)  # the offline policy proposes its deterministic action
    took_new = (actions == proposals[:, 1]).all(dim=1) & ~(actions == proposals[:, 0]).all(dim=1)
    took_offline = (actions == proposals[:, 0]).all(dim=1)
    assert bool((took_new | took_offline).all())
    p_new = th.softmax(inv_temperature * q_values.float(), dim=1)[:, 1].double().numpy()
    assert 0.02 < p_new.mean() < 0.98  # a real mixture, not one policy always
    # the count of new-policy choices, overall and within bins of the probability, is what the softmax says
    for mask in (np.ones_like(p_new, bool), p_new < 0.5, p_new >= 0.5):
        if mask.sum() < 500:
            continue
        observed = took_new.numpy()[mask].sum()
        expected = p_new[mask].sum()
        assert abs(observed - expected) < 4 * np.sqrt((p_new[mask] * (1 - p_new[mask])).sum()) + 1
    assert expansion.pop_new_policy_share() == pytest.approx(took_new.float().mean().item())
    # evaluation: both deterministic, the higher Q-value wins
    with th.no_grad():
        few = observations[:500]
        greedy = model.policy._predict(few, deterministic=True)
        mean_offline = expansion.offline_actor(few, deterministic=True)
        mean_new = model.actor(few, deterministic=True)
        q_pair = model.policy._min_q_values(few, th.stack([mean_offline, mean_new], dim=1))
    expected = th.where((q_pair[:, 1] > q_pair[:, 0]).unsqueeze(1), mean_new, mean_offline)
    assert th.equal(greedy, expected)


@pytest.mark.parametrize("cls", [CQL, CalQL])
def test_the_offline_policy_stays_frozen_and_the_new_one_learns(cls):
    model = _model(cls)
    model.pretrain(20)
    pretrained = _state(model.actor)
    assert model.actor.optimizer.state  # Adam's moments of the offline policy
    model._expand_policy()
    # the new policy starts afresh: new weights, no Adam moments of the offline policy
    weights = [name for name in pretrained if name.endswith("weight")]
    assert all(not th.equal(model.actor.state_dict()[name], pretrained[name]) for name in weights)
    assert not model.actor.optimizer.state
    model.learn(60)
    expansion = model.policy.expansion
    assert model._pex_expanded and expansion is not None
    for name, value in expansion.offline_actor.state_dict().items():
        assert th.equal(value, pretrained[name]), name
    assert not any(parameter.requires_grad for parameter in expansion.offline_actor.parameters())
    optimised = {id(p) for group in model.actor.optimizer.param_groups for p in group["params"]}
    optimised |= {id(p) for group in model.critic.optimizer.param_groups for p in group["params"]}
    assert not optimised & {id(p) for p in expansion.offline_actor.parameters()}
    # the new policy started afresh and was trained
    assert any(not th.equal(value, pretrained[name]) for name, value in model.actor.state_dict().items())
    with pytest.raises(ValueError, match="already expanded"):
        model._expand_policy()


def test_roads_callback_works_unchanged_with_pex(tmp_path):
    model = _model()
    model.set_logger(configure(str(tmp_path), ["csv"]))
    model.pretrain(10)
    road = ROADCallback(seed=0, update_every_steps=20, reward="return")
    model.learn(100, callback=road, log_interval=1)
    assert [step for step, _, _ in road.history] == [20, 40, 60, 80, 100]
    assert model.replay_buffer.offline_fraction == road.mixing_ratio
    with open(tmp_path / "progress.csv", newline="") as file:
        rows = list(csv.DictReader(file))
    shares = [float(row["pex/new_policy_share"]) for row in rows if row.get("pex/new_policy_share")]
    assert shares and all(0.0 <= share <= 1.0 for share in shares)
    assert any(row.get("road/mixing_ratio") for row in rows)


def test_save_load_keeps_the_expanded_policy_set(tmp_path):
    dataset_path = str(tmp_path / "point.npz")
    make_point_dataset().to_npz(dataset_path)
    model = _model(dataset=dataset_path, pex_inv_temperature=3.0)
    model.pretrain(10)
    model.learn(30)
    model.save(tmp_path / "model.zip")
    loaded = CalQL.load(tmp_path / "model.zip", env=PointEnv())
    assert loaded.policy_expansion and loaded._pex_expanded and loaded.policy.expansion is not None
    assert loaded.policy.expansion.inv_temperature == 3.0
    for name, value in model.policy.expansion.offline_actor.state_dict().items():
        assert th.equal(loaded.policy.expansion.offline_actor.state_dict()[name], value), name
    observations = np.random.default_rng(0).uniform(-1, 1, (50, 2)).astype(np.float32)
    np.testing.assert_array_equal(
        loaded.predict(observations, deterministic=True)[0], model.predict(observations, deterministic=True)[0]
    )
    offline = copy.deepcopy(_state(loaded.policy.expansion.offline_actor))
    loaded.learn(20, reset_num_timesteps=False)  # a loaded model does not expand again
    for name, value in loaded.policy.expansion.offline_actor.state_dict().items():
        assert th.equal(value, offline[name]), name


def test_without_the_option_nothing_changes():
    model = CalQL("MlpPolicy", PointEnv(), replay_buffer_kwargs=dict(dataset=make_point_dataset()), batch_size=16, seed=0)
    assert model.policy.expansion is None
    with pytest.raises(ValueError, match="pex_inv_temperature"):
        _model(pex_inv_temperature=-1.0)


def test_train_with_pex_and_road_through_the_cli(tmp_path, npz_dataset, capsys):
    out = tmp_path / "pex"
    args = [
        "train", "--env", POINT_ENV_ID, "--dataset", npz_dataset, "--algo", "cql", "--mixing", "road",
        "--offline-steps", "10", "--online-steps", "60", "--eval-every", "30", "--eval-episodes", "1", "--seed", "0",
        "--out", str(out), "--no-progress", "-p", "policy_expansion=true", "-p", "batch_size=16", "-p", "cql_n_actions=2",
        "-p", "policy_kwargs={net_arch: [16, 16]}", "-p", "mixing_kwargs={update_every_steps: 20, reward: return}",
    ]  # fmt: skip
    assert main(args) == 0
    with open(out / "progress.csv", newline="") as file:
        rows = list(csv.DictReader(file))
    assert any(row.get("pex/new_policy_share") for row in rows)
    assert any(row.get("road/mixing_ratio") for row in rows)
    assert os.path.isfile(out / "mixing_history.csv")
    loaded = CQL.load(out / "model.zip", env=PointEnv())
    assert loaded._pex_expanded and loaded.policy.expansion is not None


def test_pex_fine_tunes_from_a_pre_training_run_without_it(tmp_path, npz_dataset):
    """The study pre-trains once per task and seed; PEX adds its policy set only when online learning starts."""
    common = [
        "train", "--env", POINT_ENV_ID, "--dataset", npz_dataset, "--algo", "cql", "--offline-steps", "10",
        "--eval-every", "40", "--eval-episodes", "1", "--seed", "0", "--no-progress", "-p", "batch_size=16",
        "-p", "cql_n_actions=2", "-p", "policy_kwargs={net_arch: [16, 16]}",
    ]  # fmt: skip
    assert main([*common, "--online-steps", "0", "--out", str(tmp_path / "pre")]) == 0
    pre = CQL.load(tmp_path / "pre" / "model.zip", env=PointEnv())
    assert pre.policy.expansion is None
    out = tmp_path / "pex"
    args = [*common, "--online-steps", "40", "--pretrained", str(tmp_path / "pre"), "-p", "policy_expansion=true"]
    assert main([*args, "--mixing", "fixed:0.1", "--out", str(out)]) == 0
    loaded = CQL.load(out / "model.zip", env=PointEnv())
    # the frozen offline policy is the pre-trained actor
    for name, value in pre.actor.state_dict().items():
        assert th.equal(loaded.policy.expansion.offline_actor.state_dict()[name], value), name
