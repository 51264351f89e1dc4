import glob
import os

import numpy as np
import pytest
import torch as th
from tests.conftest import POINT_ENV_ID, PointEnv, import_or_fail_in_ci

from sb3_road import CQL, CalQL, MixedReplayBuffer
from sb3_road.mixing import UCB

rl_zoo3 = import_or_fail_in_ci("rl_zoo3")

from sb3_road import zoo  # noqa: E402

th.set_num_threads(1)

ENV_ID = POINT_ENV_ID


@pytest.fixture
def zoo_config(tmp_path, npz_dataset):
    path = npz_dataset
    config = tmp_path / "calql.yml"
    config.write_text(f"""
{ENV_ID}:
  policy: MlpPolicy
  n_timesteps: 60
  offline_steps: 20
  batch_size: 16
  learning_starts: 0
  cql_n_actions: 2
  policy_kwargs: "dict(net_arch=dict(pi=[16, 16], qf=[16, 16]))"
  replay_buffer_class: MixedReplayBuffer
  replay_buffer_kwargs: "dict(dataset='{path}', offline_fraction=0.5)"
  callback:
    - sb3_road.zoo.MixingSpecCallback:
        spec: road:c=0.5
        update_every_steps: 20
        reward: return
""")
    return str(config)


def test_register():
    zoo.register()
    import rl_zoo3.exp_manager
    import rl_zoo3.train

    for module in (rl_zoo3, rl_zoo3.train, rl_zoo3.exp_manager):
        assert module.ALGOS["calql"] is CalQL and module.ALGOS["cql"] is CQL
    assert eval("MixedReplayBuffer", vars(rl_zoo3.exp_manager)) is MixedReplayBuffer


@pytest.mark.parametrize("algo", ["calql", "cql"])
def test_zoo_train_runs_through_rl_zoo3(tmp_path, zoo_config, algo, capsys):
    log_folder = str(tmp_path / "logs")
    argv = ["train", "--algo", algo, "--env", ENV_ID, "-conf", zoo_config, "-f", log_folder, "--seed", "3"]
    argv += ["--eval-freq", "30", "--eval-episodes", "2", "--num-threads", "1"]
    assert zoo.main(argv) == 0
    output = capsys.readouterr().out
    assert "offline_gradient_steps" in output and "mixing_ratio" in output  # pre-training ran, the callback logged
    (run_dir,) = glob.glob(os.path.join(log_folder, algo, "sb3_road_test-Point-v0_*"))
    model_path = os.path.join(run_dir, "sb3_road_test-Point-v0.zip")
    model = rl_zoo3.ALGOS[algo].load(model_path, env=PointEnv())
    assert type(model) is {"calql": CalQL, "cql": CQL}[algo]
    assert model.num_timesteps == 60 and model._n_offline_updates == 20 and model.batch_size == 16
    evaluations = np.load(os.path.join(run_dir, "evaluations.npz"))
    assert list(evaluations["timesteps"]) == [30, 60]  # rl-zoo3's own EvalCallback
    assert os.path.isfile(os.path.join(run_dir, "best_model.zip"))
    assert os.path.isfile(os.path.join(run_dir, "sb3_road_test-Point-v0", "config.yml"))
    # the run files of `sb3-road train`: the normalized score in rl-zoo3's evaluation rows, the mixing history
    from sb3_road.plots import load_run

    run = load_run(run_dir)
    assert (run.task, run.method(), run.seed, run.config["algo"]) == (ENV_ID, "road:c=0.5", 3, algo)
    steps, scores = run.scores()
    assert list(steps) == [30, 60]
    # PointEnv is scored with the dataset's reference scores 0 and 1: the mean return of rl-zoo3's own evaluation
    np.testing.assert_allclose(scores, evaluations["results"].mean(axis=1))
    assert "time/offline_gradient_steps" in run.progress and "train/critic_loss" in run.progress
    history_steps, ratios, _ = run.mixing_history
    assert list(history_steps) == [20, 40, 60] and set(ratios) <= set(UCB().arms)


def test_mixing_spec_callback():
    callback = zoo.MixingSpecCallback("road:c=0.5", update_every_episodes=2)
    assert isinstance(callback.strategy, UCB) and callback.strategy.c == 0.5 and callback.update_every_episodes == 2
    with pytest.raises(ValueError, match="mode='buffer'"):
        zoo.MixingSpecCallback("buffer")
    with pytest.raises(ValueError):
        zoo.MixingSpecCallback("rood")


def test_sampler_auto_is_refused(capsys):
    assert zoo.main(["train", "--algo", "calql", "--sampler", "auto", "-optimize"]) == 2
    assert "downloads" in capsys.readouterr().err
    assert zoo.main(["train", "--sampler=auto"]) == 2
    assert zoo.main(["enjoy"]) == 2


@pytest.mark.expensive
def test_zoo_cpu_preset_on_pointmaze(tmp_path, capsys):
    """The shipped CPU preset, on a small PointMaze dataset made here (about a minute)."""
    from sb3_road.datasets.cli import collect

    collect("pointmaze-umaze-diverse", steps=1500, seed=0, progress_bar=False)
    config = os.path.join(os.path.dirname(os.path.dirname(__file__)), "zoo_configs", "calql-cpu.yml")
    argv = ["train", "--algo", "calql", "--env", "sb3_road/PointMaze-UMaze-Eval-v0", "-conf", config]
    argv += ["--gym-packages", "sb3_road.envs", "-n", "600", "-params", "offline_steps:100", "--eval-freq", "300"]
    argv += ["--eval-episodes", "1", "-f", str(tmp_path / "logs"), "--num-threads", "1", "--seed", "0"]
    assert zoo.main(argv) == 0
    (run_dir,) = glob.glob(str(tmp_path / "logs" / "calql" / "sb3_road-PointMaze-UMaze-Eval-v0_*"))
    assert os.path.isfile(os.path.join(run_dir, "sb3_road-PointMaze-UMaze-Eval-v0.zip"))
