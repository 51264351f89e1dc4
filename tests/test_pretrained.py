"""Fine-tuning from a saved pre-training run (``--pretrained``), and the per-domain defaults of ``sb3-road train --env``."""

import os

import torch as th
import yaml
from tests.conftest import POINT_ENV_ID
from tests.test_cli import TINY, read_progress

from sb3_road import CalQL
from sb3_road.cli import main
from sb3_road.config import build_model, resolve_config
from sb3_road.training import load_pretrained

th.set_num_threads(1)


def _args(dataset, out, *extra):
    return [
        "train", "--env", POINT_ENV_ID, "--dataset", dataset, "--offline-steps", "30", "--eval-every", "40",
        "--eval-episodes", "2", "--seed", "3", "--out", str(out), "--no-progress", *TINY, *extra,
    ]  # fmt: skip


def _pretrain(tmp_path, dataset):
    out = tmp_path / "pre"
    assert main([*_args(dataset, out, "--online-steps", "0"), "-p", "cql_lagrange=true"]) == 0
    return out


def test_fine_tuning_starts_from_the_pretrained_model(tmp_path, npz_dataset):
    pre = _pretrain(tmp_path, npz_dataset)
    saved = CalQL.load(pre / "model.zip", env=None, device="cpu")
    assert saved._n_offline_updates == 30 and saved.num_timesteps == 0
    # a fresh model of the same configuration gets every pre-trained tensor, the entropy coefficient and alpha'
    config = yaml.safe_load((pre / "config.yml").read_text())
    model, _, info = build_model(config)
    assert not th.equal(model.critic.weights[0], saved.critic.weights[0])
    assert load_pretrained(model, str(pre), info.config) == 30
    for name in ("critic", "critic_target", "actor"):
        for mine, theirs in zip(getattr(model, name).state_dict().values(), getattr(saved, name).state_dict().values()):
            assert th.equal(mine, theirs)
    assert model.log_ent_coef.item() == saved.log_ent_coef.item() != 0.0
    assert model.log_alpha_prime.item() == saved.log_alpha_prime.item() != 1.0
    assert model.critic.optimizer.state_dict()["state"][0]["step"] == 30
    assert model._n_updates == 30

    # the fine-tuning run does no second pre-training and evaluates the pre-trained policy at step 0
    out = tmp_path / "ft"
    args = _args(npz_dataset, out, "--online-steps", "80", "--pretrained", str(pre), "--mixing", "fixed:0.2")
    assert main([*args, "-p", "cql_lagrange=true"]) == 0
    rows = read_progress(out)
    assert not any(row.get("time/offline_gradient_steps") for row in rows)
    summary = yaml.safe_load((out / "summary.yml").read_text())
    assert summary["offline_steps"] == 30 and summary["online_steps"] == 80
    assert yaml.safe_load((out / "config.yml").read_text())["pretrained"] == str(pre)


def test_pretrained_runs_must_fit(tmp_path, npz_dataset, capsys):
    pre = _pretrain(tmp_path, npz_dataset)
    # another network than the pre-training run's
    other = [*_args(npz_dataset, tmp_path / "a", "--online-steps", "20", "--pretrained", str(pre)), "-p", "cql_lagrange=true"]
    other[other.index("policy_kwargs={net_arch: {pi: [16, 16], qf: [16, 16]}}")] = "policy_kwargs={net_arch: [8]}"
    assert main(other) == 2
    assert "was trained with other settings (policy_kwargs" in capsys.readouterr().err
    assert not os.path.exists(tmp_path / "a")
    # fewer offline steps than the pre-training did
    fewer = [*_args(npz_dataset, tmp_path / "b", "--online-steps", "20", "--pretrained", str(pre)), "-p", "cql_lagrange=true"]
    fewer[fewer.index("--offline-steps") + 1] = "10"
    assert main(fewer) == 2
    assert "did 30 offline steps, more than offline_steps=10" in capsys.readouterr().err
    # a run that already fine-tuned is not a pre-training run
    tuned = tmp_path / "c"
    assert main([*_args(npz_dataset, tuned, "--online-steps", "20", "--pretrained", str(pre)), "-p", "cql_lagrange=true"]) == 0
    again = [
        *_args(npz_dataset, tmp_path / "d", "--online-steps", "20", "--pretrained", str(tuned)),
        "-p",
        "cql_lagrange=true",
    ]
    assert main(again) == 2
    assert "has already fine-tuned 20 online steps" in capsys.readouterr().err
    # no such folder
    assert main(_args(npz_dataset, tmp_path / "e", "--pretrained", str(tmp_path / "nothing"))) == 2
    assert "no such run folder" in capsys.readouterr().err


def test_train_without_config_uses_the_domain_settings(capsys):
    config = resolve_config(None, {"online_steps": 50}, "sb3_road/door-binary-v0", use_domain_defaults=True)
    assert config["defaults_from"] == os.path.join("zoo_configs", "calql.yml")
    # the adroit-binary entry of zoo_configs/calql.yml, not the generic defaults
    assert (config["cql_min_q_weight"], config["reward_scale"], config["reward_bias"]) == (1.0, 10.0, -5.0)
    assert config["dataset"] == "sb3_road/door-cloned-v0" and config["offline_steps"] == 20_000
    assert config["online_steps"] == 50 and config["train_freq"] == [1, "episode"] and config["gradient_steps"] == -1
    cql = resolve_config(None, {"algo": "cql"}, "sb3_road/PointMaze-Medium-Eval-v0", use_domain_defaults=True)
    assert cql["defaults_from"] == os.path.join("zoo_configs", "cql.yml") and cql["reward_scale"] == 10.0
    # an environment without an entry, or an algorithm without a per-domain file, keeps the generic defaults
    plain = resolve_config(None, {}, POINT_ENV_ID, use_domain_defaults=True)
    assert plain["defaults_from"] is None and "reward_scale" not in plain
    assert resolve_config(None, {"algo": "sac"}, "sb3_road/door-binary-v0", use_domain_defaults=True)["defaults_from"] is None
    # the Python API keeps the generic defaults unless asked
    assert resolve_config(None, {}, "sb3_road/door-binary-v0")["defaults_from"] is None


def test_cli_says_which_defaults_it_used(tmp_path, capsys, monkeypatch):
    # the message comes before anything is built: a missing dataset still fails after it, with exit code 2
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "empty-store"))
    code = main(["train", "--env", "sb3_road/door-binary-v0", "--out", str(tmp_path / "run"), "--no-progress"])
    err = capsys.readouterr().err
    assert "using the settings of zoo_configs/calql.yml for sb3_road/door-binary-v0 (20000 offline steps" in err
    assert code == 2 and "sb3_road/door-cloned-v0" in err
    assert not [name for name in os.listdir(tmp_path) if name.startswith(".") or name == "run"]
