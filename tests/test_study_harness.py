"""The study's scripts: which command each run of the grid gets (run_study.py), and what the summary reads (summarize.py)."""

import csv
import importlib.util
import math
import os
import shlex
import shutil
import socket
import subprocess
import sys
import tarfile

import numpy as np
import pytest
import yaml

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _load_script(name):
    """:return: ``benchmarks/study/NAME.py`` as a module, registered in ``sys.modules`` (dataclasses look it up there)"""
    spec = importlib.util.spec_from_file_location(name, os.path.join(ROOT, "benchmarks", "study", f"{name}.py"))
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def run_study():
    yield _load_script("run_study")
    sys.modules.pop("run_study", None)


def _touch(folder, *names):
    os.makedirs(folder, exist_ok=True)
    for name in names:
        with open(os.path.join(folder, name), "w") as file:
            file.write("x\n")


def test_a_killed_run_is_resumed_and_a_new_one_started(run_study, tmp_path, capsys):
    protocol, preset = run_study.load_protocol(os.path.join(ROOT, "benchmarks", "study", "protocol.yml"), "cpu")
    grid = run_study.cells(protocol, ["pointmaze-medium-diverse"], ["calql"], ["road:bonus=paper", "fixed:0.3"], [0])
    jobs = run_study.make_jobs(protocol, preset, grid, str(tmp_path), "all")
    by_name = {job.name: job for job in jobs}
    pretrain = by_name["pretrain pointmaze-medium-diverse calql s0"]
    road = by_name["finetune pointmaze-medium-diverse calql road:bonus=paper s0"]
    fixed = by_name["finetune pointmaze-medium-diverse calql fixed:0.3 s0"]
    assert len(jobs) == 3
    assert road.depends_on is pretrain and fixed.depends_on is pretrain
    # nothing there yet: the job's own arguments, into its folder
    assert run_study.train_args(road) == [*road.args, "--out", road.out]
    assert "--pretrained" in road.args and road.args[road.args.index("--mixing") + 1] == "road:bonus=paper"
    # killed mid-run (the folder holds config.yml and the RUNNING marker): `sb3-road train --resume` goes on with it
    _touch(road.out, "config.yml", "progress.csv", "RUNNING")
    assert run_study.train_args(road) == ["--resume", road.out]
    assert not run_study.finished(road.out)
    # finished: skipped by the runner (the run files and the summary, no marker)
    _touch(fixed.out, "config.yml", "progress.csv", "model.zip", "summary.yml")
    assert run_study.finished(fixed.out)
    # --dry-run prints what the runner would do with each: start the pre-training, resume ROAD, skip fixed:0.3
    filters = ["--tasks", "pointmaze-medium-diverse", "--backbones", "calql", "--methods", "road:bonus=paper", "fixed:0.3"]
    assert run_study.main(["--dry-run", "--out", str(tmp_path), *filters, "--seeds", "0"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == 3
    started = shlex.split(lines[0])[2:]  # the job's own arguments (with the preset's --checkpoint-every), into its folder
    assert started[: len(pretrain.args)] == pretrain.args and started[-2:] == ["--out", pretrain.out]
    assert sorted(lines[1:]) == sorted(
        [
            shlex.join(["sb3-road", "train", "--resume", road.out, "--checkpoint-every", str(preset["eval_every"])]),
            f"# finished, skipped: {fixed.name} ({fixed.out})",
        ]
    )
    # ROAD's run is alive (its marker names a live process of this host): --dry-run says it is left alone
    sleeper = subprocess.Popen(["sleep", "30"])
    try:
        with open(os.path.join(road.out, "RUNNING"), "w") as file:
            file.write(f"pid {sleeper.pid}\nhost {socket.gethostname()}\nstarted now\n")
        assert run_study.main(["--dry-run", "--out", str(tmp_path), *filters, "--seeds", "0"]) == 0
        lines = capsys.readouterr().out.splitlines()
        assert f"# running now (pid {sleeper.pid}), not started again: {road.name} ({road.out})" in lines
    finally:
        sleeper.kill()
        sleeper.wait()


def test_every_run_checkpoints_at_each_evaluation_unless_told_otherwise(run_study, tmp_path, capsys):
    # a session's end kills the two runs in flight: without checkpoints a 10,000-step door run began again from 0
    from sb3_road.cli import _train_overrides, build_parser

    protocol, preset = run_study.load_protocol(os.path.join(ROOT, "benchmarks", "study", "protocol.yml"), "cpu")
    grid = run_study.cells(protocol, ["door-cloned"], ["calql"], ["road:bonus=ucb1"], [0])
    assert run_study.main(["--dry-run", "--tasks", "door-cloned", "--backbones", "calql", "--methods", "fixed:0.3"]) == 0
    commands = [shlex.split(line)[2:] for line in capsys.readouterr().out.splitlines()]  # as a shell would read them
    assert len(commands) == 2 * len(preset["seeds"])  # a pre-training and a fine-tuning per seed
    for command in commands:  # read by the CLI's own parser
        assert _train_overrides(build_parser().parse_args(["train", *command]))["checkpoint_every"] == preset["eval_every"]
    assert run_study.main(["--dry-run", "--tasks", "door-cloned", "--checkpoint-every", "0", "--seeds", "0"]) == 0
    assert "--checkpoint-every" not in capsys.readouterr().out
    jobs = run_study.make_jobs(protocol, preset, grid, str(tmp_path), "all", checkpoint_every=250)
    assert all(job.args[job.args.index("--checkpoint-every") + 1] == "250" for job in jobs)
    # a run killed before it had checkpoints is resumed with them (a key that --resume may change)
    _touch(jobs[-1].out, "config.yml", "progress.csv", "RUNNING")
    args = build_parser().parse_args(["train", *run_study.train_args(jobs[-1])])
    assert args.resume == jobs[-1].out and _train_overrides(args) == {"checkpoint_every": 250}
    from sb3_road.training import RESUMABLE_KEYS

    assert "checkpoint_every" in RESUMABLE_KEYS


def test_the_sweep_grid_of_the_study_runs_the_configurations_of_run_study(run_study):
    # zoo_configs/experiments/study-cpu.yml is the protocol's Cal-QL main block as a sweep: every cell and every shared
    # pre-training must resolve to what `sb3-road train` resolves run_study.py's command for it to
    from sb3_road.cli import _train_overrides, build_parser
    from sb3_road.config import resolve_config
    from sb3_road.sweep import load_grid, shared_pretrainings

    grid = load_grid(os.path.join(ROOT, "zoo_configs", "experiments", "study-cpu.yml"))
    cells = grid.cells()
    pretrainings, pretraining_of = shared_pretrainings(grid, cells)
    protocol, preset = run_study.load_protocol(os.path.join(ROOT, "benchmarks", "study", "protocol.yml"), "cpu")
    main_block = next(block for block in protocol["grid"] if block["methods"] == "main" and block["backbones"] == ["calql"])
    study = run_study.cells(protocol, main_block["tasks"], ["calql"], protocol["methods"]["main"], preset["seeds"])
    jobs = {job.name: job for job in run_study.make_jobs(protocol, preset, study, "grid", "all", preset["eval_every"])}

    def resolved(job):
        args = build_parser().parse_args(["train", *job.args, "--out", job.out])
        config = resolve_config(args.config, _train_overrides(args), args.env, use_domain_defaults=True)
        return {key: value for key, value in config.items() if key != "pretrained"}

    assert len(cells) == len(jobs) - len(pretrainings) == 7 * 11 * 5 and len(pretrainings) == 7 * 5
    for cell in cells:
        job = jobs[f"finetune {cell.config['task']} calql {cell.config['mixing']} s{cell.config['seed']}"]
        assert {key: value for key, value in cell.config.items() if key != "pretrained"} == resolved(job), cell.name
        assert job.depends_on.name == f"pretrain {cell.config['task']} calql s{cell.config['seed']}"
        assert pretraining_of[cell.name] == f"pretrain-{cell.config['task']}-calql-s{cell.config['seed']}"
    for pretraining in pretrainings:
        job = jobs[f"pretrain {pretraining.config['task']} calql s{pretraining.config['seed']}"]
        assert pretraining.config == {**resolved(job), "pretrained": None}, pretraining.name


@pytest.fixture(scope="module")
def summarize():
    yield _load_script("summarize")
    sys.modules.pop("summarize", None)


def _run_folder(folder, seed, scores, online_steps=10, pretrained=None):
    os.makedirs(folder)
    config = {"seed": seed, "mixing": "road", "online_steps": online_steps, "pretrained": pretrained}
    with open(os.path.join(folder, "config.yml"), "w") as file:
        yaml.safe_dump(config, file)
    with open(os.path.join(folder, "summary.yml"), "w") as file:
        yaml.safe_dump({"status": "finished", "online_steps": online_steps, "wall_time_s": 1.0}, file)
    with open(os.path.join(folder, "progress.csv"), "w") as file:
        file.write("time/total_timesteps,eval/normalized_score\n")
        file.writelines(f"{step},{score}\n" for step, score in scores)


def test_the_grid_runs_seed_by_seed_across_blocks(run_study):
    # road:bonus=ucb1 is in the main block, the c rows in the sensitivity block: a grid cut short must still have
    # every selected method on its first seeds, not one block's five seeds and nothing of the next
    protocol, _ = run_study.load_protocol(os.path.join(ROOT, "benchmarks", "study", "protocol.yml"), "cpu")
    methods = ["road:bonus=ucb1", "road:bonus=paper:c=0.1", "road:bonus=ucb1:c=2"]
    grid = run_study.cells(protocol, ["pointmaze-large-diverse"], ["calql"], methods, [0, 1, 2])
    assert [(run_study.method_entry(method)[0], seed) for _, _, method, seed in grid] == [
        (method, seed) for seed in (0, 1, 2) for method in methods
    ]


def test_block_order_runs_the_main_blocks_seeds_before_the_appendix_rows(run_study, tmp_path, capsys):
    # door-cloned: the main block's seeds first, so that a seed's appendix rows do not delay the next seed's main block
    protocol, _ = run_study.load_protocol(os.path.join(ROOT, "benchmarks", "study", "protocol.yml"), "cpu")
    methods = ["fixed:0.3", "road:bonus=ucb1", "delayed-ucb:bonus=paper"]
    grid = run_study.cells(protocol, ["door-cloned"], ["calql"], methods, [0, 1], order="block")
    assert [(run_study.method_entry(method)[0], seed) for _, _, method, seed in grid] == [
        ("fixed:0.3", 0), ("road:bonus=ucb1", 0), ("fixed:0.3", 1), ("road:bonus=ucb1", 1),
        ("delayed-ucb:bonus=paper", 0), ("delayed-ucb:bonus=paper", 1),
    ]  # fmt: skip
    # the same cells as seed by seed, only in another order; and an unknown order is refused
    assert sorted(map(str, grid)) == sorted(map(str, run_study.cells(protocol, ["door-cloned"], ["calql"], methods, [0, 1])))
    with pytest.raises(SystemExit) as raised:
        run_study.main(["--out", str(tmp_path / "grid"), "--order", "task", "--tasks", "door-cloned", "--dry-run"])
    assert raised.value.code == 2 and "--order" in capsys.readouterr().err
    assert not os.path.exists(tmp_path / "grid")


def test_no_workers_is_refused_before_anything_runs(run_study, tmp_path, capsys):
    # --workers 0 used to loop forever: runs were ready but none could start
    with pytest.raises(SystemExit) as raised:
        run_study.main(["--out", str(tmp_path / "grid"), "--workers", "0", "--tasks", "pointmaze-medium-diverse"])
    assert raised.value.code == 2
    assert "--workers 0" in capsys.readouterr().err
    assert not os.path.exists(tmp_path / "grid")


FAKE_CLI = """
import os
import sys


def main():
    out = sys.argv[sys.argv.index("--out") + 1]
    os.makedirs(out, exist_ok=True)
    for name in ("config.yml", "model.zip"):
        open(os.path.join(out, name), "w").close()
    with open(os.path.join(out, "progress.csv"), "w") as file:
        file.write("train/loss,time/fps\\n0.5,100\\n")
    with open(os.path.join(out, "summary.yml"), "w") as file:
        file.write(f"library: {os.path.abspath(__file__)}\\n")
    return 0
"""


def _fake_library(folder):
    """:return: a checkout whose ``sb3-road train`` only writes a finished run's files (the harness is under test)"""
    (folder / "sb3_road").mkdir(parents=True)
    (folder / "sb3_road" / "__init__.py").write_text("")
    (folder / "sb3_road" / "cli.py").write_text(FAKE_CLI)
    shutil.copytree(os.path.join(ROOT, "zoo_configs"), folder / "zoo_configs")
    return folder


def test_library_runs_the_training_processes_on_that_checkout(run_study, tmp_path, capsys, monkeypatch):
    monkeypatch.delenv("PYTHONPATH", raising=False)  # the dry run prints what the runs get: the library alone
    # a block keeps the library it began with: its runs get a frozen checkout's package, the harness runs on main's
    library = _fake_library(tmp_path / "frozen")
    out = tmp_path / "grid"
    filters = ["--tasks", "pointmaze-medium-diverse", "--backbones", "calql", "--methods", "fixed:0.3", "--seeds", "0"]
    assert run_study.main(["--out", str(out), "--library", str(library), "--dry-run", *filters]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == 2 and all(line.startswith(f"PYTHONPATH={library} sb3-road train ") for line in lines)
    assert run_study.main(["--out", str(out), "--library", str(library), "--workers", "2", *filters]) == 0
    summaries = [os.path.join(d, "summary.yml") for d, _, files in os.walk(out) if "summary.yml" in files]
    assert len(summaries) == 2  # the pre-training, then the fine-tuning that waited for it
    for path in summaries:
        with open(path) as file:
            assert yaml.safe_load(file) == {"library": str(library / "sb3_road" / "cli.py")}
    assert all(line.split()[3] == str(library / "zoo_configs" / "calql.yml") for line in lines)  # its config files
    with pytest.raises(SystemExit, match=r"no sb3_road/__init__\.py there"):
        run_study.main(["--out", str(out), "--library", str(tmp_path), "--dry-run", *filters])


def _record(folder, progress):
    """A finished run as ``raw.tar.xz`` brings it back: no model."""
    os.makedirs(folder, exist_ok=True)
    for name, text in (("config.yml", ""), ("progress.csv", progress), ("summary.yml", "status: finished\n")):
        with open(os.path.join(folder, name), "w") as file:
            file.write(text)


def test_a_pretraining_on_record_is_made_again_and_taken_only_if_it_is_the_records_run(
    run_study, tmp_path, capsys, monkeypatch
):
    monkeypatch.delenv("PYTHONPATH", raising=False)  # the dry run prints what the runs get: the library alone
    # a wiped machine keeps the records, not the models: a seed whose block is half run needs its model again
    library = _fake_library(tmp_path / "frozen")
    out = str(tmp_path / "grid")
    task = ["--tasks", "pointmaze-medium-diverse", "--backbones", "calql", "--library", str(library)]
    filters = [*task, "--methods", "fixed:0.3", "road:bonus=ucb1", "--seeds", "0", "1", "2", "--out", out]
    protocol, preset = run_study.load_protocol(os.path.join(ROOT, "benchmarks", "study", "protocol.yml"), "cpu")
    grid = run_study.cells(protocol, ["pointmaze-medium-diverse"], ["calql"], ["fixed:0.3", "road:bonus=ucb1"], [0, 1, 2])
    jobs = {job.name: job for job in run_study.make_jobs(protocol, preset, grid, out, "all")}
    pretrain = {seed: jobs[f"pretrain pointmaze-medium-diverse calql s{seed}"].out for seed in (0, 1, 2)}
    fixed = {seed: jobs[f"finetune pointmaze-medium-diverse calql fixed:0.3 s{seed}"].out for seed in (0, 1, 2)}
    road = {seed: jobs[f"finetune pointmaze-medium-diverse calql road:bonus=ucb1 s{seed}"].out for seed in (0, 1, 2)}
    # seed 0: made again it logs what its record logged (the fake's run); seed 1: another loss; seed 2: both
    # fine-tuning runs on record, so its model is not needed
    _record(pretrain[0], "time/fps,train/loss\n7,0.5\n")
    _record(pretrain[1], "train/loss,time/fps\n0.25,100\n")
    _record(pretrain[2], "train/loss\n0.75\n")
    for run in (fixed[0], fixed[1], fixed[2], road[2]):
        _record(run, "train/loss\n1.0\n")
    assert run_study.main([*filters, "--dry-run"]) == 0
    lines = capsys.readouterr().out.splitlines()
    restore = {seed: os.path.join(out, "restore", os.path.relpath(pretrain[seed], out)) for seed in (0, 1)}
    for seed in (0, 1):
        line = next(line for line in lines if f"--out {restore[seed]} " in line)
        assert line.startswith(f"PYTHONPATH={library} sb3-road train ")
        assert line.endswith(f"&& python {os.path.join(ROOT, 'benchmarks', 'study', 'same_run.py')} {restore[seed]} "
                             f"{pretrain[seed]} --copy-model")  # fmt: skip
    skipped = [line for line in lines if line.startswith("# on record (its model is not kept), skipped: ")]
    assert len(skipped) == 5  # seed 2's pre-training and four fine-tuning runs
    assert run_study.main([*filters, "--workers", "1"]) == 1  # seed 1's pre-training failed
    # seed 0: taken, and its ROAD run ran from it; the runs on record stayed as they were
    assert os.path.isfile(os.path.join(pretrain[0], "model.zip")) and run_study.finished(road[0])
    assert not os.path.exists(os.path.join(fixed[0], "model.zip"))
    # seed 1: not the record's run: its model stays out and its ROAD run never started
    assert not os.path.exists(os.path.join(pretrain[1], "model.zip")) and not os.path.exists(road[1])
    with open(os.path.join(out, "failed.txt")) as file:
        assert "pretrain pointmaze-medium-diverse calql s1" in file.read().split("\t")[0]
    assert not os.path.exists(os.path.join(out, "restore", "pretrain", "pointmaze-medium-diverse", "calql", "s2"))
    # a kill after the run was made again and before it was taken: taken at the next start, not made a third time
    os.remove(os.path.join(pretrain[0], "model.zip"))
    shutil.rmtree(road[0])
    log = os.path.join(out, "logs", "pretrain_pointmaze-medium-diverse_calql_s0.log")
    os.remove(log)
    filters = [*task, "--methods", "road:bonus=ucb1", "--seeds", "0", "--out", out]
    assert run_study.main([*filters, "--workers", "1"]) == 0
    assert os.path.isfile(os.path.join(pretrain[0], "model.zip")) and run_study.finished(road[0])
    assert not os.path.exists(log)


def _write_progress(folder, rows):
    os.makedirs(folder, exist_ok=True)
    with open(os.path.join(folder, "progress.csv"), "w", newline="") as file:
        writer = csv.DictWriter(file, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)


def test_a_run_made_again_restores_the_model_only_where_every_logged_value_is_the_records(tmp_path, capsys):
    same_run = _load_script("same_run")
    record, again = str(tmp_path / "record"), str(tmp_path / "again")
    rows = [
        {"train/q_data": -12.885788917541504, "time/fps": 552, "eval/normalized_score": "", "time/total_timesteps": 1000},
        {"train/q_data": -36.07698822021484, "time/fps": 20, "eval/normalized_score": 0.5, "time/total_timesteps": 2000},
    ]
    _write_progress(record, rows)
    # another column order, another speed, another checkpoint interval: the same run
    _write_progress(again, [{k: row[k] for k in reversed(list(row))} | {"time/fps": 9} for row in rows])
    for folder in (record, again):
        with open(os.path.join(folder, "config.yml"), "w") as file:
            yaml.safe_dump({"seed": 0, "online_steps": 2000, "checkpoint_every": 1000 if folder == record else 0}, file)
    assert same_run.differences(again, record) == []
    _touch(again, "model.zip")
    assert same_run.main([again, record, "--copy-model"]) == 0
    assert os.path.isfile(os.path.join(record, "model.zip")) and "the same run (2 rows" in capsys.readouterr().out
    assert not os.path.exists(os.path.join(record, "model.zip.partial"))
    with pytest.raises(SystemExit):  # the record has its model now: nothing to restore
        same_run.main([again, record, "--copy-model"])
    os.remove(os.path.join(record, "model.zip"))
    # fewer rows: the same run only as a prefix (a run with fewer online steps), never one whose model is taken
    _write_progress(again, rows[:1])
    assert same_run.differences(again, record) == [f"progress.csv has 1 rows in {again} and 2 in {record}"]
    assert same_run.differences(again, record, prefix=True) == []
    with pytest.raises(SystemExit):
        same_run.main([again, record, "--copy-model", "--prefix"])
    # the last digit of one loss differs: not the same run, and the model stays out
    _write_progress(again, [rows[0] | {"train/q_data": -12.885788917541503}, rows[1]])
    assert same_run.main([again, record, "--copy-model"]) == 1
    out = capsys.readouterr().out
    assert "train/q_data: 1 of 2 rows differ, first row 0" in out and not os.path.exists(os.path.join(record, "model.zip"))
    _write_progress(again, [rows[0] | {"train/extra": 1.0}, rows[1]])
    assert same_run.differences(again, record) == [f"column 'train/extra' only in {again}"]
    # another setting in config.yml
    _write_progress(again, rows)
    with open(os.path.join(again, "config.yml"), "w") as file:
        yaml.safe_dump({"seed": 1, "online_steps": 2000}, file)
    assert same_run.differences(again, record) == ["config.yml: seed is 1 / 0"]


def test_summary_reads_each_runs_folder_with_its_own_pretraining(summarize, tmp_path):
    # two sessions pre-trained the same task, backbone and seed; each fine-tuning run is set against its own
    # folder's pre-training, whatever path its config.yml recorded (the folders may have moved)
    for name, pre_score, method in (("study", 0.2, "road"), ("study5", 0.8, "fixed_0.5")):
        _run_folder(tmp_path / name / "pretrain" / "maze" / "calql" / "s0", 0, [(0, pre_score)], online_steps=0)
        _run_folder(
            tmp_path / name / "finetune" / "maze" / "calql" / method / "s0", 0, [(0, pre_score), (10, 1.0)], pretrained="/gone"
        )
    out = tmp_path / "results"
    roots = [str(tmp_path / "study"), str(tmp_path / "study5")]
    assert summarize.main(["--runs", *roots, "--out", str(out)]) == 0
    with open(out / "runs.csv") as file:
        rows = {row["path"]: row for row in csv.DictReader(file)}
    assert set(rows) == {"study/finetune/maze/calql/road/s0", "study5/finetune/maze/calql/fixed_0.5/s0"}
    assert float(rows["study/finetune/maze/calql/road/s0"]["pretrain_score"]) == 0.2
    assert float(rows["study5/finetune/maze/calql/fixed_0.5/s0"]["pretrain_score"]) == 0.8
    with open(out / "tables.md") as file:  # one table per folder: each row's seeds share their pre-training
        headings = [line for line in file if line.startswith("### ")]
    assert headings == ["### maze, calql (`study`)\n", "### maze, calql (`study5`)\n"]
    with open(out / "pretrain.csv") as file:
        assert [(row["runs"], float(row["score"])) for row in csv.DictReader(file)] == [("study", 0.2), ("study5", 0.8)]
    with tarfile.open(out / "raw.tar.xz") as archive:
        names = set(archive.getnames())
    assert "study5/finetune/maze/calql/fixed_0.5/s0/progress.csv" in names
    assert "study/pretrain/maze/calql/s0/config.yml" in names
    # two folders of one name would overwrite each other in the archive
    (tmp_path / "other").mkdir()
    with pytest.raises(SystemExit, match="distinct names"):
        summarize.main(["--runs", roots[0], str(tmp_path / "other" / "study"), "--out", str(out)])


def test_pooled_folders_make_one_table_and_a_seed_in_two_of_them_is_refused(summarize, tmp_path):
    # door's seed 0 ran in study11, seed 1 in study12 (a wiped machine in between): one table of two seeds
    for name, seed, final in (("study11", 0, 0.2), ("study12", 1, 0.6)):
        _run_folder(tmp_path / name / "pretrain" / "door" / "calql" / f"s{seed}", seed, [(0, 0.0)], online_steps=0)
        _run_folder(tmp_path / name / "finetune" / "door" / "calql" / "road" / f"s{seed}", seed, [(0, 0.0), (10, final)])
    roots = [str(tmp_path / "study11"), str(tmp_path / "study12")]
    out = tmp_path / "results"
    assert summarize.main(["--runs", *roots, "--out", str(out)]) == 0
    assert (out / "tables.md").read_text().count("### door, calql") == 2  # unpooled: a table per folder
    assert summarize.main(["--runs", *roots, "--out", str(out), "--pool", "study11", "study12"]) == 0
    text = (out / "tables.md").read_text()
    assert text.count("### door, calql") == 1 and "### door, calql (`study11+study12`)" in text
    assert "| road | 2 | 0.00 ± 0.00 | - | 0.40 ± 0.20 |" in text
    with open(out / "runs.csv") as file:  # each run keeps its own folder
        assert sorted((row["runs"], row["seed"]) for row in csv.DictReader(file)) == [("study11", "0"), ("study12", "1")]
    # seed 0 fine-tuned again in a third session, from its own pre-training: never one table with study11's seed 0
    _run_folder(tmp_path / "study13" / "pretrain" / "door" / "calql" / "s0", 0, [(0, 0.5)], online_steps=0)
    _run_folder(tmp_path / "study13" / "finetune" / "door" / "calql" / "road" / "s0", 0, [(0, 0.5), (10, 0.9)])
    fresh = tmp_path / "fresh"
    with pytest.raises(SystemExit, match="seed 0 of door, calql was fine-tuned in each of study11, study13"):
        summarize.main(["--runs", *roots, str(tmp_path / "study13"), "--out", str(fresh), "--pool", "study11", "study13"])
    assert not fresh.exists()  # refused before anything was written
    # a task of one pooled folder only is named by that folder
    _run_folder(tmp_path / "study12" / "pretrain" / "pen" / "calql" / "s0", 0, [(0, 0.1)], online_steps=0)
    _run_folder(tmp_path / "study12" / "finetune" / "pen" / "calql" / "road" / "s0", 0, [(0, 0.1), (10, 0.3)])
    assert summarize.main(["--runs", *roots, "--out", str(out), "--pool", "study11", "study12"]) == 0
    text = (out / "tables.md").read_text()
    assert "### door, calql (`study11+study12`)" in text and "### pen, calql (`study12`)" in text
    with pytest.raises(SystemExit, match="not among --runs"):
        summarize.main(["--runs", *roots, "--out", str(fresh), "--pool", "study11", "study13"])
    with pytest.raises(SystemExit, match="each in one pool only"):
        summarize.main(["--runs", *roots, "--out", str(fresh), "--pool", "study11", "study12", "--pool", "study12", "study11"])


def test_a_half_run_seed_neither_picks_the_best_fixed_ratio_nor_judges_rows_that_lack_it(summarize):
    # seed 2 of the main block is half run: fixed:0.1 has it, fixed:0.2 not yet; the best fixed ratio is chosen on
    # seeds 0-1, which both ran, and each ROAD row is judged against it on the seeds the two share, once by the final
    # score and once by the area under the curve
    scores = {  # method -> seed -> (final score, AUC)
        "fixed:0.1": {0: (0.2, 0.3), 1: (0.2, 0.3), 2: (1.0, 0.9)},  # best final over its own seeds (0.47): seed 2
        "fixed:0.2": {0: (0.4, 0.2), 1: (0.4, 0.2)},
        "road": {0: (0.9, 0.3), 1: (0.9, 0.3), 2: (0.0, 0.0)},
        "road:bonus=paper": {1: (0.5, 0.5), 2: (0.5, 0.5)},
    }
    rows = [
        {"task": "door", "backbone": "calql", "runs": "study12", "method": method, "seed": seed,
         "pretrain_score": 0.0, "min_first_10pct": 0.0, "final_score": final, "auc": auc}
        for method, by_seed in scores.items()
        for seed, (final, auc) in by_seed.items()
    ]  # fmt: skip
    lines = {line.split(" | ")[0]: line for line in summarize.tables(rows).splitlines() if line.startswith("| ")}
    # by final on seeds 0-1: fixed:0.2 (0.40 against 0.20); by AUC: fixed:0.1 (0.30 against 0.20)
    assert lines["| fixed:0.1"].endswith("| 0.47 ± 0.27 | 0.50 ± 0.20 |  | **best fixed** |")
    assert lines["| fixed:0.2"].endswith("| **best fixed** |  |")
    # by final on seeds 0-1: 0.90 against 0.40 (over all its seeds, 0.60 ± 0.30 would be within noise of fixed:0.1's
    # 0.47 ± 0.27); by AUC on seeds 0-2, which both ran: 0.20 ± 0.10 against 0.50 ± 0.20, within noise
    assert lines["| road"] == (
        "| road | 3 | 0.00 ± 0.00 | 0.00 ± 0.00 | 0.60 ± 0.30 | 0.20 ± 0.10 | above (on seeds 0, 1) | within noise |"
    )
    # it shares seed 1 only with fixed:0.2, seeds 1-2 with fixed:0.1
    assert lines["| road:bonus=paper"].endswith("| n/a (< 2 shared seeds) | within noise (on seeds 1, 2) |")


def test_exact_ties_go_to_the_other_metric_and_a_nan_never_wins(summarize):
    # 0.7+0.8+0.4+0.05+0.85 and 0.65+0.8+0.4+0.1+0.85 are both 2.8, but their float means differ in the last digit
    finals = {"fixed:0.0": [0.7, 0.8, 0.4, 0.05, 0.85], "fixed:0.1": [0.65, 0.8, 0.4, 0.1, 0.85], "fixed:0.2": [0.5] * 5}
    areas = {"fixed:0.0": [0.9] * 5, "fixed:0.1": [0.1] * 5, "fixed:0.2": [math.nan] * 5}
    assert np.mean(finals["fixed:0.0"]) != np.mean(finals["fixed:0.1"])
    rows = [
        {"task": "door", "backbone": "calql", "runs": "study12", "method": method, "seed": seed,
         "pretrain_score": 0.0, "min_first_10pct": 0.0, "final_score": finals[method][seed], "auc": areas[method][seed]}
        for method in finals
        for seed in range(5)
    ]  # fmt: skip
    lines = {line.split(" | ")[0]: line for line in summarize.tables(rows).splitlines() if line.startswith("| ")}
    assert lines["| fixed:0.0"].endswith("| **best fixed** | **best fixed** |")  # the tie goes to its AUC of 0.9
    assert lines["| fixed:0.2"].endswith("|  |  |")  # its NaN areas do not make it the best by AUC
    # no fixed ratio with an area at all: none is best by AUC (the first one was marked before)
    rows = [{**row, "auc": math.nan} for row in rows]
    lines = {line.split(" | ")[0]: line for line in summarize.tables(rows).splitlines() if line.startswith("| ")}
    assert lines["| fixed:0.0"].endswith("| **best fixed** |  |") and lines["| fixed:0.1"].endswith("|  |  |")


def test_a_run_with_a_running_marker_is_not_summarized(summarize, tmp_path):
    # a finished run being resumed to more online steps keeps its old summary.yml while RUNNING is back
    _run_folder(tmp_path / "study" / "pretrain" / "door" / "calql" / "s0", 0, [(0, 0.0)], online_steps=0)
    done = tmp_path / "study" / "finetune" / "door" / "calql" / "road" / "s0"
    going = tmp_path / "study" / "finetune" / "door" / "calql" / "fixed_0.5" / "s0"
    _run_folder(done, 0, [(0, 0.0), (10, 0.5)])
    _run_folder(going, 0, [(0, 0.0), (10, 0.5)])
    (going / "RUNNING").write_text("pid 1\n")
    assert summarize.finished_runs(str(tmp_path / "study"), "finetune") == [str(done)]


def test_a_step_logged_twice_counts_with_its_last_score(summarize, tmp_path):
    # a run killed after an evaluation and resumed from the checkpoint before it logs that step again
    (tmp_path / "progress.csv").write_text(
        "time/total_timesteps,eval/normalized_score\n0,0.1\n1000,0.2\n2000,0.9\n1000,0.3\n2000,0.4\n"
    )
    steps, scores = summarize.evaluations(str(tmp_path))
    assert steps.tolist() == [0, 1000, 2000] and scores.tolist() == [0.1, 0.3, 0.4]


@pytest.fixture(scope="module")
def name_printed_bonus():
    yield _load_script("name_printed_bonus")
    sys.modules.pop("name_printed_bonus", None)


def test_runs_of_the_printed_bonus_get_its_name(name_printed_bonus, tmp_path):
    def run(method_folder, mixing, label=None):
        folder = tmp_path / "study" / "finetune" / "maze" / "calql" / method_folder / "s0"
        folder.mkdir(parents=True)
        (folder / "config.yml").write_text(yaml.safe_dump({"mixing": mixing, "label": label, "seed": 0}))
        (folder / "progress.csv").write_text("x\n")
        return folder

    run("road_c=0.1", "road:c=0.1")
    run("pex_road", "road", "pex+road")
    run("road_bonus=ucb1", "road:bonus=ucb1")
    run("fixed_0.3", "fixed:0.3")
    run("delayed-ucb_1.5", "delayed-ucb:1.5")
    assert name_printed_bonus.main([str(tmp_path / "study")]) == 0
    methods = tmp_path / "study" / "finetune" / "maze" / "calql"
    assert sorted(os.listdir(methods)) == [
        "delayed-ucb_1.5_bonus=paper", "fixed_0.3", "pex_road_bonus=paper", "road_bonus=paper_c=0.1", "road_bonus=ucb1"
    ]  # fmt: skip
    config = yaml.safe_load((methods / "pex_road_bonus=paper" / "s0" / "config.yml").read_text())
    assert (config["mixing"], config["label"]) == ("road:bonus=paper", "pex+road:bonus=paper")
    assert (methods / "pex_road_bonus=paper" / "s0" / "progress.csv").read_text() == "x\n"  # the rest as it was
    config = yaml.safe_load((methods / "delayed-ucb_1.5_bonus=paper" / "s0" / "config.yml").read_text())
    assert config["mixing"] == "delayed-ucb:1.5:bonus=paper"  # the bare value stays first
    assert yaml.safe_load((methods / "road_bonus=ucb1" / "s0" / "config.yml").read_text())["mixing"] == "road:bonus=ucb1"
    # a second pass finds nothing left to rename; a run whose new name is taken is refused before anything moves
    assert name_printed_bonus.main([str(tmp_path / "study")]) == 0
    run("road", "road")
    (methods / "road_bonus=paper" / "s0").mkdir(parents=True)
    with pytest.raises(SystemExit, match="exists already"):
        name_printed_bonus.main([str(tmp_path / "study")])
    assert yaml.safe_load((methods / "road" / "s0" / "config.yml").read_text())["mixing"] == "road"


@pytest.fixture(scope="module")
def arm_gaps():
    yield _load_script("arm_gaps")
    sys.modules.pop("arm_gaps", None)


def test_arm_gaps_against_rewards_worked_by_hand(arm_gaps, tmp_path, capsys):
    cell = tmp_path / "study" / "finetune" / "maze" / "calql"

    def run(method, seed, rewards, finished=True, running=False):
        folder = cell / method / f"s{seed}"
        folder.mkdir(parents=True)
        # the task is named by the run's config.yml, not by its folder
        (folder / "config.yml").write_text(f"task: pointmaze-tiny\nseed: {seed}\nmixing: {method}\n")
        (folder / "progress.csv").write_text("time/total_timesteps,eval/normalized_score\n10,0.5\n")
        (folder / "mixing_history.csv").write_text(
            "step,m,reward\n" + "".join(f"{i},0.3,{r}\n" for i, r in enumerate(rewards))
        )
        if finished:
            (folder / "summary.yml").write_text("status: finished\n")
        if running:  # resumed to more steps: the summary of its last stop, and the marker
            (folder / "RUNNING").write_text("pid 1\n")

    for m, seeds in {"0.1": [[0, 1]], "0.2": [[0], [1]], "0.3": [[1, 0]], "0.4": [[1, 1]], "0.5": [[0, 0]]}.items():
        for seed, rewards in enumerate(seeds):
            run(f"fixed_{m}", seed, rewards)
    run("fixed_0.5", 7, [1, 1, 1, 1], finished=False)  # a run cut short is not counted
    run("fixed_0.5", 8, [1, 1, 1], running=True)  # nor one going on
    run("road_bonus=paper", 0, [0] * 10)
    run("road_bonus=ucb1", 0, [1] * 20)
    out = tmp_path / "gaps.csv"
    assert arm_gaps.main(["--runs", str(tmp_path / "study"), "--out", str(out)]) == 0
    with open(out) as file:
        (row,) = list(csv.DictReader(file))
    # means 0.5, 0.5, 0.5, 1.0, 0.0 (arm 0.2 pools its two seeds); squared deviations 0.5 + 0.5 + 0.5 + 0 + 0 over
    # 5 degrees of freedom (2 rounds per arm, less one each), so sigma^2 = 1.5 / 5 = 0.3
    assert (row["task"], row["backbone"]) == ("pointmaze-tiny", "calql")
    assert [float(row[f"mean_{m}"]) for m in ("0.1", "0.2", "0.3", "0.4", "0.5")] == [0.5, 0.5, 0.5, 1.0, 0.0]
    assert row["rounds_0.5"] == "2"
    assert float(row["sigma"]) == pytest.approx(0.3**0.5, abs=1e-4)
    assert row["best_arm"] == "0.4"
    assert float(row["gap_best_next"]) == 0.5 and float(row["gap_best_worst"]) == 1.0
    assert float(row["rounds_needed_best_next"]) == pytest.approx(8 * 0.3 / 0.25, abs=0.05)
    assert float(row["rounds_needed_best_worst"]) == pytest.approx(8 * 0.3, abs=0.05)
    assert float(row["road_rounds"]) == 15.0 and float(row["road_rounds_per_arm"]) == 3.0
    # about each (arm, seed)'s own mean: 0.5 + 0.5 (arms 0.1 and 0.3) over 4 degrees of freedom (arm 0.2's two
    # one-round seeds have none), so sigma_within_seed^2 = 0.25
    assert float(row["sigma_within_seed"]) == pytest.approx(0.5, abs=1e-4)
    assert float(row["rounds_needed_best_next_within_seed"]) == pytest.approx(8 * 0.25 / 0.25, abs=0.05)
    with pytest.raises(SystemExit):
        arm_gaps.main(["--runs", str(tmp_path)])
    assert "has no finetune/ folder" in capsys.readouterr().err


def test_arm_gaps_pools_the_seeds_of_a_cell_run_in_two_folders(arm_gaps, tmp_path):
    def run(folder, method, seed, rewards):
        run_dir = tmp_path / folder / "finetune" / "door" / "calql" / method / f"s{seed}"
        run_dir.mkdir(parents=True)
        (run_dir / "config.yml").write_text(f"task: door\nseed: {seed}\nmixing: {method}\n")
        (run_dir / "progress.csv").write_text("time/total_timesteps,eval/normalized_score\n10,0.5\n")
        (run_dir / "mixing_history.csv").write_text(
            "step,m,reward\n" + "".join(f"{i},0.3,{r}\n" for i, r in enumerate(rewards))
        )
        (run_dir / "summary.yml").write_text("status: finished\n")

    for m in ("0.1", "0.2", "0.3", "0.4", "0.5"):
        run("study11", f"fixed_{m}", 0, [1, 1])  # seed 0 in one session's folder
        run("study12", f"fixed_{m}", 1, [0, 0] if m != "0.5" else [1, 0])  # seed 1 in the next
    run("study12", "road_bonus=ucb1", 1, [0] * 5)
    folders = [str(tmp_path / "study11"), str(tmp_path / "study12")]
    out = tmp_path / "gaps.csv"
    assert arm_gaps.main(["--runs", *folders, "--pool", "study11", "study12", "--out", str(out)]) == 0
    with open(out) as file:
        (row,) = list(csv.DictReader(file))
    assert row["runs"] == "study11+study12"
    assert [float(row[f"mean_{m}"]) for m in ("0.1", "0.2", "0.3", "0.4", "0.5")] == [0.5, 0.5, 0.5, 0.5, 0.75]
    assert row["rounds_0.1"] == "4" and row["best_arm"] == "0.5" and float(row["road_rounds"]) == 5.0
    assert arm_gaps.main(["--runs", *folders, "--out", str(out)]) == 0  # unpooled: a row per folder
    with open(out) as file:
        assert [(r["runs"], r["mean_0.5"]) for r in csv.DictReader(file)] == [("study11", "1.0"), ("study12", "0.5")]
    with pytest.raises(SystemExit, match="not among --runs"):
        arm_gaps.main(["--runs", folders[0], "--pool", "study11", "study12"])


def test_a_tasks_own_params_replace_the_presets_for_that_task_only(run_study, tmp_path):
    protocol, preset = run_study.load_protocol(os.path.join(ROOT, "benchmarks", "study", "protocol.yml"), "cpu")
    grid = run_study.cells(protocol, ["door-cloned", "pointmaze-medium-diverse"], ["calql"], ["fixed:0.3"], [0])
    jobs = run_study.make_jobs(protocol, preset, grid, str(tmp_path), "all")

    def networks(job):
        pairs = [job.args[i + 1] for i, arg in enumerate(job.args) if arg == "-p"]
        values = [pair for pair in pairs if pair.startswith("policy_kwargs=")]
        assert len(values) == 1, job.args  # one value, never two -p of the same key
        return values[0]

    by_task = {job.name.split()[1]: [] for job in jobs}
    for job in jobs:
        by_task[job.name.split()[1]].append(networks(job))
    assert by_task["door-cloned"] == ["policy_kwargs=" + preset["task_params"]["door-cloned"]["policy_kwargs"]] * 2
    assert by_task["pointmaze-medium-diverse"] == ["policy_kwargs=" + preset["params"]["policy_kwargs"]] * 2
    assert "qf=[256, 256]" in by_task["door-cloned"][0] and "qf=[64, 64]" in by_task["pointmaze-medium-diverse"][0]

    bad = yaml.safe_load(open(os.path.join(ROOT, "benchmarks", "study", "protocol.yml")))
    bad["presets"]["cpu"]["task_params"] = {"door-clonned": {"cql_n_actions": 2}}
    path = tmp_path / "bad.yml"
    path.write_text(yaml.safe_dump(bad))
    with pytest.raises(SystemExit, match=r"task_params names tasks that .* does not have: door-clonned"):
        run_study.load_protocol(str(path), "cpu")
