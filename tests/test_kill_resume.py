"""
Kill ``sb3-road train`` with SIGKILL at random points, resume it with ``--resume`` until it finishes, and compare
the result with the same run uninterrupted: the same progress.csv rows, the same mixing history and bandit counts,
the same final weights and the same online replay buffer (no transition lost or duplicated).
"""

import csv
import io
import json
import os
import random
import signal
import subprocess
import sys
import time
import zipfile

import numpy as np
import pytest
import torch as th
import yaml
from tests.conftest import POINT_ENV_ID, make_point_dataset

from sb3_road.cli import main
from sb3_road.common.checkpoints import latest_checkpoint, read_manifest

th.set_num_threads(1)

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
#: the CLI in a fresh process, with the test environment registered
RUNNER = "import sys, tests.conftest; from sb3_road.cli import main; sys.exit(main(sys.argv[1:]))"


def run_args(dataset, out, offline_steps, online_steps):
    return [
        "train", "--env", POINT_ENV_ID, "--dataset", dataset, "--offline-steps", str(offline_steps),
        "--online-steps", str(online_steps), "--eval-every", "100", "--eval-episodes", "2", "--seed", "4",
        "--checkpoint-every", "25", "--deterministic", "--out", str(out), "--no-progress",
        "-p", "mixing_kwargs={update_every_steps: 20, reward: return}", "-p", "batch_size=16", "-p", "cql_n_actions=2",
        "-p", "policy_kwargs={net_arch: [16, 16]}", "-p", "learning_starts=30",
    ]  # fmt: skip


def start(args):
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=os.pathsep.join([REPO, os.environ.get("PYTHONPATH", "")]))
    return subprocess.Popen(
        [sys.executable, "-c", RUNNER, *args], cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE
    )


def progress(out):
    """Offline gradient steps plus online env steps of the run's last complete checkpoint (0 without one)."""
    last = latest_checkpoint(os.path.join(out, "checkpoints"))
    if last is None:
        return 0
    manifest = read_manifest(last)
    return manifest["offline_gradient_steps"] + manifest["num_timesteps"]


def running_pid(out):
    try:
        with open(os.path.join(out, "RUNNING")) as file:
            return int(file.readline().split()[1])
    except (OSError, IndexError, ValueError):
        return None


def kill_and_resume(args, out, targets, rng, jitter):
    """
    Start the run; for each target (offline + online steps), wait until the process has begun its run and the run's
    checkpoints reach the target, wait a random 0 to ``jitter`` seconds more (the kill lands anywhere between two
    checkpoints, or while one is written), SIGKILL it and resume; then let the last process finish.

    :return: the progress (in steps) at each kill and the phase of the last checkpoint before it
    """
    kills = []
    proc = start(args)
    for target in targets:
        deadline = time.time() + 300
        while proc.poll() is None and time.time() < deadline and (running_pid(out) != proc.pid or progress(out) < target):
            time.sleep(0.02)
        time.sleep(rng.uniform(0.0, jitter))
        if proc.poll() is not None:
            break  # finished before this kill point
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        last = latest_checkpoint(os.path.join(out, "checkpoints"))
        phase = "none" if last is None else "online" if read_manifest(last)["num_timesteps"] else "offline"
        kills.append((progress(out), phase))
        proc = start(["train", "--resume", str(out), "--no-progress"])
    _, err = proc.communicate(timeout=600)
    assert proc.returncode == 0, err.decode()[-2000:]
    return kills


def progress_rows(run):
    with open(os.path.join(run, "progress.csv"), newline="") as file:
        rows = list(csv.DictReader(file))
    # wall-clock columns differ between any two runs
    return [
        {
            k: v
            for k, v in row.items()
            if k in ("time/total_timesteps", "time/offline_gradient_steps") or not k.startswith("time/")
        }
        for row in rows
    ]


def final_weights(run):
    with zipfile.ZipFile(os.path.join(run, "model.zip")) as archive:
        return th.load(io.BytesIO(archive.read("policy.pth")), weights_only=False)


def online_buffer(run):
    with np.load(os.path.join(latest_checkpoint(os.path.join(run, "checkpoints")), "replay_buffer.npz")) as arrays:
        return {name: arrays[name] for name in arrays.files}


def compare_runs(reference, resumed, online_steps):
    """:return: the number of the reference's online transitions that the resumed run lacks"""
    for run in (reference, resumed):
        assert yaml.safe_load(open(os.path.join(run, "summary.yml")))["status"] == "finished"
        assert not os.path.exists(os.path.join(run, "RUNNING"))
        leftovers = [n for _, dirs, files in os.walk(run) for n in dirs + files if ".tmp-" in n or n.startswith(".")]
        assert leftovers == []
    expected_rows, rows = progress_rows(reference), progress_rows(resumed)
    assert len(rows) == len(expected_rows) and rows == expected_rows  # no row missing or written twice
    for name in ("mixing_history.csv",):
        assert open(os.path.join(resumed, name)).read() == open(os.path.join(reference, name)).read()
    counts = [json.load(open(os.path.join(run, "mixing_state.json")))["strategy"]["counts"] for run in (reference, resumed)]
    assert counts[0] == counts[1] and sum(counts[0]) > 0  # no bandit round lost or counted twice
    expected, got = final_weights(reference), final_weights(resumed)
    assert all(th.equal(expected[k], got[k]) for k in expected)
    reference_buffer, buffer = online_buffer(reference), online_buffer(resumed)
    assert int(buffer["pos"]) == int(reference_buffer["pos"]) == online_steps
    rows_of = {name: buffer[name].reshape(online_steps, -1) for name in ("observations", "actions", "rewards", "dones")}
    lost = 0
    for idx in range(online_steps):
        if not all(np.array_equal(rows_of[n][idx], reference_buffer[n].reshape(online_steps, -1)[idx]) for n in rows_of):
            lost += 1
    return lost


def kill_resume_cycles(tmp_path, targets, offline_steps, online_steps, jitter, seed):
    dataset = str(tmp_path / "point.npz")
    make_point_dataset(n_episodes=10).to_npz(dataset)
    reference, resumed = tmp_path / "reference", tmp_path / "resumed"
    assert main(run_args(dataset, reference, offline_steps, online_steps)) == 0  # uninterrupted, in this process
    args = run_args(dataset, resumed, offline_steps, online_steps)
    kills = kill_and_resume(args, str(resumed), targets, random.Random(seed), jitter)
    lost = compare_runs(str(reference), str(resumed), online_steps)
    phases = {phase: sum(p == phase for _, p in kills) for phase in ("none", "offline", "online")}
    print(
        f"\nkill-and-resume: {len(kills)} kills, at steps {[s for s, _ in kills]} (offline + online) of the last checkpoint;"
    )
    print(f"the phase of the last checkpoint before each kill: {phases}; transitions lost: {lost}")
    return kills, lost


def test_kill_and_resume_small(tmp_path):
    # one kill point in pre-training, one in the online phase
    rng = random.Random(0)
    targets = [rng.uniform(0, 100), 300 + rng.uniform(0, 100)]
    kills, lost = kill_resume_cycles(tmp_path, targets, offline_steps=300, online_steps=150, jitter=0.2, seed=0)
    assert [phase for _, phase in kills] == ["offline", "online"] and lost == 0


def test_checkpoints_leave_the_run_unchanged(tmp_path):
    # the study adds checkpoints (run_study.py --checkpoint-every) to a grid whose first runs had none: a run with
    # them must learn, act and choose exactly as the same run without them
    dataset = str(tmp_path / "point.npz")
    make_point_dataset(n_episodes=10).to_npz(dataset)
    runs = {every: tmp_path / f"every{every}" for every in ("0", "25")}
    for every, out in runs.items():
        args = run_args(dataset, out, 300, 150)
        args[args.index("--checkpoint-every") + 1] = every
        assert main(args) == 0
    # the checkpointed run did checkpoint: its pre-training ran in chunks of 25 steps, one logged row each
    for every, out in runs.items():
        assert yaml.safe_load(open(out / "config.yml"))["checkpoint_every"] == int(every)
    offline_rows = {
        every: sum(1 for row in csv.DictReader(open(out / "progress.csv")) if row.get("time/offline_gradient_steps"))
        for every, out in runs.items()
    }
    assert offline_rows["25"] >= 300 // 25 > offline_rows["0"]
    reference, checkpointed = final_weights(runs["0"]), final_weights(runs["25"])
    assert reference.keys() == checkpointed.keys() and all(th.equal(reference[k], checkpointed[k]) for k in reference)
    buffers = [online_buffer(out) for out in runs.values()]
    assert all(np.array_equal(buffers[0][name], buffers[1][name]) for name in ("observations", "actions", "rewards"))
    histories = [open(os.path.join(out, "mixing_history.csv")).read() for out in runs.values()]
    assert histories[0] == histories[1] and histories[0].count("\n") > 2

    def evaluations(out):  # the offline phase in chunks logs a row per chunk: the evaluations must be the same
        rows = csv.DictReader(open(os.path.join(out, "progress.csv")))
        return [(row["time/total_timesteps"], row["eval/mean_reward"]) for row in rows if row.get("eval/mean_reward")]

    assert evaluations(runs["0"]) == evaluations(runs["25"]) and len(evaluations(runs["0"])) == 3


@pytest.mark.expensive
def test_kill_and_resume_20_cycles(tmp_path):
    seed = int(os.environ.get("SB3_ROAD_KILL_SEED", "12"))
    rng = random.Random(seed)
    offline_steps, online_steps = 400, 1600
    targets = sorted(rng.uniform(0, offline_steps + online_steps - 50) for _ in range(20))
    kills, lost = kill_resume_cycles(tmp_path, targets, offline_steps, online_steps, jitter=1.0, seed=seed)
    assert len(kills) == 20 and lost == 0
    assert {phase for _, phase in kills} >= {"offline", "online"}
