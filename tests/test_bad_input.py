"""
The bad-input table of docs/reliability.md: one row per case. Each row runs the command and checks the exit code
2, a one-line message that names the problem (and, where there is one, the fix), no traceback, and that nothing
half-written is left behind (no run folder, no hidden staging file, a resumed run folder untouched).
"""

import os

import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from tests.conftest import POINT_ENV_ID, make_point_dataset

from sb3_road.cli import main

th.set_num_threads(1)

TINY = ["-p", "batch_size=16", "-p", "cql_n_actions=2", "-p", "policy_kwargs={net_arch: [16, 16]}"]
MAZE_ID = "sb3_road/PointMaze-UMaze-Eval-v0"


def train(dataset, out, *extra, env=POINT_ENV_ID):
    return [
        "train", "--env", env, "--dataset", str(dataset), "--offline-steps", "10", "--online-steps", "40",
        "--eval-every", "20", "--eval-episodes", "1", "--out", str(out), "--no-progress",
        "-p", "mixing_kwargs={update_every_steps: 20, reward: return}", *TINY, *extra,
    ]  # fmt: skip


def point_arrays():
    dataset = make_point_dataset(n_episodes=4)
    names = ("observations", "actions", "rewards", "terminals", "timeouts", "next_observations")
    return {name: getattr(dataset, name).copy() for name in names}


def write_npz(path, **changes):
    arrays = point_arrays()
    arrays.update(changes)
    np.savez(path, **arrays)
    return path


def write_dict_minari(dataset_id, keys):
    """A Minari dataset of PointMaze-like Dict observations holding only ``keys``."""
    pytest.importorskip("minari")
    from sb3_road.datasets.writer import make_episode, write_minari_dataset

    sizes = {"achieved_goal": 2, "desired_goal": 2, "observation": 4}
    space = spaces.Dict({key: spaces.Box(-np.inf, np.inf, (sizes[key],), np.float64) for key in keys})
    steps = 12
    rng = np.random.default_rng(0)
    observations = [{key: rng.standard_normal(sizes[key]) for key in keys} for _ in range(steps + 1)]
    actions = [rng.uniform(-1, 1, 2).astype(np.float32) for _ in range(steps)]
    episode = make_episode(observations, actions, [0.0] * steps, [False] * steps, [False] * (steps - 1) + [True])
    action_space = spaces.Box(-1, 1, (2,), np.float32)
    write_minari_dataset(dataset_id, [episode], space, action_space, 0.0, 1.0, "test data")
    return dataset_id


# the cases: (name, function(tmp_path) -> argv, what the message must say)
def case_yaml_type(tmp_path):
    (tmp_path / "c.yml").write_text(f"env: {POINT_ENV_ID}\nbatch_size: abc\n")
    return ["train", str(tmp_path / "c.yml"), "--dataset", str(write_npz(tmp_path / "d.npz")), "--out", str(tmp_path / "run")]


def case_zero_batch(tmp_path):
    return train(write_npz(tmp_path / "d.npz"), tmp_path / "run", "-p", "batch_size=0")


def case_cuda(tmp_path):
    if th.cuda.is_available():
        pytest.skip("this machine has CUDA")
    return train(write_npz(tmp_path / "d.npz"), tmp_path / "run", "--device", "cuda")


def case_missing_npz(tmp_path):
    return train(tmp_path / "nowhere.npz", tmp_path / "run")


def case_missing_minari(tmp_path):
    return train("nobody/nothing-v0", tmp_path / "run")


def case_other_env(tmp_path):
    return train(write_npz(tmp_path / "d.npz"), tmp_path / "run", env="Pendulum-v1")


def case_truncated_npz(tmp_path):
    path = write_npz(tmp_path / "d.npz")
    data = open(path, "rb").read()
    open(path, "wb").write(data[: len(data) // 2])
    return train(path, tmp_path / "run")


def case_corrupt_hdf5(tmp_path):
    dataset_id = write_dict_minari("test/corrupt-v0", ["achieved_goal", "desired_goal", "observation"])
    folder = os.path.join(os.environ["MINARI_DATASETS_PATH"], "test", "corrupt-v0", "data")
    (name,) = [n for n in os.listdir(folder) if n.endswith(".hdf5")]
    data = open(os.path.join(folder, name), "rb").read()
    open(os.path.join(folder, name), "wb").write(data[: len(data) // 3])
    return train(dataset_id, tmp_path / "run", env=MAZE_ID)


def case_corrupt_metadata(tmp_path):
    dataset_id = write_dict_minari("test/corrupt-metadata-v0", ["achieved_goal", "desired_goal", "observation"])
    path = os.path.join(os.environ["MINARI_DATASETS_PATH"], "test", "corrupt-metadata-v0", "data", "metadata.json")
    text = open(path).read()
    open(path, "w").write(text[: len(text) // 2])
    return train(dataset_id, tmp_path / "run", env=MAZE_ID)


def case_nan_rewards(tmp_path):
    arrays = point_arrays()
    rewards = arrays["rewards"].copy()
    rewards[[3, 7]] = np.nan
    return train(write_npz(tmp_path / "d.npz", rewards=rewards), tmp_path / "run")


def case_actions_out_of_bounds(tmp_path):
    arrays = point_arrays()
    actions = arrays["actions"].copy()
    actions[5] = 4.0
    return train(write_npz(tmp_path / "d.npz", actions=actions), tmp_path / "run")


def case_dict_missing_key(tmp_path):
    dataset_id = write_dict_minari("test/missing-key-v0", ["achieved_goal", "observation"])
    return train(dataset_id, tmp_path / "run", env=MAZE_ID)


def case_unknown_yaml_key(tmp_path):
    (tmp_path / "c.yml").write_text(f"env: {POINT_ENV_ID}\ncql_min_q_wieght: 5\n")
    return ["train", str(tmp_path / "c.yml"), "--dataset", str(write_npz(tmp_path / "d.npz")), "--out", str(tmp_path / "run")]


def case_negative_steps(tmp_path):
    return train(write_npz(tmp_path / "d.npz"), tmp_path / "run", "--online-steps", "-5")


def case_arm_outside(tmp_path):
    return train(write_npz(tmp_path / "d.npz"), tmp_path / "run", "--mixing", "road:arms=0.1,1.5")


def case_no_arms(tmp_path):
    return train(write_npz(tmp_path / "d.npz"), tmp_path / "run", "--mixing", "road:arms=")


def case_negative_c(tmp_path):
    return train(write_npz(tmp_path / "d.npz"), tmp_path / "run", "--mixing", "road:c=-1")


def case_resume_not_a_run(tmp_path):
    (tmp_path / "notes").mkdir()
    (tmp_path / "notes" / "a.txt").write_text("x")
    return ["train", "--resume", str(tmp_path / "notes")]


def case_collect_no_data_dir(tmp_path, monkeypatch=None):
    return ["collect", "door-human", "--no-progress"]


def case_collect_existing(tmp_path):
    pytest.importorskip("minari")
    write_dict_minari("sb3_road/pointmaze-umaze-play-v0", ["achieved_goal", "desired_goal", "observation"])
    return ["collect", "pointmaze-umaze-play", "--steps", "50", "--no-progress"]


def case_demo_dataset_steps(tmp_path):
    return ["demo", "--out", str(tmp_path / "run"), "--dataset-steps", "-5", "--no-progress"]


def case_zero_threads(tmp_path):
    return train(write_npz(tmp_path / "d.npz"), tmp_path / "run", "--num-threads", "0")


def case_dataset_not_npz(tmp_path):
    (tmp_path / "data.csv").write_text("")
    return train(tmp_path / "data.csv", tmp_path / "run")


def case_empty_key(tmp_path):
    return train(write_npz(tmp_path / "d.npz"), tmp_path / "run", "-p", "=5")


def case_no_eval_episodes(tmp_path):
    return train(write_npz(tmp_path / "d.npz"), tmp_path / "run", "--eval-episodes", "-1")


def case_label_not_a_name(tmp_path):
    return train(write_npz(tmp_path / "d.npz"), tmp_path / "run", "-p", "label=")


def case_mixed_config_layout(tmp_path):
    (tmp_path / "c.yml").write_text(f"algo: calql\n{POINT_ENV_ID}: {{offline_steps: 10}}\n")
    return ["train", str(tmp_path / "c.yml"), "--env", POINT_ENV_ID, "--out", str(tmp_path / "run"), "--no-progress"]


def case_mixed_config_unnamed_entry(tmp_path):
    (tmp_path / "c.yml").write_text(f"algo: calql\nhopper: {{offline_steps: 10}}\nenv: {POINT_ENV_ID}\n")
    return ["train", str(tmp_path / "c.yml"), "--out", str(tmp_path / "run"), "--no-progress"]


def case_two_envs(tmp_path):
    return train(write_npz(tmp_path / "d.npz"), tmp_path / "run", "-p", "env=Pendulum-v1")


CASES = [
    ("yaml value of the wrong type", case_yaml_type, "'batch_size' must be an integer, got 'abc'"),
    ("batch_size 0", case_zero_batch, "'batch_size' must be at least 1, got 0"),
    ("--device cuda without CUDA", case_cuda, "CUDA is not available"),
    ("missing .npz dataset", case_missing_npz, "No such dataset file"),
    ("missing Minari dataset", case_missing_minari, "is not in the local store"),
    ("dataset of another environment", case_other_env, "does not match environment 'Pendulum-v1'"),
    ("truncated .npz", case_truncated_npz, "Could not read"),
    ("truncated hdf5", case_corrupt_hdf5, "corrupt or unreadable"),
    ("corrupt Minari metadata", case_corrupt_metadata, "metadata.json is corrupt"),
    ("NaN rewards", case_nan_rewards, "rewards"),
    ("actions out of bounds", case_actions_out_of_bounds, "outside the action bounds"),
    ("Dict observations with a missing key", case_dict_missing_key, "lack the key 'desired_goal'"),
    ("unknown YAML key", case_unknown_yaml_key, "did you mean 'cql_min_q_weight'"),
    ("negative step count", case_negative_steps, "'online_steps' must be a non-negative integer"),
    ("arm outside [0, 1]", case_arm_outside, "must be in [0, 1]"),
    ("empty arm list", case_no_arms, "`arms` is empty"),
    ("c < 0", case_negative_c, "must be finite and >= 0"),
    ("--resume of a folder that is not a run", case_resume_not_a_run, "is not a run folder"),
    ("collect without --data-dir", case_collect_no_data_dir, "--data-dir"),
    ("collect of an existing id without --overwrite", case_collect_existing, "--overwrite"),
    ("--num-threads 0", case_zero_threads, "--num-threads must be at least 1"),
    ("demo --dataset-steps -5", case_demo_dataset_steps, "--dataset-steps must be at least 1"),
    ("a dataset file that is not .npz", case_dataset_not_npz, "is a file but not an .npz file"),
    ("-p without a key", case_empty_key, "names no key"),
    ("negative --eval-episodes", case_no_eval_episodes, "'eval_episodes' must be a positive integer"),
    ("-p label= (empty)", case_label_not_a_name, "'label' must be a name (a non-empty string), got ''"),
    ("config file of both layouts", case_mixed_config_layout, "mixes rl-zoo3's layout"),
    ("config file with an entry not named like an id", case_mixed_config_unnamed_entry, "It holds a mapping: if 'hopper'"),
    ("--env and -p env= that differ", case_two_envs, "name two environments; keep one"),
]


@pytest.fixture
def local_minari_store(tmp_path, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    return tmp_path / "minari"


def listing(root):
    return sorted(os.path.relpath(os.path.join(d, n), root) for d, dirs, files in os.walk(root) for n in dirs + files)


@pytest.mark.parametrize("name, make_argv, message", CASES, ids=[case[0] for case in CASES])
def test_bad_input_row(tmp_path, local_minari_store, monkeypatch, capsys, name, make_argv, message):
    if make_argv is case_collect_no_data_dir:
        import sb3_road.datasets.cli

        monkeypatch.setattr(sb3_road.datasets.cli, "default_data_dir", lambda: None)  # a checkout without the data
    argv = make_argv(tmp_path)
    before = listing(tmp_path)
    code = main(argv)
    err = capsys.readouterr().err.strip()
    assert code == 2, err
    # one error line (gymnasium-robotics prints a warning when its Adroit envs are imported, and a run without a
    # config file says which per-domain defaults it uses)
    lines = [line for line in err.splitlines() if "AdroitHand" not in line and not line.startswith("No CONFIG.yml")]
    assert len(lines) == 1 and ": error: " in lines[0] and "Traceback" not in err, err
    assert message in lines[0], err
    assert not (tmp_path / "run").exists()
    # nothing half-written, no staging file (reading the Minari store may create the empty store folder)
    assert [p for p in listing(tmp_path) if p != "minari"] == [p for p in before if p != "minari"]


def test_resume_with_another_bandit_is_refused_even_with_force(tmp_path, capsys):
    # the saved counts and values were made with c = 1: --force does not make them another bandit's, and the
    # refusal comes before the folder changes (config.yml keeps the saved spec, so a plain --resume still works)
    out = tmp_path / "run"
    assert main(train(write_npz(tmp_path / "d.npz"), out, "--mixing", "road", "--checkpoint-every", "20")) == 0
    capsys.readouterr()
    before = {name: (out / name).read_bytes() for name in ("progress.csv", "config.yml", "mixing_state.json")}
    argv = ["train", "--resume", str(out), "--online-steps", "60", "--mixing", "road:c=2", "--force", "--no-progress"]
    with pytest.warns(UserWarning, match="no longer the saved run"):
        code = main(argv)
    err = capsys.readouterr().err.strip()
    assert code == 2 and "c=1.0; this one has c=2.0" in err and len(err.splitlines()) == 1
    assert {name: (out / name).read_bytes() for name in before} == before
    assert not (out / "RUNNING").exists()


def test_resume_with_another_config_needs_force(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(train(write_npz(tmp_path / "d.npz"), out, "--checkpoint-every", "20")) == 0
    capsys.readouterr()
    before = {name: open(os.path.join(out, name), "rb").read() for name in ("progress.csv", "config.yml")}
    code = main(["train", "--resume", str(out), "--online-steps", "60", "-p", "learning_rate=1e-3", "--no-progress"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and "cannot change learning_rate" in err and "--force" in err and len(err.splitlines()) == 1
    assert {name: open(os.path.join(out, name), "rb").read() for name in before} == before
    assert not os.path.exists(out / "RUNNING")
    argv = ["train", "--resume", str(out), "--online-steps", "60", "-p", "learning_rate=1e-3", "--force", "--no-progress"]
    with pytest.warns(UserWarning, match="no longer the saved run"):
        assert main(argv) == 0
    import yaml

    config = yaml.safe_load((out / "config.yml").read_text())
    assert config["learning_rate"] == 1e-3 and config["online_steps"] == 60


def test_environment_arguments_it_does_not_take_fail_before_the_folder(tmp_path, capsys):
    out = tmp_path / "run"
    code = main(train(write_npz(tmp_path / "d.npz"), out, "-p", "env_kwargs={speed: 2}"))
    err = capsys.readouterr().err.strip()
    assert code == 2 and "does not take env_kwargs {'speed': 2}" in err and len(err.splitlines()) == 1
    assert not out.exists()
    code = main(train(tmp_path / "d.npz", out, "-p", "env=[sb3_road/PointEnv-v0]"))
    err = capsys.readouterr().err.strip()
    assert code == 2 and "'env' must be a Gymnasium id (a string)" in err and not out.exists()


def test_an_evaluation_environment_that_breaks_stops_the_run_with_a_checkpoint(tmp_path, capsys):
    # max_steps of the wrong type: PointEnv's step() raises when it compares it; the first evaluation (after
    # pre-training) meets it, and the pre-training is kept in a checkpoint for --resume
    out = tmp_path / "run"
    code = main(train(write_npz(tmp_path / "d.npz"), out, "-p", "env_kwargs={max_steps: many}"))
    err = capsys.readouterr().err.strip()
    assert code == 3 and len(err.splitlines()) == 1
    assert "the evaluation environment's step() raised TypeError" in err and "after pre-training" in err
    assert f"sb3-road train --resume {out}" in err and os.listdir(out / "checkpoints")


def test_a_damaged_run_folder_is_named_on_resume(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(train(write_npz(tmp_path / "d.npz"), out, "--checkpoint-every", "20")) == 0
    capsys.readouterr()
    (checkpoint,) = os.listdir(out / "checkpoints")
    os.remove(out / "checkpoints" / checkpoint / "model.pt")
    before = sorted(os.listdir(out))
    assert main(["train", "--resume", str(out), "--online-steps", "60", "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert "is damaged: it lacks model.pt" in err and len(err.splitlines()) == 1 and sorted(os.listdir(out)) == before
    (out / "config.yml").write_text("seed: [0\n")
    assert main(["train", "--resume", str(out), "--online-steps", "60", "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert "its config.yml does not parse" in err and len(err.splitlines()) == 1


def test_plot_outputs_that_cannot_be_images(tmp_path, capsys):
    run = tmp_path / "run"
    assert main(train(write_npz(tmp_path / "d.npz"), run)) == 0
    (tmp_path / "afile").write_text("")
    (tmp_path / "folder").mkdir()
    cases = [
        ([str(tmp_path / "afile" / "f.png")], "is a file, not a folder"),
        ([str(tmp_path / "folder")], "is a folder: give the path of an image file"),
        ([""], "give the path of an image file"),
        ([str(tmp_path / "a.png"), "--kind", "aggregate", "--reps", "0"], "--reps) must be a whole number"),
    ]
    capsys.readouterr()
    for out, message in cases:
        assert main(["plot", str(run), "--out", *out]) == 2
        err = capsys.readouterr().err.strip()
        assert message in err and len(err.splitlines()) == 1
    assert sorted(os.listdir(tmp_path)) == ["afile", "d.npz", "folder", "run"] and not os.listdir(tmp_path / "folder")


@pytest.mark.parametrize("dataset_id", ["noversion-id", "bad id-v0", "../../escape-v0", "/absolute/x-v0"])
def test_collect_refuses_an_id_that_is_not_a_minari_id_before_writing(tmp_path, monkeypatch, capsys, dataset_id):
    store = tmp_path / "store" / "minari"
    store.mkdir(parents=True)
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(store))
    argv = ["collect", "pointmaze-umaze-diverse", "--steps", "20", "--dataset-id", dataset_id, "--no-progress"]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert f"--dataset-id {dataset_id!r} is not a Minari id" in err
    assert not os.listdir(store) and sorted(os.listdir(tmp_path)) == ["store"] and os.listdir(tmp_path / "store") == ["minari"]


def test_a_run_inside_another_run_or_at_a_file_is_refused(tmp_path, capsys):
    run = tmp_path / "run"
    assert main(train(write_npz(tmp_path / "d.npz"), run)) == 0
    (tmp_path / "afile").write_text("")
    capsys.readouterr()
    cases = (
        (run / "sub", f"is inside the run folder {run}"),
        (tmp_path / "afile", "is a file"),
        (tmp_path / "afile" / "x", "is a file"),
    )
    for out, message in cases:
        assert main(train(tmp_path / "d.npz", out)) == 2
        err = capsys.readouterr().err.strip()
        assert message in err and len(err.splitlines()) == 1
    assert not (run / "sub").exists()
