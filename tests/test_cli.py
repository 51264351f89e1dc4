import csv
import os
import shutil
import signal
import subprocess
import time

import gymnasium as gym
import numpy as np
import pytest
import torch as th
import yaml
from tests.conftest import POINT_ENV_ID, PointEnv, dataset_from_columns, import_or_fail_in_ci, make_point_dataset

from sb3_road import CalQL
from sb3_road.cli import main

th.set_num_threads(1)

ENV_ID = POINT_ENV_ID

TINY = [
    "-p", "batch_size=16",
    "-p", "cql_n_actions=2",
    "-p", "policy_kwargs={net_arch: {pi: [16, 16], qf: [16, 16]}}",
]  # fmt: skip


def read_progress(run_dir):
    with open(os.path.join(run_dir, "progress.csv"), newline="") as file:
        return list(csv.DictReader(file))


def evaluations(rows):
    return [
        (int(float(r["time/total_timesteps"])), float(r["eval/normalized_score"])) for r in rows if r["eval/normalized_score"]
    ]


def train_args(dataset, out, *extra):
    return [
        "train", "--env", ENV_ID, "--dataset", dataset, "--mixing", "road", "--offline-steps", "20", "--online-steps", "100",
        "--eval-every", "50", "--eval-episodes", "2", "--seed", "1", "--out", str(out), "--no-progress",
        "-p", "mixing_kwargs={update_every_steps: 20, reward: return}", *TINY, *extra,
    ]  # fmt: skip


def test_train_writes_the_run_folder(tmp_path, npz_dataset, capsys):
    out = tmp_path / "runs" / "road"
    assert main([*train_args(npz_dataset, out), "-p", "checkpoint_every=50"]) == 0
    summary = capsys.readouterr().out
    assert str(out) in summary and "mixing road" in summary and "normalized" in summary
    assert {"config.yml", "progress.csv", "mixing_history.csv", "mixing_state.json", "model.zip", "summary.yml"} <= set(
        os.listdir(out)
    )
    assert any(name.startswith("events.out.tfevents") for name in os.listdir(out))
    assert not [name for name in os.listdir(tmp_path / "runs") if name.startswith(".")]  # no staging folder left
    config = yaml.safe_load((out / "config.yml").read_text())
    assert (config["env"], config["algo"], config["mixing"], config["seed"]) == (ENV_ID, "calql", "road", 1)
    assert (config["offline_steps"], config["online_steps"], config["batch_size"]) == (20, 100, 16)
    assert config["dataset"] == npz_dataset
    rows = read_progress(out)
    assert [step for step, _ in evaluations(rows)] == [0, 50, 100]
    assert all(0.0 <= score <= 1.0 for _, score in evaluations(rows))
    assert any(r.get("road/mixing_ratio") for r in rows)
    assert any(r.get("train/cql_loss") for r in rows)
    with open(out / "mixing_history.csv", newline="") as file:
        history = list(csv.DictReader(file))
    assert [int(r["step"]) for r in history] == [20, 40, 60, 80, 100]
    assert all(float(r["m"]) in (0.1, 0.2, 0.3, 0.4, 0.5) for r in history)
    model = CalQL.load(out / "model.zip", env=PointEnv())
    assert model.num_timesteps == 100 and model._n_offline_updates == 20
    # the last complete checkpoint is kept (the older ones are pruned), and the run is marked finished
    assert os.listdir(out / "checkpoints") == ["ckpt-0000000020-000000000100"]
    assert "RUNNING" not in os.listdir(out) and yaml.safe_load((out / "summary.yml").read_text())["status"] == "finished"
    # the strategy that `road` built, with its bonus: UCB1's is the default
    strategy = yaml.safe_load((out / "summary.yml").read_text())["mixing_strategy"]
    assert strategy == "UCB(arms=(0.1, 0.2, 0.3, 0.4, 0.5), c=1.0, bonus='ucb1', seed=1)"


def test_train_from_an_rl_zoo3_file(tmp_path, npz_dataset, capsys):
    zoo_file = tmp_path / "zoo.yml"
    zoo_file.write_text(f"""
{ENV_ID}:
  policy: MlpPolicy
  n_timesteps: 40
  offline_steps: 10
  batch_size: 16
  cql_n_actions: 2
  policy_kwargs: "dict(net_arch=[16, 16])"
  replay_buffer_class: MixedReplayBuffer
  replay_buffer_kwargs: "dict(dataset='{npz_dataset}', offline_fraction=0.5)"
  callback:
    - sb3_road.zoo.MixingSpecCallback:
        spec: road
        update_every_steps: 20
Pendulum-v1:
  n_timesteps: 100000
""")
    out = tmp_path / "run"
    argv = ["train", str(zoo_file), "--env", ENV_ID, "--mixing", "fixed:0.2", "--eval-every", "20", "--eval-episodes", "1"]
    assert main([*argv, "--out", str(out), "--no-progress"]) == 0
    config = yaml.safe_load((out / "config.yml").read_text())
    # the command line replaced the file's mixing spec; the callback's other arguments stayed
    assert config["mixing"] == "fixed:0.2" and config["mixing_kwargs"] == {"update_every_steps": 20}
    assert (config["online_steps"], config["offline_steps"], config["dataset"]) == (40, 10, npz_dataset)
    assert [step for step, _ in evaluations(read_progress(out))] == [0, 20, 40]
    with open(out / "mixing_history.csv", newline="") as file:
        assert [float(r["m"]) for r in csv.DictReader(file)] == [0.2, 0.2]
    # -p env=ID picks the entry as --env ID does
    argv = ["train", str(zoo_file), "-p", f"env={ENV_ID}", "--online-steps", "20", "--eval-episodes", "1", "--no-progress"]
    assert main([*argv, "--out", str(tmp_path / "run-p")]) == 0
    config = yaml.safe_load((tmp_path / "run-p" / "config.yml").read_text())
    assert (config["env"], config["offline_steps"], config["online_steps"]) == (ENV_ID, 10, 20)


def test_resume_continues_the_run(tmp_path, npz_dataset, capsys):
    out = tmp_path / "run"
    assert main(train_args(npz_dataset, out)) == 0
    assert main(["train", "--resume", str(out), "--online-steps", "150", "--no-progress"]) == 0
    rows = read_progress(out)
    assert [step for step, _ in evaluations(rows)] == [0, 50, 100, 150]
    with open(out / "mixing_history.csv", newline="") as file:
        assert [int(r["step"]) for r in csv.DictReader(file)] == [20, 40, 60, 80, 100, 120, 140]
    model = CalQL.load(out / "model.zip", env=PointEnv())
    assert model.num_timesteps == 150 and model._n_offline_updates == 20  # no second pre-training
    assert "4 evaluations" in capsys.readouterr().out
    # a resumed run keeps its configuration, and needs more steps to go on
    assert main(["train", "--resume", str(out), "--mixing", "fixed:0.3", "--online-steps", "200"]) == 2
    assert "cannot change mixing" in capsys.readouterr().err
    assert main(["train", "--resume", str(out), "--no-progress"]) == 2
    assert "give a larger --online-steps" in capsys.readouterr().err
    assert [step for step, _ in evaluations(read_progress(out))] == [0, 50, 100, 150]  # untouched


def test_plot_command(tmp_path, npz_dataset):
    import_or_fail_in_ci("matplotlib")
    for seed in ("1", "2"):
        assert main(train_args(npz_dataset, tmp_path / "runs" / f"s{seed}", "--seed", seed)) == 0
    figure = tmp_path / "curves.png"
    assert main(["plot", str(tmp_path / "runs" / "*"), "--out", str(figure)]) == 0
    assert figure.stat().st_size > 1000
    with open(tmp_path / "curves.csv", newline="") as file:
        rows = list(csv.DictReader(file))
    assert [int(r["step"]) for r in rows] == [0, 50, 100] and {r["n_seeds"] for r in rows} == {"2"}
    mixing = tmp_path / "mixing.png"
    assert main(["plot", str(tmp_path / "runs"), "--out", str(mixing), "--kind", "mixing"]) == 0
    assert mixing.stat().st_size > 1000


def bad(capsys, argv):
    code = main(argv)
    err = capsys.readouterr().err.strip()
    return code, err


@pytest.mark.parametrize(
    "change, message",
    [
        (["--env", "sb3_road_test/Piont-v0"], "Unknown environment 'sb3_road_test/Piont-v0'"),
        (["--algo", "calq"], "Unknown algorithm 'calq'"),
        (["--mixing", "rood"], "mixing strategy"),
        (["--mixing", "fixed:1.5"], "Bad mixing spec 'fixed:1.5'"),
        (["-p", "cql_min_q_wieght=5"], "did you mean 'cql_min_q_weight'"),
        (["--env", "Pendulum-v1"], "does not match"),
    ],
)
def test_bad_input_exits_2_with_one_line(tmp_path, npz_dataset, capsys, change, message):
    out = tmp_path / "out"
    code, err = bad(capsys, [*train_args(npz_dataset, out), *change])
    assert code == 2
    assert len(err.splitlines()) == 1 and err.startswith("sb3-road train: error:") and message in err
    assert "Traceback" not in err
    assert not out.exists() and not [n for n in os.listdir(tmp_path) if n.startswith(".")]


def test_more_bad_input(tmp_path, npz_dataset, capsys):
    broken = tmp_path / "broken.yml"
    broken.write_text("env: [unclosed\n")
    code, err = bad(capsys, ["train", str(broken)])
    assert code == 2 and "does not parse as YAML" in err and len(err.splitlines()) == 1
    code, err = bad(capsys, ["train", "--resume", str(tmp_path)])
    assert code == 2 and "is not a run folder" in err and "model.zip" in err
    code, err = bad(capsys, ["train", "--resume", str(tmp_path / "nowhere")])
    assert code == 2 and "no such folder" in err
    code, err = bad(capsys, ["train", "--dataset", npz_dataset])
    assert code == 2 and "--env" in err
    (tmp_path / "taken").mkdir()
    (tmp_path / "taken" / "file.txt").write_text("keep me")
    code, err = bad(capsys, train_args(npz_dataset, tmp_path / "taken"))
    assert code == 2 and "already exists" in err
    assert os.listdir(tmp_path / "taken") == ["file.txt"]
    code, err = bad(capsys, ["plot", str(tmp_path / "none*"), "--out", str(tmp_path / "x.png")])
    assert code == 2 and "No run folder matches" in err
    # --debug shows the traceback
    code, err = bad(capsys, [*train_args(npz_dataset, tmp_path / "d"), "--algo", "calq", "--debug"])
    assert code == 2 and "Traceback" in err


def test_failed_run_leaves_nothing(tmp_path, npz_dataset, capsys):
    # the dataset has no reference scores: the mixing callback refuses normalized rewards; its checks run right
    # after the model is built, before the run folder is made and before pre-training
    dataset = make_point_dataset(n_episodes=5)
    path = str(tmp_path / "norefs.npz")
    arrays = {name: getattr(dataset, name) for name in ("observations", "actions", "rewards", "terminals", "timeouts")}
    np.savez(path, **arrays)
    out = tmp_path / "runs" / "failed"
    code, err = bad(capsys, [*train_args(path, out), "-p", "mixing_kwargs={reward: normalized_return}"])
    assert code == 2 and "reference scores" in err
    assert not out.exists() and not (tmp_path / "runs").exists()


@pytest.mark.expensive
def test_demo(tmp_path, capsys):
    argv = ["demo", "--out", str(tmp_path / "demo"), "--dataset-steps", "600", "--offline-steps", "20"]
    argv += ["--online-steps", "300", "--eval-every", "150", "--eval-episodes", "1", "--no-progress"]
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert "road" in out and "fixed-0.5" in out and "curves.png" in out
    for name in ("road", "fixed-0.5"):
        assert os.path.isfile(tmp_path / "demo" / name / "model.zip")
    with open(tmp_path / "demo" / "curves.csv", newline="") as file:
        rows = list(csv.DictReader(file))
    assert {r["method"] for r in rows} == {"road", "fixed:0.5"}
    assert os.path.getsize(tmp_path / "demo" / "mixing.png") > 1000
    # a second demo reuses the dataset
    assert main([*argv[:2], str(tmp_path / "demo2"), *argv[3:]]) == 0
    assert "reused" in capsys.readouterr().out


# ---------------------------------------------------------------------------------------------- the real process
def _console_script() -> list[str]:
    path = shutil.which("sb3-road")
    if path is None:
        pytest.fail("the sb3-road console script is not on PATH: install the package (pip install -e .)")
    return [path]


def _process_env() -> dict[str, str]:
    # the script imports this checkout's code, with one thread
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    path = os.pathsep.join([root, *filter(None, [os.environ.get("PYTHONPATH")])])
    return {**os.environ, "PYTHONPATH": path, "OMP_NUM_THREADS": "1"}


def _sb3_road(*argv: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([*_console_script(), *argv], env=_process_env(), capture_output=True, text=True, timeout=timeout)


def _pendulum_dataset(path: str) -> str:
    env = gym.make("Pendulum-v1", max_episode_steps=50)
    env.action_space.seed(0)
    columns = {key: [] for key in ("obs", "act", "rew", "next", "term", "trunc")}
    obs, _ = env.reset(seed=0)
    for _ in range(100):
        action = env.action_space.sample()
        next_obs, reward, terminated, truncated, _ = env.step(action)
        for key, value in zip(columns, (obs, action, reward, next_obs, terminated, truncated)):
            columns[key].append(value)
        obs = env.reset()[0] if terminated or truncated else next_obs
    dataset_from_columns(columns).to_npz(path)
    return path


def test_console_script_exit_codes(tmp_path):
    # (each process imports torch, a few seconds each: two calls, one per way to exit 2)
    # argparse's own errors: exit 2 with its usage line
    result = _sb3_road("train", "--online-steps", "many")
    assert result.returncode == 2 and "invalid int value: 'many'" in result.stderr and "usage: sb3-road" in result.stderr
    # the library's bad input: exit 2, one line, no traceback, nothing written
    dataset = _pendulum_dataset(str(tmp_path / "pendulum.npz"))
    out = tmp_path / "run"
    result = _sb3_road("train", "--env", "Pendulumm-v1", "--dataset", dataset, "--out", str(out), "--no-progress")
    assert result.returncode == 2, result.stderr
    assert result.stderr.strip().startswith("sb3-road train: error: Unknown environment 'Pendulumm-v1'")
    assert len(result.stderr.strip().splitlines()) == 1 and not out.exists()


def test_console_script_ctrl_c_exits_130_and_can_be_resumed(tmp_path):
    dataset = _pendulum_dataset(str(tmp_path / "pendulum.npz"))
    out = tmp_path / "runs" / "interrupted"
    argv = ["train", "--env", "Pendulum-v1", "--dataset", dataset, "--mixing", "fixed:0.5", "--out", str(out)]
    argv += ["--offline-steps", "1000000", "--online-steps", "100", "--no-progress", *TINY]
    # Ctrl-C in a terminal reaches a process whose SIGINT is at its default; a shell starts background jobs with it
    # ignored, and Python then never raises KeyboardInterrupt, so the child gets the default whatever ran pytest
    process = subprocess.Popen(
        [*_console_script(), *argv],
        env=_process_env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    try:
        # pre-training has begun once the run folder holds the resolved config
        deadline = time.monotonic() + 90
        while not (out / "config.yml").is_file():
            assert process.poll() is None, process.communicate()
            assert time.monotonic() < deadline, "the run did not start within 90 s"
            time.sleep(0.1)
        time.sleep(0.5)
        process.send_signal(signal.SIGINT)
        _, stderr = process.communicate(timeout=60)
    finally:
        if process.poll() is None:
            process.kill()
            process.communicate()
    assert process.returncode == 130, stderr
    assert "sb3-road train: interrupted; continue the run with `sb3-road train --resume DIR`." in stderr
    assert "Traceback" not in stderr
    # the run folder says it is not finished (docs/reliability.md), and holds no final model or summary
    assert (out / "RUNNING").is_file() and not (out / "summary.yml").exists() and not (out / "model.zip").exists()
