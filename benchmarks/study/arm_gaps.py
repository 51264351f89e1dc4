"""
How far apart ROAD's arms are, against the noise of one round's reward: could a bandit tell them apart in the
rounds a run gives it? (Issue 10, "If ROAD loses": the noise of the reward per interval.)

    python benchmarks/study/arm_gaps.py --runs runs/study runs/study5 --out benchmarks/study/results/arm_gaps.csv

``--pool study11 study12`` makes one cell of those folders' runs, as ``summarize.py --pool`` makes one table, for a
cell whose seeds were run in several sessions (door-cloned: seed 0 in ``runs/study11``, seeds 1-4 in
``runs/study12``).

For every (``--runs`` folder or pool, task, backbone) that has runs of the fixed ratios 0.1-0.5 (ROAD's arms), it pools
the rounds of each ``fixed:m`` run over its seeds (``mixing_history.csv``: one row per round, the reward ROAD
would have seen had it pulled ``m`` all run long) and writes per cell:

- each arm's mean reward per round and the rounds it pooled;
- ``sigma``: the standard deviation of one round's reward, pooled over the arms;
- ``sigma_within_seed``: the same about each (arm, seed)'s own mean, pooled over both: the noise a bandit meets
  within one run, without the differences between seeds that ``sigma`` also holds (they cancel inside a run);
- ``gap_best_next`` and ``gap_best_worst``: the best arm's mean minus the second best's and the worst's;
- ``rounds_needed_best_next`` (and ``..._best_worst``): the pulls of each of two arms at which the difference of
  their mean rewards is twice its standard error, ``8 sigma^2 / gap^2``, and ``..._within_seed`` with
  ``sigma_within_seed``;
- ``road_rounds``: the mean number of rounds per run of the cell's ROAD rows (``road:bonus=paper``,
  ``road:bonus=ucb1``), and ``road_rounds_per_arm`` that divided by the 5 arms.

A fixed ratio's rewards are a stand-in: in a ROAD run the arms share one policy, so an arm's reward also depends
on what the others did. And the gap between the best of five estimated means and the next is biased upwards (the
best is chosen on the same data), which lowers ``rounds_needed``; ``sigma``'s differences between seeds raise it,
and ``..._within_seed`` leaves them out.
"""

import argparse
import csv
import glob
import os
import sys

import numpy as np

from sb3_road.plots import Run, is_run_dir, is_unfinished, load_run

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from summarize import pool_names  # the --pool rule of the tables

ARMS = (0.1, 0.2, 0.3, 0.4, 0.5)
ROAD_ROWS = ("road_bonus=paper", "road_bonus=ucb1")


def finished_runs(cells: list[str], method: str) -> list[Run]:
    """
    :param cells: a cell's folders (``finetune/TASK/BACKBONE``), one per ``--runs`` folder of its pool
    :param method: a method's folder name (``fixed_0.1``)
    :return: the runs of the seed folders (``sN``) under the method's folders that finished (have a ``summary.yml``
        and no ``RUNNING`` marker: a run being resumed keeps the summary of its last stop)
    """
    folders = sorted(run for cell in cells for run in glob.glob(os.path.join(cell, method, "s*")))
    return [
        load_run(run)
        for run in folders
        if is_run_dir(run) and os.path.isfile(os.path.join(run, "summary.yml")) and not is_unfinished(run)
    ]


def round_rewards(run: Run) -> np.ndarray:
    """:return: the reward of each round of a run (its ``mixing_history.csv``)"""
    return run.mixing_history[2]


def rounds_needed(sigma: float, gap: float) -> float:
    """:return: the pulls per arm at which a difference ``gap`` of two means is twice its standard error"""
    return 8.0 * sigma**2 / gap**2 if gap > 0 else float("inf")


def cell_row(label: str, backbone: str, cells: list[str]) -> "dict | None":
    """
    :param label: the ``runs`` column: the ``--runs`` folder's name, or its pool's names joined by ``+``
    :param backbone: the ``backbone`` column
    :param cells: the cell's folders (``finetune/TASK/BACKBONE``), one per folder of the pool
    :return: the row of one (folder or pool, task, backbone), or ``None`` when an arm has no finished fixed run
    """
    rewards, tasks, within, free = {}, set(), 0.0, 0
    for m in ARMS:
        runs = finished_runs(cells, f"fixed_{m}")
        if not runs:
            return None
        per_run = [round_rewards(run) for run in runs]
        rewards[m] = np.concatenate(per_run)
        tasks.update(run.task for run in runs)
        within += sum(float(((values - values.mean()) ** 2).sum()) for values in per_run)
        free += sum(len(values) - 1 for values in per_run)
    sigma_within = float(np.sqrt(within / free)) if free > 0 else float("nan")  # NaN: no run has two rounds
    means = {m: float(np.mean(values)) for m, values in rewards.items()}
    # pooled within-arm standard deviation of one round's reward
    squares = sum(float(((values - means[m]) ** 2).sum()) for m, values in rewards.items())
    sigma = float(np.sqrt(squares / sum(len(values) - 1 for values in rewards.values())))
    ordered = sorted(means.values(), reverse=True)
    road = [len(round_rewards(run)) for row in ROAD_ROWS for run in finished_runs(cells, row)]
    road_rounds = float(np.mean(road)) if road else float("nan")
    row = {"runs": label, "task": "/".join(sorted(tasks)), "backbone": backbone}
    for m in ARMS:
        row[f"mean_{m}"] = round(means[m], 4)
        row[f"rounds_{m}"] = len(rewards[m])
    row.update(
        sigma=round(sigma, 4),
        best_arm=max(means, key=means.get),
        gap_best_next=round(ordered[0] - ordered[1], 4),
        gap_best_worst=round(ordered[0] - ordered[-1], 4),
        rounds_needed_best_next=round(rounds_needed(sigma, ordered[0] - ordered[1]), 1),
        rounds_needed_best_worst=round(rounds_needed(sigma, ordered[0] - ordered[-1]), 1),
        sigma_within_seed=round(sigma_within, 4),
        rounds_needed_best_next_within_seed=round(rounds_needed(sigma_within, ordered[0] - ordered[1]), 1),
        rounds_needed_best_worst_within_seed=round(rounds_needed(sigma_within, ordered[0] - ordered[-1]), 1),
        road_rounds=round(road_rounds, 1),
        road_rounds_per_arm=round(road_rounds / len(ARMS), 1),
    )
    return row


def main(argv: "list[str] | None" = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--runs", nargs="+", required=True, help="run_study.py --out folders")
    parser.add_argument(
        "--pool",
        nargs="+",
        action="append",
        default=[],
        metavar="NAME",
        help="--runs folder names whose runs make one cell per task and backbone (repeatable), as in summarize.py",
    )
    parser.add_argument("--out", default=None, help="CSV file to write (default: print only)")
    args = parser.parse_args(argv)
    for folder in args.runs:
        if not os.path.isdir(os.path.join(folder, "finetune")):
            parser.error(f"{folder} has no finetune/ folder: pass run_study.py --out folders (e.g. runs/study).")
    names = [os.path.basename(os.path.normpath(folder)) for folder in args.runs]
    group = pool_names(args.pool, names)
    cells: dict[tuple[str, str, str], list[str]] = {}  # (label, task folder, backbone) -> the cell's folders
    for name, folder in zip(names, args.runs):
        for cell in sorted(glob.glob(os.path.join(folder, "finetune", "*", "*"))):
            task, backbone = cell.split(os.sep)[-2:]
            cells.setdefault((group[name], task, backbone), []).append(cell)
    rows = []
    for (label, _, backbone), folders in cells.items():  # in --runs order
        row = cell_row(label, backbone, folders)
        if row is not None:
            rows.append(row)
    if not rows:
        parser.error("No cell with finished runs of fixed:0.1 ... fixed:0.5 in the given folders.")
    for row in rows:
        print(
            f"{row['runs']:15s} {row['task']:26s} {row['backbone']:6s} means "
            + " ".join(f"{row[f'mean_{m}']:.3f}" for m in ARMS)
            + f"  sigma {row['sigma']:.3f}  gap {row['gap_best_next']:.3f}/{row['gap_best_worst']:.3f}"
            + f"  needed {row['rounds_needed_best_next']:.0f}/{row['rounds_needed_best_worst']:.0f}"
            + f"  within a seed: sigma {row['sigma_within_seed']:.3f}, needed {row['rounds_needed_best_next_within_seed']:.0f}"
            + f"  ROAD per arm {row['road_rounds_per_arm']}"
        )
    if args.out:
        with open(args.out, "w", newline="") as file:
            writer = csv.DictWriter(file, fieldnames=list(rows[0]))
            writer.writeheader()
            writer.writerows(rows)
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
