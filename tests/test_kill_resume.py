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


def kill_and_resume(args, out, kills, rng, max_delay):
    """Start the run, SIGKILL it ``kills`` times at random moments after it began, then let it finish."""
    delays, phases, done = [], [], 0
    proc = start(args)
    while True:
        if done < kills:
            deadline = time.time() + 120
            while proc.poll() is None and not os.path.isfile(os.path.join(out, "RUNNING")) and time.time() < deadline:
                time.sleep(0.05)
            delay = rng.uniform(0.0, max_delay)
            time.sleep(delay)
            if proc.poll() is None:
                proc.send_signal(signal.SIGKILL)
                proc.wait()
                delays.append(round(delay, 2))
                last = latest_checkpoint(os.path.join(out, "checkpoints"))
                phases.append("none" if last is None else "online" if read_manifest(last)["num_timesteps"] else "offline")
                done += 1
                proc = start(["train", "--resume", str(out), "--no-progress"])
                continue
        _, err = proc.communicate(timeout=600)
        assert proc.returncode == 0, err.decode()[-2000:]
        counts = {phase: phases.count(phase) for phase in ("none", "offline", "online")}
        print(f"\nthe last checkpoint before each kill: {counts} (none: killed before the first checkpoint)")
        return delays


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


def kill_resume_cycles(tmp_path, kills, offline_steps, online_steps, max_delay, seed):
    dataset = str(tmp_path / "point.npz")
    make_point_dataset(n_episodes=10).to_npz(dataset)
    reference, resumed = tmp_path / "reference", tmp_path / "resumed"
    assert main(run_args(dataset, reference, offline_steps, online_steps)) == 0  # uninterrupted, in this process
    delays = kill_and_resume(
        run_args(dataset, resumed, offline_steps, online_steps), resumed, kills, random.Random(seed), max_delay
    )
    lost = compare_runs(str(reference), str(resumed), online_steps)
    print(f"\nkill-and-resume: {len(delays)} kills at {delays} s after the run began; transitions lost: {lost}")
    return delays, lost


def test_kill_and_resume_small(tmp_path):
    # one kill early (often in pre-training), one later (often online)
    delays, lost = kill_resume_cycles(tmp_path, kills=2, offline_steps=60, online_steps=150, max_delay=2.5, seed=0)
    assert len(delays) == 2 and lost == 0


@pytest.mark.expensive
def test_kill_and_resume_20_cycles(tmp_path):
    seed = int(os.environ.get("SB3_ROAD_KILL_SEED", "12"))
    delays, lost = kill_resume_cycles(tmp_path, kills=20, offline_steps=300, online_steps=1500, max_delay=3.0, seed=seed)
    assert len(delays) == 20 and lost == 0
