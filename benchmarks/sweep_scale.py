"""
Throughput of ``sb3-road sweep``: one small grid run with 1 worker and with 2 workers, back to back, against the
shell loop it replaces (one ``sb3-road train`` process per cell, one after the other).

The grid: Cal-QL (``zoo_configs/calql-cpu.yml``) on PointMaze UMaze with a small dataset made by
``sb3-road collect`` in a temporary Minari store, mixing ``road`` and ``fixed:0.5``, seeds 0 and 1 (4 cells), a few
hundred offline and online steps. Every process runs with one PyTorch thread.

    PYTHONPATH=. python benchmarks/sweep_scale.py --json benchmarks/results/sweep_scale.json

Measures:

- ``loop``: wall time of the 4 ``sb3-road train`` processes, one after the other, and their ``wall_time_s``
  (the time inside the run, as ``summary.yml`` gives it);
- ``ray_start``: ``ray.init`` + ``ray.shutdown`` alone, in a fresh process;
- ``sweep_1``, ``sweep_2``: wall time of ``sb3-road sweep`` with ``--num-cpus 1`` and ``2`` (one trial per CPU),
  the whole command (Ray start, checks, trials, results table; no figures);
- trials per hour = cells / wall time; overhead per trial = (sweep_1 - ray_start) / cells - loop / cells.
"""

import argparse
import csv
import json
import os
import platform
import subprocess
import sys
import tempfile
import time

import yaml

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ENV_ID = "sb3_road/PointMaze-UMaze-Eval-v0"
DATASET = "sb3_road/pointmaze-umaze-diverse-bench-v0"
PARAMS = {"offline_steps": 200, "online_steps": 600, "eval_every": 300, "eval_episodes": 3}


def run(command: list[str], env: dict[str, str]) -> float:
    start = time.perf_counter()
    subprocess.run(command, env=env, check=True, stdout=subprocess.DEVNULL)
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--json", default=None, help="write the results here")
    parser.add_argument("--dataset-steps", type=int, default=5000)
    args = parser.parse_args()

    work = tempfile.mkdtemp(prefix="sweep_scale-")
    env = dict(os.environ, MINARI_DATASETS_PATH=os.path.join(work, "minari"), OMP_NUM_THREADS="1", PYTHONPATH=REPO)
    cli = [sys.executable, "-m", "sb3_road.cli"]
    collect = [*cli, "collect", "pointmaze-umaze-diverse", "--steps", str(args.dataset_steps), "--no-progress"]
    run([*collect, "--dataset-id", DATASET], env)

    base = os.path.join(REPO, "zoo_configs", "calql-cpu.yml")
    grid = {
        "base": base,
        "name": "scale",
        "params": PARAMS,
        "axes": {"task": [{"env": ENV_ID, "dataset": DATASET}], "mixing": ["road", "fixed:0.5"], "seed": [0, 1]},
    }
    grid_path = os.path.join(work, "grid.yml")
    with open(grid_path, "w") as file:
        yaml.safe_dump(grid, file)
    cells = [(mixing, seed) for mixing in grid["axes"]["mixing"] for seed in grid["axes"]["seed"]]

    results: dict = {"cells": len(cells), "params": PARAMS, "python": platform.python_version()}
    loop, inside = 0.0, []
    for mixing, seed in cells:
        out = os.path.join(work, "loop", f"{mixing}-{seed}")
        params = [item for key, value in PARAMS.items() for item in ("-p", f"{key}={value}")]
        command = [*cli, "train", base, "--env", ENV_ID, "--dataset", DATASET, "--mixing", mixing, "--seed", str(seed)]
        loop += run([*command, *params, "--out", out, "--no-progress"], env)
        with open(os.path.join(out, "summary.yml")) as file:
            inside.append(yaml.safe_load(file)["wall_time_s"])
    results["loop_s"] = loop
    results["loop_run_wall_time_s"] = inside
    ray_start = [sys.executable, "-c", "import ray; ray.init(num_cpus=1, include_dashboard=False); ray.shutdown()"]
    results["ray_start_s"] = run(ray_start, env)
    for workers in (1, 2):
        out = os.path.join(work, f"sweep-{workers}")
        command = [*cli, "sweep", grid_path, "--num-cpus", str(workers), "--out", out, "--no-figures"]
        results[f"sweep_{workers}_s"] = run(command, env)
        with open(os.path.join(out, "results.csv"), newline="") as file:
            rows = list(csv.DictReader(file))
        results[f"sweep_{workers}_finished"] = sum(row["status"] == "finished" for row in rows)
        results[f"sweep_{workers}_run_wall_time_s"] = [float(row["wall_time_s"]) for row in rows]
    for key in ("loop_s", "sweep_1_s", "sweep_2_s"):
        results[key.replace("_s", "_trials_per_hour")] = len(cells) / results[key] * 3600
    results["overhead_per_trial_s"] = (results["sweep_1_s"] - results["ray_start_s"] - loop) / len(cells)
    results["load_average_after"] = os.getloadavg()
    print(json.dumps(results, indent=2))
    if args.json:
        with open(args.json, "w") as file:
            json.dump(results, file, indent=2)


if __name__ == "__main__":
    main()
