"""`sb3-road sweep`: grid files, their checks, and real Ray Tune sweeps of tiny Cal-QL runs on PointEnv."""

import csv
import io
import json
import os
import re
import shutil
import signal
import tempfile
import threading
import time
import warnings
from pathlib import Path

import pytest
import yaml
from tests.conftest import POINT_ENV_ID, make_point_dataset

from sb3_road.cli import main
from sb3_road.config import resolve_config
from sb3_road.sweep import ONLINE_ONLY_KEYS, area_under_curve, check_cells, load_grid, run_sweep, shared_pretrainings

ray = pytest.importorskip("ray")

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
RUN_FILES = {"config.yml", "progress.csv", "mixing_history.csv", "mixing_state.json", "model.zip", "summary.yml"}

BASE = {
    "env": POINT_ENV_ID,
    "algo": "calql",
    "offline_steps": 20,
    "online_steps": 200,
    "eval_every": 50,
    "eval_episodes": 2,
    "batch_size": 16,
    "cql_n_actions": 2,
    "learning_starts": 0,
    "policy_kwargs": {"net_arch": {"pi": [16, 16], "qf": [16, 16]}},
    "mixing_kwargs": {"update_every_steps": 50, "reward": "return"},
}


@pytest.fixture
def grid_dir(tmp_path):
    """A folder with two PointEnv datasets, a flat base config and a function that writes grid files."""
    make_point_dataset(n_episodes=10).to_npz(str(tmp_path / "point-a.npz"))
    make_point_dataset(n_episodes=10, seed=1).to_npz(str(tmp_path / "point-b.npz"))
    (tmp_path / "base.yml").write_text(yaml.safe_dump({**BASE, "dataset": str(tmp_path / "point-a.npz")}))

    def write(axes, name="grid.yml", **keys):
        content = {"base": "base.yml", "imports": ["tests.conftest"], "axes": axes, **keys}
        path = tmp_path / name
        path.write_text(yaml.safe_dump(content, sort_keys=False))
        return str(path)

    write.dir = tmp_path
    return write


def two_tasks(tmp_path):
    return [
        {"env": POINT_ENV_ID, "dataset": str(tmp_path / "point-a.npz")},
        {"env": POINT_ENV_ID, "dataset": str(tmp_path / "point-b.npz"), "online_steps": 100},
    ]


# ---------------------------------------------------------------------------------------------- grid files
def test_cells_are_the_configurations_of_single_runs(grid_dir):
    path = grid_dir({"task": two_tasks(grid_dir.dir), "c": [0.5, 1], "mixing": ["road"], "seed": [0, 1], "gamma": [0.9]})
    grid = load_grid(path)
    cells = grid.cells()
    assert len(cells) == 2 * 2 * 2
    names = [cell.name for cell in cells]
    assert len(set(names)) == len(names)
    assert names[0] == "point-a-calql-road_c=0.5-gamma=0.9-s0" and names[-1] == "point-b-calql-road_c=1-gamma=0.9-s1"
    assert [cell.config["mixing"] for cell in cells[:2]] == ["road:c=0.5", "road:c=0.5"]
    for cell in cells:
        # the same function and the same overrides as `sb3-road train base.yml --env ... --mixing ... -p ...`
        task = next(t for t in two_tasks(grid_dir.dir) if t["dataset"].endswith(f"{cell.axes['task']}.npz"))
        overrides = {**{k: v for k, v in task.items() if k != "env"}, "mixing": cell.axes["mixing"]}
        overrides.update(seed=cell.axes["seed"], gamma=0.9, task=cell.axes["task"])
        overrides["checkpoint_every"] = 50  # a short run: the sweep checkpoints it at each evaluation
        assert cell.config["mixing"] in ("road:c=0.5", "road:c=1") and cell.config["gamma"] == 0.9
        assert cell.config == resolve_config(str(grid_dir.dir / "base.yml"), overrides, POINT_ENV_ID)
    assert {cell.config["online_steps"] for cell in cells if cell.axes["task"] == "point-b"} == {100}
    assert {cell.config["online_steps"] for cell in cells if cell.axes["task"] == "point-a"} == {200}


def test_task_names_and_a_grid_without_task_axis(grid_dir):
    path = grid_dir({"mixing": ["buffer"]}, name="one.yml")
    (cell,) = load_grid(path).cells()
    assert cell.axes["task"] == "point-a" and cell.config["dataset"] == str(grid_dir.dir / "point-a.npz")
    from sb3_road.sweep import task_name

    assert task_name({"env": "x", "dataset": "D4RL/antmaze/large-diverse-v1"}) == "antmaze-large-diverse"
    assert task_name({"env": "x", "dataset": "sb3_road/door-cloned-low-v0"}) == "door-cloned-low"


def test_an_axis_both_a_key_and_a_strategy_parameter_is_the_key_and_says_so(grid_dir):
    path = grid_dir({"mixing": ["fixed:0.5", "discounted-ucb"], "gamma": [0.9, 0.99]})
    with pytest.warns(UserWarning, match=r"axis 'gamma' sets the configuration key 'gamma'.*discounted-ucb:gamma=VALUE"):
        grid = load_grid(path)
    cells = grid.cells()
    assert sorted({cell.config["gamma"] for cell in cells}) == [0.9, 0.99]
    assert {cell.config["mixing"] for cell in cells} == {"fixed:0.5", "discounted-ucb"}  # the specs unchanged
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no spec of this grid leaves gamma open (the last sets it): no warning
        load_grid(grid_dir({"mixing": ["fixed:0.5", "road", "discounted-ucb:0.9"], "gamma": [0.9]}, name="quiet.yml"))


@pytest.mark.parametrize("name, n_cells, algo", [("paper-fig3-calql", 280, "calql"), ("paper-fig4-cql", 280, "cql"),
                                                  ("study-cpu", 385, "calql")])  # fmt: skip
def test_experiment_grid_files_resolve(name, n_cells, algo):
    # their datasets are not in the test's Minari store: the cells resolve, the datasets are checked by the sweep
    grid = load_grid(os.path.join(REPO, "zoo_configs", "experiments", f"{name}.yml"))
    cells = grid.cells()
    assert len(cells) == n_cells and len({cell.name for cell in cells}) == n_cells
    # the methods of a task and seed fine-tune from one pre-training
    assert grid.pretraining == "shared" and len(shared_pretrainings(grid, cells)[0]) == n_cells // len(grid.axes["mixing"])
    assert {cell.config["algo"] for cell in cells} == {algo}
    # the paper's figures run ROAD as this library reads it; the study runs both readings of Eq. 3, named in full
    roads = {"road"} if name.startswith("paper") else {"road:bonus=paper", "road:bonus=ucb1"}
    assert {cell.config["mixing"] for cell in cells} >= {"fixed:0.0", "fixed:0.5", "buffer", "decreasing", "uniform", *roads}
    steps = {(cell.config["dataset"], cell.config["offline_steps"], cell.config["online_steps"]) for cell in cells}
    if name.startswith("paper"):  # Appendix A's step counts
        assert ("D4RL/antmaze/large-play-v1", 1_000_000, 1_000_000) in steps
        assert ("D4RL/kitchen/mixed-v2", 500_000, 1_250_000) in steps
        assert ("sb3_road/door-cloned-v0", 20_000, 1_000_000) in steps
    else:
        assert {dataset for dataset, _, _ in steps} >= {"sb3_road/door-cloned-low-v0", "sb3_road/pointmaze-large-diverse-v0"}


def test_cells_that_differ_only_online_share_one_pretraining(grid_dir):
    # online_steps 200 and 200,000: other checkpoint intervals, which change nothing learned; PEX acts online only
    path = grid_dir({"task": two_tasks(grid_dir.dir), "mixing": ["road", "discounted-ucb"], "c": [0.5, 1], "seed": [0, 1],
                     "gamma": [0.9, 0.99], "online_steps": [200, 200_000], "policy_expansion": [False, True]},
                    pretraining="shared")  # fmt: skip
    with pytest.warns(UserWarning, match="axis 'gamma' sets the configuration key"):  # the discount, not discounted-ucb's
        grid = load_grid(path)
    cells = check_cells(grid)  # a grid that a sweep runs (every spec takes c)
    pretrainings, of = shared_pretrainings(grid, cells)
    # one per task, gamma (pre-training uses it) and seed; not per mixing spec, c, online_steps or PEX
    assert len(cells) == 2 * 2 * 2 * 2 * 2 * 2 * 2 and len(pretrainings) == 2 * 2 * 2
    by_name = {cell.name: cell for cell in pretrainings}
    a_cell, another = "point-a-calql-road_c=0.5-gamma=0.9-online_steps=200-policy_expansion=False-s1", (
        "point-a-calql-discounted-ucb_c=1-gamma=0.9-online_steps=200000-policy_expansion=True-s1"
    )
    assert of[a_cell] == of[another] == "pretrain-point-a-calql-gamma=0.9-s1"
    assert "policy_expansion" not in by_name[of[a_cell]].config  # the algorithm's default: no expansion
    for cell in cells:
        pretraining = by_name[of[cell.name]].config
        assert pretraining["online_steps"] == 0 and pretraining["mixing"] == "fixed:0.5"
        # everything but the online phase is the cell's own: the same offline steps, networks, seed, dataset, gamma
        skip = (*ONLINE_ONLY_KEYS, "checkpoint_every")
        assert {k: v for k, v in pretraining.items() if k not in skip} == {
            k: v for k, v in cell.config.items() if k not in skip
        }
    assert {cell.config["offline_steps"] for cell in pretrainings} == {BASE["offline_steps"]}


def test_resume_refuses_a_grid_whose_pretraining_differs_from_the_sweeps(grid_dir, capsys):
    out = grid_dir.dir / "out"
    out.mkdir()
    (out / "sweep.yml").write_text(yaml.safe_dump({"name": "grid", "cells": []}))  # a sweep from before the key: own
    path = grid_dir({"mixing": ["road"]}, pretraining="shared")
    assert main(["sweep", path, "--out", str(out), "--resume"]) == 2
    err = capsys.readouterr().err
    assert "ran with pretraining: own, this grid has pretraining: shared" in err
    assert sorted(os.listdir(out)) == ["sweep.yml"]


@pytest.mark.parametrize("case", ["unknown value", "no offline steps", "own pretrained"])
def test_bad_shared_pretraining_fails_before_any_trial(grid_dir, capsys, case):
    task = two_tasks(grid_dir.dir)[0]
    axes, keys, message = {
        "unknown value": ({"mixing": ["road"]}, {"pretraining": "shard"}, "pretraining 'shard': use 'own'"),
        "no offline steps": ({"mixing": ["road"]}, {"pretraining": "shared", "params": {"offline_steps": 0}},
                             "has offline_steps=0: pretraining: shared needs offline pre-training"),
        "own pretrained": ({"mixing": ["road"]}, {"pretraining": "shared", "params": {"pretrained": "somewhere"}},
                           "sets pretrained='somewhere', but with pretraining: shared"),
    }[case]  # fmt: skip
    out = grid_dir.dir / "out"
    assert main(["sweep", grid_dir({"task": [task], **axes}, **keys), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("sb3-road sweep: error:") and "\n" not in err and message in err
    assert not out.exists()


def _documented_grids() -> list[dict]:
    """:return: the grid files that docs/cli.md shows (its YAML blocks with ``axes``)"""
    with open(os.path.join(REPO, "docs", "cli.md")) as file:
        blocks = re.findall(r"```yaml\n(.*?)```", file.read(), flags=re.S)
    return [grid for grid in map(yaml.safe_load, blocks) if isinstance(grid, dict) and "axes" in grid]


def test_the_documented_grids_resolve(grid_dir):
    # the guide's grids with this folder's base config and tasks: every cell must build its mixing spec and config
    grids = _documented_grids()
    assert len(grids) == 2
    for index, grid in enumerate(grids):
        axes = dict(grid["axes"])
        if "task" in axes:
            axes["task"] = two_tasks(grid_dir.dir)
        keys = {key: grid[key] for key in ("params", "pretraining") if key in grid}
        cells = check_cells(load_grid(grid_dir(axes, name=f"documented{index}.yml", **keys)))
        n_cells = 1
        for values in axes.values():
            n_cells *= len(values)
        assert len(cells) == n_cells and len({cell.name for cell in cells}) == n_cells
        if "cql_min_q_weight" in axes:  # plotted apart: a label per value of the extra axis
            labels = {cell.config["label"] for cell in cells if cell.config["mixing"] == "road"}
            assert labels == {"road cql_min_q_weight=1", "road cql_min_q_weight=5"}
        else:
            assert all(not cell.config.get("label") for cell in cells)


def test_an_axis_without_values_is_named(grid_dir, capsys):
    assert main(["sweep", grid_dir({"mixing": ["road"], "seed": None}), "--out", str(grid_dir.dir / "out")]) == 2
    assert "axis 'seed' has no values; give a list, e.g. seed: [0, 1, 2]" in capsys.readouterr().err


@pytest.mark.parametrize(
    "option, value, message",
    [
        ("--cpus-per-trial", "0", "--cpus-per-trial must be > 0, got 0.0."),
        ("--gpus-per-trial", "-1", "--gpus-per-trial must be >= 0, got -1.0."),
        ("--num-threads", "0", "--num-threads must be at least 1, got 0."),
        ("--max-failures", "-1", "--max-failures must be >= 0, got -1."),
    ],
)
def test_each_bad_resource_option_is_named(grid_dir, capsys, option, value, message):
    out = grid_dir.dir / "out"
    assert main(["sweep", grid_dir({"mixing": ["road"]}), option, value, "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.endswith(message) and len(err.splitlines()) == 1 and not out.exists()


def test_a_grid_file_name_that_is_no_folder_name_is_made_one(grid_dir):
    path = grid_dir({"mixing": ["road"]}, name="my grid+c.yml")
    assert load_grid(path).name == "my_grid_c"


def test_a_grid_name_with_a_path_is_refused(grid_dir, capsys):
    # the name makes the sweep's and Tune's folders: `../../elsewhere` would put them outside --out
    path = grid_dir.dir / "escape.yml"
    path.write_text(yaml.safe_dump({"base": "base.yml", "name": "../../elsewhere", "axes": {"mixing": ["road"]}}))
    path = str(path)
    assert main(["sweep", path, "--out", str(grid_dir.dir / "out")]) == 2
    err = capsys.readouterr().err.strip()
    assert "'name' '../../elsewhere' must be a plain folder name" in err and not (grid_dir.dir / "out").exists()


def test_ray_is_imported_only_to_run_a_sweep(grid_dir):
    import subprocess
    import sys

    path = grid_dir({"mixing": ["road"]})
    code = (
        "import sys, sb3_road, sb3_road.cli, sb3_road.sweep; sb3_road.cli.build_parser(); "
        f"sb3_road.sweep.load_grid({path!r}).cells(); assert 'ray' not in sys.modules, 'ray imported'"
    )
    subprocess.run([sys.executable, "-c", code], check=True, cwd=REPO, env={**os.environ, "PYTHONPATH": REPO})


def test_area_under_curve():
    import numpy as np

    assert area_under_curve(np.array([0, 50, 100]), np.array([0.0, 1.0, 1.0])) == pytest.approx(0.75)
    assert area_under_curve(np.array([0]), np.array([0.4])) == pytest.approx(0.4)


BAD_GRID_CASES = [
    "unknown axis", "axis the spec lacks", "unknown value", "bad mixing spec", "unknown env", "unknown dataset",
    "empty grid", "unknown task key",
]  # fmt: skip


def _bad_grids(tmp_path):
    good_task = {"env": POINT_ENV_ID, "dataset": str(tmp_path / "point-a.npz")}
    return {
        "unknown axis": ({"task": [good_task], "mixng": ["road"]}, "unknown axis 'mixng' (did you mean 'mixing'?)"),
        "axis the spec lacks": (
            {"task": [good_task], "mixing": ["road", "fixed:0.5"], "c": [1]},
            "Bad mixing spec 'fixed:0.5:c=1': Unknown argument of 'fixed' 'c'. Known: m The axis 'c' is appended to every "
            "mixing spec of the grid: run the specs that do not take it in a grid file of their own",
        ),
        "unknown value": ({"task": [good_task], "algo": ["calqll"]}, "Unknown algorithm 'calqll'"),
        "bad mixing spec": ({"task": [good_task], "mixing": ["fixed:2.0"]}, "Bad mixing spec 'fixed:2.0'"),
        "unknown env": ({"task": [{"env": "sb3_road/Nowhere-v0"}]}, "Unknown environment 'sb3_road/Nowhere-v0'"),
        "unknown dataset": (
            {"task": [{"env": POINT_ENV_ID, "dataset": str(tmp_path / "missing.npz")}]},
            "missing.npz",
        ),
        "empty grid": ({"task": [good_task], "seed": []}, "the grid is empty"),
        "unknown task key": ({"task": [{**good_task, "datset": "x"}]}, "unknown key 'datset' (did you mean 'dataset'?)"),
    }


@pytest.mark.parametrize("case", BAD_GRID_CASES)
def test_bad_grids_fail_before_any_trial(grid_dir, capsys, case):
    axes, message = _bad_grids(grid_dir.dir)[case]
    out = grid_dir.dir / "out"
    assert main(["sweep", grid_dir(axes), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("sb3-road sweep: error:") and "\n" not in err
    assert message in err
    assert not out.exists()  # nothing started


def test_unreachable_address_fails_fast(grid_dir, capsys):
    path = grid_dir({"mixing": ["road"]})
    start = time.time()
    assert main(["sweep", path, "--address", "127.0.0.1:1", "--out", str(grid_dir.dir / "out")]) == 2
    err = capsys.readouterr().err.strip()
    assert "Cannot reach the Ray cluster at --address 127.0.0.1:1" in err and "\n" not in err
    assert time.time() - start < 10
    assert not (grid_dir.dir / "out").exists()


# ---------------------------------------------------------------------------------------------- real Ray sweeps
@pytest.fixture(scope="module")
def ray_cluster():
    """One embedded Ray for the module's sweeps; its workers find this checkout (tests.conftest registers PointEnv)."""
    saved = os.environ.get("PYTHONPATH")
    os.environ["PYTHONPATH"] = os.pathsep.join([REPO, *([saved] if saved else [])])
    os.environ["OMP_NUM_THREADS"] = "1"
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        yield
    finally:
        ray.shutdown()
        if saved is None:
            os.environ.pop("PYTHONPATH", None)
        else:
            os.environ["PYTHONPATH"] = saved


def _read_rows(path):
    with open(path, newline="") as file:
        return list(csv.DictReader(file))


def _eval_steps(run_dir):
    return [int(float(row["time/total_timesteps"])) for row in _read_rows(os.path.join(run_dir, "progress.csv"))
            if row.get("eval/mean_reward")]  # fmt: skip


def _tune_trial_dir(out, grid_name, trial):
    return os.path.join(out, "tune", grid_name, trial)


def _interrupt_when(condition, timeout=300.0):
    """SIGINT this process (Tune stops the sweep gracefully) once ``condition()`` holds."""

    def watch():
        end = time.time() + timeout
        while time.time() < end:
            if condition():
                os.kill(os.getpid(), signal.SIGINT)
                return
            time.sleep(0.2)

    thread = threading.Thread(target=watch, daemon=True)
    thread.start()
    return thread


@pytest.mark.xdist_group("ray")
def test_gpus_per_trial_without_gpu(ray_cluster, grid_dir, capsys):
    out = grid_dir.dir / "out"
    assert main(["sweep", grid_dir({"mixing": ["road"]}), "--gpus-per-trial", "1", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert "--gpus-per-trial 1, but the Ray cluster has 0 GPUs" in err and "\n" not in err
    assert not (out / "runs").exists()


@pytest.mark.xdist_group("ray")
def test_a_shared_pretraining_runs_once_and_every_method_fine_tunes_from_it(ray_cluster, grid_dir):
    path = grid_dir({"task": two_tasks(grid_dir.dir)[:1], "mixing": ["road", "fixed:0.3"]}, name="shared.yml",
                    pretraining="shared", params={"online_steps": 100, "eval_every": 50})  # fmt: skip
    out = grid_dir.dir / "sweep"
    result = run_sweep(path, out=str(out), figures=False)
    assert not result.unfinished
    pretraining = out / "pretrain" / "pretrain-point-a-calql-s0"
    assert os.listdir(out / "pretrain") == [pretraining.name]
    summary = yaml.safe_load((pretraining / "summary.yml").read_text())
    assert summary["online_steps"] == 0 and summary["offline_steps"] == BASE["offline_steps"]
    pretrained_eval = [row for row in _read_rows(pretraining / "progress.csv") if row.get("eval/mean_reward")][-1]
    names = ["point-a-calql-road-s0", "point-a-calql-fixed_0.3-s0"]
    assert sorted(os.listdir(out / "runs")) == sorted(names)
    for name, row in zip(names, result.rows):
        run_dir = out / "runs" / name
        assert row["name"] == name and row["pretraining"] == str(pretraining)
        assert row["pretrained_normalized_score"] == float(pretrained_eval["eval/normalized_score"])
        assert yaml.safe_load((run_dir / "config.yml").read_text())["pretrained"] == str(pretraining)
        # the fine-tuning starts from the pre-trained weights (its step-0 evaluation is the pre-training's, episode by
        # episode seeded alike) and trains no offline step of its own
        evals = [r for r in _read_rows(run_dir / "progress.csv") if r.get("eval/mean_reward")]
        assert evals[0]["eval/mean_reward"] == pretrained_eval["eval/mean_reward"]
        # a run that pre-trains logs its offline gradient steps (as the pre-training did); this one has none
        assert "time/offline_gradient_steps" not in _read_rows(run_dir / "progress.csv")[0]
        assert "time/offline_gradient_steps" in _read_rows(pretraining / "progress.csv")[0]
        assert _eval_steps(run_dir) == [0, 50, 100]
    saved = yaml.safe_load((out / "sweep.yml").read_text())
    assert saved["pretraining"] == "shared" and [c["name"] for c in saved["pretraining_cells"]] == [pretraining.name]
    header = _read_rows(out / "results.csv")[0]
    assert header["pretraining"] == str(pretraining) and header["status"] == "finished"
    # stopped between the two phases (the fine-tunings' experiment not begun): --resume keeps the pre-training and
    # runs the fine-tunings
    stamp = os.stat(pretraining / "summary.yml").st_mtime_ns
    shutil.rmtree(out / "runs")
    shutil.rmtree(out / "tune" / "shared")
    resumed = run_sweep(path, out=str(out), figures=False, resume=True)
    assert not resumed.unfinished and sorted(os.listdir(out / "runs")) == sorted(names)
    assert os.stat(pretraining / "summary.yml").st_mtime_ns == stamp
    # a finished pre-training's folder deleted by hand (Tune does not run a trial again that it saw terminate):
    # --resume pre-trains it again, and the cells fine-tune from the new model; a finished cell whose folder is
    # still there is not run again
    shutil.rmtree(pretraining)
    shutil.rmtree(out / "runs" / names[0])
    kept = os.stat(out / "runs" / names[1] / "summary.yml").st_mtime_ns
    stream = io.StringIO()
    again = run_sweep(path, out=str(out), figures=False, resume=True, stream=stream)
    assert not again.unfinished and (pretraining / "summary.yml").is_file()
    assert "1 pre-training trials had finished, but their run folders are no longer complete" in stream.getvalue()
    assert os.stat(out / "runs" / names[1] / "summary.yml").st_mtime_ns == kept
    assert _eval_steps(out / "runs" / names[0]) == [0, 50, 100]


@pytest.mark.xdist_group("ray")
def test_a_failed_pretraining_fails_its_cells_only(ray_cluster, grid_dir):
    # point-b's bound on the Q-values stops its pre-training (the divergence guard): point-a's cells still fine-tune
    tasks = two_tasks(grid_dir.dir)
    tasks[1].update(max_q=1e-6, online_steps=50)
    path = grid_dir({"task": tasks, "mixing": ["fixed:0.3"]}, name="failing.yml", pretraining="shared",
                    params={"online_steps": 50, "eval_every": 50})  # fmt: skip
    out = grid_dir.dir / "sweep"
    lines = io.StringIO()
    result = run_sweep(path, out=str(out), figures=False, max_failures=0, stream=lines)
    assert result.unfinished == ["point-b-calql-fixed_0.3-s0"]
    assert "1 pre-training(s) failed (pretrain-point-b-calql-s0)" in lines.getvalue()
    rows = {row["name"]: row for row in result.rows}
    assert rows["point-a-calql-fixed_0.3-s0"]["status"] == "finished"
    assert rows["point-b-calql-fixed_0.3-s0"]["pretrained_normalized_score"] is None
    assert not (out / "runs" / "point-b-calql-fixed_0.3-s0" / "summary.yml").exists()
    errors = [os.path.join(root, name) for root, _, names in os.walk(out / "tune" / "failing") for name in names
              if name == "error.txt"]  # fmt: skip
    assert len(errors) == 1 and "the pre-training this cell fine-tunes from" in Path(errors[0]).read_text()


# expensive: in the parallel default suite on 2 loaded cores the SIGINT did not stop Tune before both trials ended (it
# passed alone, `pytest tests/test_sweep.py -k interrupted`); it runs with `-m expensive` and `CI_FULL=1`
@pytest.mark.expensive
@pytest.mark.xdist_group("ray")
def test_sweep_interrupted_and_resumed(ray_cluster, grid_dir, capsys):
    # the second trial is long enough (600 steps) that the interrupt lands while it runs, however loaded the machine
    path = grid_dir({"task": two_tasks(grid_dir.dir)[:1], "mixing": ["road", "buffer"]}, name="resume.yml",
                    params={"online_steps": 600, "eval_every": 300})  # fmt: skip
    out = str(grid_dir.dir / "sweep")
    runs = os.path.join(out, "runs")
    first_name = "point-a-calql-road-s0"
    # one trial at a time; interrupt once the first one is complete and the second has started
    _interrupt_when(
        lambda: os.path.isfile(os.path.join(runs, first_name, "summary.yml"))
        and os.path.isfile(os.path.join(runs, "point-a-calql-buffer-s0", "config.yml"))
    )
    first = run_sweep(path, out=out, cpus_per_trial=2, figures=False)
    assert first_name not in first.unfinished and first.unfinished, first.rows
    stamp = os.stat(os.path.join(runs, first_name, "summary.yml")).st_mtime_ns
    assert main(["sweep", path, "--out", out]) == 2  # a sweep is there: refused without --resume
    assert "continue it with --resume" in capsys.readouterr().err

    assert main(["sweep", path, "--out", out, "--resume", "--cpus-per-trial", "2"]) == 0
    printed = capsys.readouterr().out
    assert "trials         2 of 2 finished" in printed and os.path.join(out, "results.csv") in printed
    assert os.stat(os.path.join(runs, first_name, "summary.yml")).st_mtime_ns == stamp  # never run again
    assert f"{first_name}:" not in printed  # only the remaining trials ran
    rows = _read_rows(os.path.join(out, "results.csv"))
    assert [row["name"] for row in rows] == [f"point-a-calql-{m}-s0" for m in ("road", "buffer")]
    cells = load_grid(path).cells()
    for row, cell in zip(rows, cells):
        run_dir = row["run_path"]
        expected = RUN_FILES - ({"mixing_state.json"} if row["mixing"] == "buffer" else set())  # no strategy, no state
        assert row["status"] == "finished" and expected <= set(os.listdir(run_dir))
        assert yaml.safe_load(Path(run_dir, "config.yml").read_text()) == cell.config
        assert _eval_steps(run_dir) == [0, 300, 600]
        assert 0.0 <= float(row["final_normalized_score"]) <= 1.0 and 0.0 <= float(row["auc_normalized_score"]) <= 1.0
        assert float(row["wall_time_s"]) > 0
    assert os.path.isfile(os.path.join(out, "results.parquet"))
    assert {"curves.png", "curves.csv", "aggregate.png", "aggregate.csv"} <= set(os.listdir(os.path.join(out, "figures")))
    # Tune was told the scores as the runs went
    for name in ("point-a-calql-road-s0", "point-a-calql-buffer-s0"):
        with open(os.path.join(_tune_trial_dir(out, "resume", name), "result.json")) as file:
            results = [json.loads(line) for line in file if line.strip()]
        assert any("eval/normalized_score" in result and "road/mixing_ratio" in result for result in results)


@pytest.mark.expensive  # about 1 min alone on 2 shared cores, 2 min beside the rest of the suite
@pytest.mark.xdist_group("ray")
@pytest.mark.parametrize("lose_run_folder", [False, True])  # True: as on a node without the shared file system
def test_killed_worker_restarts_from_its_checkpoint(ray_cluster, grid_dir, lose_run_folder):
    path = grid_dir({"task": two_tasks(grid_dir.dir)[:1], "mixing": ["road", "fixed:0.5"]}, name="fault.yml",
                    params={"online_steps": 600, "eval_every": 100})  # fmt: skip
    out = str(grid_dir.dir / "sweep")
    victim = "point-a-calql-road-s0"
    killed = []

    def kill_after_first_checkpoint():
        trial_dir = _tune_trial_dir(out, "fault", victim)
        checkpoints = os.path.join(out, "runs", victim, "checkpoints")
        end = time.time() + 300
        while time.time() < end and not killed:
            result_file = os.path.join(trial_dir, "result.json")
            # Tune's copy of a checkpoint is there when the folder is lost, the run's own one otherwise
            where = trial_dir if lose_run_folder else checkpoints
            prefix = "checkpoint_" if lose_run_folder else "ckpt-"
            saved = os.path.isdir(where) and any(name.startswith(prefix) for name in os.listdir(where))
            if saved and os.path.isfile(result_file):
                with open(result_file) as file:
                    results = [json.loads(line) for line in file if line.strip()]
                steps = [result["step"] for result in results if "step" in result]
                if steps and not results[-1].get("done") and steps[-1] <= 300:
                    os.kill(results[-1]["pid"], signal.SIGKILL)
                    if lose_run_folder:
                        time.sleep(0.5)  # the process is gone
                        shutil.rmtree(os.path.join(out, "runs", victim))
                    killed.append(steps[-1])
                    return
            time.sleep(0.05)

    thread = threading.Thread(target=kill_after_first_checkpoint, daemon=True)
    thread.start()
    result = run_sweep(path, out=out, figures=False)
    thread.join(timeout=1)
    assert killed, "the worker was not killed mid-run"
    assert not result.unfinished
    rows = {row["name"]: row for row in result.rows}
    assert rows[victim]["restarts"] == 1 and rows["point-a-calql-fixed_0.5-s0"]["restarts"] == 0
    run_dir = rows[victim]["run_path"]
    assert _eval_steps(run_dir) == [0, 100, 200, 300, 400, 500, 600]  # each evaluation once
    summary = yaml.safe_load(Path(run_dir, "summary.yml").read_text())
    assert summary["online_steps"] == 600 and summary["offline_steps"] == 20
    assert sorted(os.listdir(os.path.join(out, "runs"))) == ["point-a-calql-fixed_0.5-s0", victim]
    with open(os.path.join(_tune_trial_dir(out, "fault", victim), "result.json")) as file:
        reported = [json.loads(line) for line in file if line.strip()]
    after = [result["step"] for result in reported if result.get("trial_starts") == 2 and "step" in result]
    assert after and min(after) > 0 and after[-1] == 600  # the restart went on from a checkpoint, not from step 0


@pytest.mark.expensive  # starts a second Ray (a head node), about 40 s
def test_the_same_grid_runs_on_an_existing_cluster(grid_dir, tmp_path):
    import socket
    import subprocess
    import sys

    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    env = {**os.environ, "PYTHONPATH": REPO, "OMP_NUM_THREADS": "1"}
    ray_dir = tempfile.mkdtemp(prefix="ray-", dir="/tmp")  # short: Ray's socket paths must fit in 107 bytes
    head = subprocess.Popen(
        ["ray", "start", "--head", "--port", str(port), "--num-cpus", "2", "--include-dashboard=false", "--block",
         "--temp-dir", ray_dir],
        env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip
    try:
        path = grid_dir({"mixing": ["road", "buffer"]})
        out = str(tmp_path / "sweep")
        command = [sys.executable, "-m", "sb3_road.cli", "sweep", path, "--out", out, "--no-figures"]
        end = time.time() + 60
        while True:  # the head takes a few seconds to listen
            done = subprocess.run([*command, "--address", f"127.0.0.1:{port}"], env=env, capture_output=True, text=True)
            if done.returncode != 2 or "Cannot reach" not in done.stderr or time.time() > end or head.poll() is not None:
                break
            time.sleep(2)
        assert done.returncode == 0, done.stderr[-2000:]
        rows = _read_rows(os.path.join(out, "results.csv"))
        assert [row["status"] for row in rows] == ["finished", "finished"]
        # RAY_ADDRESS is what `--address auto` finds on a node of the cluster
        auto_command = [*command[:5], "--out", out + "-auto", "--no-figures", "--address", "auto"]
        auto = subprocess.run(auto_command, env={**env, "RAY_ADDRESS": f"127.0.0.1:{port}"}, capture_output=True, text=True)
        assert auto.returncode == 0, auto.stderr[-2000:]
    finally:
        head.terminate()  # `ray start --block` stops the head's processes when it is terminated
        head.wait(timeout=60)
        shutil.rmtree(ray_dir, ignore_errors=True)
