import os

import pytest
import torch as th
import yaml
from tests.conftest import POINT_ENV_ID, PointEnv
from sb3_contrib import TQC
from stable_baselines3 import SAC, TD3

from sb3_road import CQL, CalQL, MixedReplayBuffer
from sb3_road.common.callbacks import MixingCallback
from sb3_road.config import build_model, load_config_file, parse_overrides, parse_value, resolve_config
from sb3_road.mixing import UCB, Fixed

ENV_ID = POINT_ENV_ID
ZOO_DIR = os.path.join(os.path.dirname(os.path.dirname(__file__)), "zoo_configs")

th.set_num_threads(1)  # a few shared cores: more threads are slower


def tiny(dataset, **kwargs):
    config = dict(
        env=ENV_ID,
        dataset=dataset,
        algo="calql",
        mixing="road:c=0.5",
        offline_steps=10,
        online_steps=50,
        batch_size=16,
        learning_starts=0,
        actor_learning_rate=1e-4,
        critic_learning_rate=3e-4,
        cql_n_actions=2,
        cql_min_q_weight=1.0,
        policy_kwargs=dict(net_arch=dict(pi=[16, 16], qf=[16, 16]), orthogonal_init=True),
    )
    config.update(kwargs)
    return config


def same_weights(model_a, model_b) -> bool:
    state_a, state_b = model_a.policy.state_dict(), model_b.policy.state_dict()
    return state_a.keys() == state_b.keys() and all(th.equal(state_a[k], state_b[k]) for k in state_a)


def test_yaml_zoo_layout_gives_the_python_api_model(tmp_path, npz_dataset):
    zoo_file = tmp_path / "calql.yml"
    zoo_file.write_text(f"""
{ENV_ID}:
  policy: MlpPolicy
  n_timesteps: 50
  offline_steps: 10
  batch_size: 16
  learning_starts: 0
  actor_learning_rate: !!float 1e-4
  critic_learning_rate: !!float 3e-4
  cql_n_actions: 2
  cql_min_q_weight: 1.0
  policy_kwargs: "dict(net_arch=dict(pi=[16, 16], qf=[16, 16]), orthogonal_init=True)"
  replay_buffer_class: MixedReplayBuffer
  replay_buffer_kwargs: "dict(dataset='{npz_dataset}', offline_fraction=0.5)"
  callback:
    - sb3_road.zoo.MixingSpecCallback:
        spec: road:c=0.5
Other-v0:
  policy: MlpPolicy
""")
    yaml_model, yaml_callbacks, yaml_info = build_model(str(zoo_file), env_id=ENV_ID)
    dict_model, dict_callbacks, dict_info = build_model(tiny(npz_dataset))
    # the plain Python API, by hand
    direct = CalQL(
        "MlpPolicy",
        PointEnv(),
        seed=0,
        batch_size=16,
        learning_starts=0,
        actor_learning_rate=1e-4,
        critic_learning_rate=3e-4,
        cql_n_actions=2,
        cql_min_q_weight=1.0,
        offline_steps=10,
        policy_kwargs=dict(net_arch=dict(pi=[16, 16], qf=[16, 16]), orthogonal_init=True),
        replay_buffer_class=MixedReplayBuffer,
        replay_buffer_kwargs=dict(dataset=npz_dataset, offline_fraction=0.5),
    )
    assert yaml_info.config == dict_info.config
    for model in (yaml_model, dict_model):
        assert type(model) is CalQL
        assert isinstance(model.replay_buffer, MixedReplayBuffer)
        for name in ("batch_size", "offline_steps", "cql_n_actions", "cql_min_q_weight", "learning_starts", "gamma", "tau"):
            assert getattr(model, name) == getattr(direct, name), name
        assert model.replay_buffer.offline_fraction == direct.replay_buffer.offline_fraction == 0.5
        assert model.replay_buffer.mode == "mixed"
        assert same_weights(model, direct)  # same seed, same classes, same architecture
    for callbacks in (yaml_callbacks, dict_callbacks):
        assert len(callbacks) == 1 and isinstance(callbacks[0], MixingCallback)
        assert isinstance(callbacks[0].strategy, UCB) and callbacks[0].strategy.c == 0.5


def test_flat_yaml_round_trip(tmp_path, npz_dataset):
    _, _, info = build_model(tiny(npz_dataset))
    path = tmp_path / "config.yml"
    path.write_text(yaml.safe_dump(info.config))
    _, _, again = build_model(str(path))
    assert again.config == info.config
    assert info.config["env"] == ENV_ID and info.config["seed"] == 0 and info.config["mixing"] == "road:c=0.5"


@pytest.mark.parametrize("algo, cls", [("calql", CalQL), ("cql", CQL), ("sac", SAC), ("td3", TD3), ("tqc", TQC)])
def test_every_algorithm_gets_the_mixed_buffer(npz_dataset, algo, cls):
    offline_steps = 10 if algo in ("calql", "cql") else 0
    policy_kwargs = dict(net_arch=[16, 16]) if algo not in ("calql", "cql") else None
    config = tiny(npz_dataset, algo=algo, mixing="fixed:0.3", offline_steps=offline_steps, policy_kwargs=policy_kwargs)
    for key in ("actor_learning_rate", "critic_learning_rate", "cql_n_actions", "cql_min_q_weight"):
        if algo not in ("calql", "cql"):
            config.pop(key)
    if policy_kwargs is None:
        config.pop("policy_kwargs")
    model, callbacks, _ = build_model(config)
    assert type(model) is cls
    assert isinstance(model.replay_buffer, MixedReplayBuffer)
    assert isinstance(callbacks[0].strategy, Fixed)
    model.learn(30, callback=callbacks)
    assert model.replay_buffer.offline_fraction == pytest.approx(0.3)


def test_buffer_mode_has_no_callback(npz_dataset):
    model, callbacks, info = build_model(tiny(npz_dataset, mixing="buffer"))
    assert callbacks == [] and info.strategy is None
    assert model.replay_buffer.mode == "buffer"


def test_overrides_and_values():
    assert parse_value("1e-4") == pytest.approx(1e-4)
    assert parse_value("[64, 64]") == [64, 64]
    assert parse_value("true") is True
    assert parse_overrides(["learning_starts=10", "mixing=fixed:0.3"]) == {"learning_starts": 10, "mixing": "fixed:0.3"}
    with pytest.raises(ValueError, match="key=value"):
        parse_overrides(["learning_starts"])


@pytest.mark.parametrize(
    "change, message",
    [
        (dict(cql_min_q_wieght=5.0), "Unknown configuration key 'cql_min_q_wieght'.*did you mean 'cql_min_q_weight'"),
        (dict(online_stesp=10), "did you mean 'online_steps'"),
        (dict(algo="calq"), "Unknown algorithm 'calq'.*did you mean 'calql'"),
        (dict(online_steps=-1), "'online_steps' must be a non-negative integer"),
        (dict(eval_episodes=0), "'eval_episodes' must be at least 1"),
        (dict(eval_episodes=4, eval_envs=5), r"'eval_envs' must be auto or a whole number from 1 to eval_episodes \(4\)"),
        (dict(eval_envs=0), "'eval_envs' must be auto or a whole number"),
        (dict(eval_envs="all"), "'eval_envs' must be auto or a whole number"),
        (dict(device="tpu"), "device must be cpu, cuda or auto"),
        (dict(verbose=1), "set by the run itself"),
        (dict(env=None), "No environment given"),
        (dict(label=["a"]), r"'label' must be a name \(a non-empty string\), got \['a'\]"),
        (dict(task=""), r"'task' must be a name"),
    ],
)
def test_bad_keys(change, message):
    config = tiny("unused.npz", **change)
    with pytest.raises(ValueError, match=message):
        resolve_config(config)


def test_a_label_or_task_is_kept_as_written():
    # -p keeps a name's text (YAML would read 0.10 as 0.1 and 007 as 7); a number in a YAML file becomes its text
    config = resolve_config(tiny("unused.npz"), parse_overrides(["label=0.10", "task=007"]))
    assert (config["label"], config["task"]) == ("0.10", "007")
    assert resolve_config(tiny("unused.npz", label=1))["label"] == "1"


def test_offline_steps_need_an_offline_algorithm():
    config = dict(env=ENV_ID, dataset="unused.npz", algo="sac", offline_steps=10)
    with pytest.raises(ValueError, match="offline_steps=10 needs an offline algorithm"):
        resolve_config(config)
    with pytest.raises(ValueError, match="Unknown configuration key 'cql_min_q_weight'"):
        resolve_config(dict(config, offline_steps=0, cql_min_q_weight=5.0))


def test_bad_build_inputs(tmp_path, npz_dataset):
    with pytest.raises(
        ValueError, match=r"Unknown environment 'sb3_road_test/Piont-v0'.*did you mean 'sb3_road_test/Point-v0'"
    ):
        build_model(tiny(npz_dataset, env="sb3_road_test/Piont-v0"))
    with pytest.raises(ValueError, match="mixing strategy"):
        build_model(tiny(npz_dataset, mixing="rood"))
    with pytest.raises(ValueError, match="does not match environment"):
        build_model(tiny(npz_dataset, env="Pendulum-v1"))
    with pytest.raises(ValueError, match="No such dataset file"):
        build_model(tiny(str(tmp_path / "missing.npz")))
    with pytest.raises(ValueError, match="Bad mixing_kwargs"):
        build_model(tiny(npz_dataset, mixing_kwargs=dict(update_every=3)))
    bad_yaml = tmp_path / "bad.yml"
    bad_yaml.write_text("env: [unclosed\n")
    with pytest.raises(ValueError, match="does not parse as YAML"):
        load_config_file(str(bad_yaml))
    zoo = tmp_path / "zoo.yml"
    zoo.write_text("A-v0: {policy: MlpPolicy}\nB-v0: {policy: MlpPolicy}\n")
    with pytest.raises(ValueError, match="no entry for 'C-v0'"):
        load_config_file(str(zoo), "C-v0")
    with pytest.raises(ValueError, match="pick one with --env"):
        load_config_file(str(zoo))
    with pytest.raises(ValueError, match=r"The config mixes rl-zoo3's layout \(entries per environment: A-v0\)"):
        resolve_config({"algo": "calql", "A-v0": {"policy": "MlpPolicy"}})
    mixed = tmp_path / "mixed.yml"
    mixed.write_text("algo: calql\nA-v0: {policy: MlpPolicy}\n")
    with pytest.raises(
        ValueError, match=r"mixes rl-zoo3's layout \(entries per environment: A-v0\) with top-level run keys \(algo\)"
    ):
        load_config_file(str(mixed), "A-v0")
    # an entry whose name is not an environment id: the unknown key says what a mapping there may be
    with pytest.raises(
        ValueError, match=r"Unknown configuration key 'hopper'.* It holds a mapping: if 'hopper' is an rl-zoo3"
    ):
        resolve_config({"algo": "calql", "hopper": {"policy": "MlpPolicy"}})
    with pytest.raises(ValueError, match=r"Unknown configuration key 'hopper' for algorithm 'calql'\.$"):
        resolve_config({"algo": "calql", "hopper": 3})


@pytest.mark.parametrize("algo", ["calql", "cql"])
def test_zoo_config_files_resolve(algo):
    for name in (f"{algo}.yml", f"{algo}-cpu.yml"):
        path = os.path.join(ZOO_DIR, name)
        with open(path) as file:
            content = yaml.safe_load(file)
        env_ids = [key for key in content if "-v" in key]
        assert len(env_ids) >= 12
        for env_id in env_ids:
            config = resolve_config(path, {"algo": algo}, env_id)
            assert config["env"] == env_id and config["mixing"] == "road"
            assert config["policy_kwargs"]["orthogonal_init"] is True
    full = os.path.join(ZOO_DIR, f"{algo}.yml")
    antmaze = resolve_config(full, {"algo": algo}, "sb3_road/AntMaze-Large-Eval-v0")
    assert (antmaze["cql_min_q_weight"], antmaze["cql_lagrange"], antmaze["cql_target_action_gap"]) == (5.0, True, 0.8)
    assert (antmaze["reward_scale"], antmaze["reward_bias"]) == (10.0, -5.0)
    assert antmaze["policy_kwargs"]["net_arch"] == dict(pi=[256, 256], qf=[256, 256, 256, 256])
    assert (antmaze["offline_steps"], antmaze["online_steps"], antmaze["batch_size"]) == (1_000_000, 1_000_000, 256)
    assert (antmaze["actor_learning_rate"], antmaze["critic_learning_rate"], antmaze["gamma"]) == (1e-4, 3e-4, 0.99)
    adroit = resolve_config(full, {"algo": algo}, "sb3_road/door-binary-v0")
    assert adroit["cql_min_q_weight"] == 1.0 and adroit["offline_steps"] == 20_000
    assert adroit["policy_kwargs"]["net_arch"]["pi"] == [512, 512]
    kitchen = resolve_config(full, {"algo": algo}, "sb3_road/kitchen-mixed-v0")
    assert kitchen["cql_min_q_weight"] == 5.0 and kitchen["offline_fraction"] == 0.25
    assert (kitchen["offline_steps"], kitchen["online_steps"]) == (500_000, 1_250_000)


def test_keys_the_algorithm_does_not_take_are_unknown():
    from sb3_road import CalQL
    from sb3_road.config import algorithm_arguments

    accepted = algorithm_arguments(CalQL)
    assert "cql_lagrange" in accepted and "policy_kwargs" in accepted
    # SAC's arguments that CQL's constructor does not forward
    assert not {"n_steps", "use_sde", "sde_sample_freq", "optimize_memory_usage"} & accepted


def test_a_dataset_option_replaces_the_zoo_files_dataset():
    # `sb3-road train calql.yml --env ... --dataset ...` and the tasks of `sb3-road sweep` give the dataset apart
    full = os.path.join(ZOO_DIR, "calql.yml")
    play = resolve_config(full, {"dataset": "D4RL/antmaze/large-play-v1"}, "sb3_road/AntMaze-Large-Eval-v0")
    assert play["dataset"] == "D4RL/antmaze/large-play-v1" and play["offline_fraction"] == 0.5
    kitchen = resolve_config(full, {"dataset": "D4RL/kitchen/mixed-v2", "offline_fraction": 0.3}, "sb3_road/kitchen-v0")
    assert (kitchen["dataset"], kitchen["offline_fraction"]) == ("D4RL/kitchen/mixed-v2", 0.3)
    assert kitchen["replay_buffer_kwargs"] == {"timeout_bootstrap": True}  # the other buffer arguments are kept


def test_an_online_steps_option_replaces_the_zoo_files_n_timesteps():
    config = resolve_config(os.path.join(ZOO_DIR, "calql-cpu.yml"), {"online_steps": 600}, "sb3_road/door-binary-v0")
    assert config["online_steps"] == 600
