"""The study's grid runner (benchmarks/study/run_study.py): which command each run of the grid gets."""

import importlib.util
import os
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture(scope="module")
def run_study():
    spec = importlib.util.spec_from_file_location("run_study", os.path.join(ROOT, "benchmarks", "study", "run_study.py"))
    module = importlib.util.module_from_spec(spec)
    sys.modules["run_study"] = module  # its dataclasses look their module up there
    spec.loader.exec_module(module)
    yield module
    sys.modules.pop("run_study", None)


def _touch(folder, *names):
    os.makedirs(folder, exist_ok=True)
    for name in names:
        with open(os.path.join(folder, name), "w") as file:
            file.write("x\n")


def test_a_killed_run_is_resumed_and_a_new_one_started(run_study, tmp_path):
    protocol, preset = run_study.load_protocol(os.path.join(ROOT, "benchmarks", "study", "protocol.yml"), "cpu")
    grid = run_study.cells(protocol, ["pointmaze-medium-diverse"], ["calql"], ["road", "fixed:0.3"], [0])
    jobs = run_study.make_jobs(protocol, preset, grid, str(tmp_path), "all")
    by_name = {job.name: job for job in jobs}
    pretrain = by_name["pretrain pointmaze-medium-diverse calql s0"]
    road = by_name["finetune pointmaze-medium-diverse calql road s0"]
    fixed = by_name["finetune pointmaze-medium-diverse calql fixed:0.3 s0"]
    assert len(jobs) == 3
    assert road.depends_on is pretrain and fixed.depends_on is pretrain
    # nothing there yet: the job's own arguments, into its folder
    assert run_study.train_args(road) == [*road.args, "--out", road.out]
    assert "--pretrained" in road.args and road.args[road.args.index("--mixing") + 1] == "road"
    # killed mid-run (the folder holds config.yml and the RUNNING marker): `sb3-road train --resume` goes on with it
    _touch(road.out, "config.yml", "progress.csv", "RUNNING")
    assert run_study.train_args(road) == ["--resume", road.out]
    assert not run_study.finished(road.out)
    # finished: skipped by the runner (the run files and the summary, no marker)
    _touch(fixed.out, "config.yml", "progress.csv", "model.zip", "summary.yml")
    assert run_study.finished(fixed.out)
