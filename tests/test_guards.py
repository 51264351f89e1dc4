import collections
import os

import gymnasium as gym
import numpy as np
import pytest
import torch as th
import yaml
from tests.conftest import PointEnv

from sb3_road.cli import main
from sb3_road.common.checkpoints import latest_checkpoint, read_manifest

th.set_num_threads(1)

TINY = ["-p", "batch_size=16", "-p", "cql_n_actions=2", "-p", "policy_kwargs={net_arch: [16, 16]}"]


class FaultyPointEnv(PointEnv):
    """PointEnv whose reward turns NaN, or whose step raises, from a given total step on (set on the class)."""

    nan_from: int | None = None
    raise_at: int | None = None
    steps_taken = 0

    def step(self, action):
        cls = type(self)
        cls.steps_taken += 1
        if cls.raise_at is not None and cls.steps_taken == cls.raise_at:
            raise RuntimeError("simulator lost contact")
        obs, reward, terminated, truncated, info = super().step(action)
        if cls.nan_from is not None and cls.steps_taken >= cls.nan_from:
            reward = float("nan")
        return obs, reward, terminated, truncated, info


FAULTY_ID = "sb3_road_test/FaultyPoint-v0"
if FAULTY_ID not in gym.registry:
    gym.register(FAULTY_ID, entry_point=FaultyPointEnv)


@pytest.fixture(autouse=True)
def reset_faults():
    FaultyPointEnv.nan_from = FaultyPointEnv.raise_at = None
    FaultyPointEnv.steps_taken = 0
    yield
    FaultyPointEnv.nan_from = FaultyPointEnv.raise_at = None


def train(dataset, out, *extra, env=FAULTY_ID):
    return [
        "train", "--env", env, "--dataset", dataset, "--offline-steps", "10", "--online-steps", "100",
        "--eval-every", "0", "--eval-episodes", "1", "--out", str(out), "--no-progress", "--checkpoint-every", "20",
        "-p", "mixing_kwargs={update_every_steps: 20, reward: return}", *TINY, *extra,
    ]  # fmt: skip


def run(capsys, argv):
    code = main(argv)
    return code, capsys.readouterr().err.strip()


def test_nan_loss_stops_the_run_and_keeps_the_last_good_checkpoint(tmp_path, npz_dataset, capsys):
    out = tmp_path / "run"
    FaultyPointEnv.nan_from = 20 + 45  # online step 45 (the evaluation at online step 0 takes 20 steps first)
    # without a mixing strategy: a NaN episode return is refused by the bandit itself (as a bad reward)
    code, err = run(capsys, train(npz_dataset, out, "--mixing", "buffer"))
    assert code == 3, err
    assert "stopped:" in err and "train/" in err and "not finite" in err and "last good checkpoint" in err, err
    assert len(err.splitlines()) == 1
    last = latest_checkpoint(str(out / "checkpoints"))
    assert last in err and read_manifest(last)["num_timesteps"] <= 45
    state = th.load(os.path.join(last, "model.pt"), weights_only=False)
    assert all(bool(th.isfinite(v).all()) for v in state["params"]["policy"].values())
    assert (out / "RUNNING").exists() and not (out / "summary.yml").exists()


def test_max_q_guard(tmp_path, npz_dataset, capsys):
    code, err = run(capsys, train(npz_dataset, tmp_path / "run", "--max-q", "1e-9"))
    assert code == 3 and "above --max-q 1e-09" in err and ("train/q_" in err or "train/td_target" in err), err
    code, err = run(capsys, train(npz_dataset, tmp_path / "run2", "--max-q", "-1"))
    assert code == 2 and "'max_q' must be a positive number" in err
    assert not (tmp_path / "run2").exists()


def test_env_exception_checkpoints_before_exit_and_resumes(tmp_path, npz_dataset, capsys):
    out = tmp_path / "run"
    FaultyPointEnv.raise_at = 20 + 57  # online step 57 (the evaluation at online step 0 takes 20 steps first)
    code, err = run(capsys, train(npz_dataset, out))
    assert code == 3, err
    assert "simulator lost contact" in err and "a checkpoint was written" in err and "--resume" in err, err
    last = latest_checkpoint(str(out / "checkpoints"))
    assert read_manifest(last)["num_timesteps"] == 56  # the steps done before the failing one
    FaultyPointEnv.raise_at = None  # the environment is fixed
    with pytest.warns(UserWarning, match="could not be rebuilt"):
        code, err = run(capsys, ["train", "--resume", str(out), "--no-progress"])
    assert code == 0, err
    summary = yaml.safe_load((out / "summary.yml").read_text())
    assert summary["status"] == "finished" and summary["online_steps"] == 100
    with np.load(os.path.join(latest_checkpoint(str(out / "checkpoints")), "replay_buffer.npz")) as buffer:
        assert int(buffer["pos"]) == 100  # no transition lost or duplicated


def test_disk_full_and_unwritable_out_fail_at_start(tmp_path, npz_dataset, capsys, monkeypatch):
    import sb3_road.training

    usage = collections.namedtuple("usage", "total used free")
    real = sb3_road.training.shutil.disk_usage
    # the disk's free space is what the test controls: the checks themselves are the code under test
    monkeypatch.setattr(sb3_road.training.shutil, "disk_usage", lambda path: usage(2**30, 2**30 - 2**20, 2**20))
    code, err = run(capsys, train(npz_dataset, tmp_path / "run"))
    assert code == 2 and "MiB free" in err and "free some space or choose a folder on another disk" in err, err
    assert not (tmp_path / "run").exists()

    calls = []

    def shrinking(path):
        calls.append(path)
        return real(path) if len(calls) == 1 else usage(2**30, 2**30 - 2**20, 2**20)

    monkeypatch.setattr(sb3_road.training.shutil, "disk_usage", shrinking)
    code, err = run(capsys, train(npz_dataset, tmp_path / "run"))
    assert code == 3 and "MiB free and the next checkpoint needs" in err, err
    monkeypatch.setattr(sb3_road.training.shutil, "disk_usage", real)

    (tmp_path / "file.txt").write_text("x")
    code, err = run(capsys, train(npz_dataset, tmp_path / "file.txt" / "run"))
    assert code == 2 and "cannot be written" in err, err


def test_a_checkpoint_that_cannot_be_written_stops_the_run(tmp_path, npz_dataset):
    import shutil

    from sb3_road.common.checkpoints import checkpoint_name
    from sb3_road.common.guards import TrainingStopped
    from sb3_road.training import train_run

    out = tmp_path / "run"

    def break_the_folder(path, result):
        if os.path.basename(path) == checkpoint_name(10, 20):  # the checkpoints folder becomes a file
            shutil.rmtree(out / "checkpoints")
            (out / "checkpoints").write_text("not a folder")

    config = dict(
        env=FAULTY_ID, dataset=npz_dataset, offline_steps=10, online_steps=60, eval_every=0, eval_episodes=1,
        checkpoint_every=20, batch_size=16, cql_n_actions=2, policy_kwargs={"net_arch": [16, 16]},
        mixing_kwargs={"update_every_steps": 20, "reward": "return"},
    )  # fmt: skip
    with pytest.raises(TrainingStopped, match=r"Could not write the checkpoint .*ckpt-0000000010-000000000040"):
        train_run(config, out=str(out), progress_bar=False, on_checkpoint=break_the_folder)
    assert (out / "RUNNING").exists()
