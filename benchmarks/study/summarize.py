"""
Summarise the study's runs (``benchmarks/study/run_study.py``): one row per run, one table per task and backbone.

    python benchmarks/study/summarize.py --runs runs/study runs/study5 --out benchmarks/study/results

Each ``--runs`` folder is one ``run_study.py --out`` (a session's grid, with its own pre-training): a fine-tuning
run's score after pre-training is read from the pre-training run of its own folder (``pretrain/TASK/BACKBONE/sN``
beside ``finetune/TASK/BACKBONE/METHOD/sN``), so two folders may pre-train the same task, backbone and seed.
``raw.tar.xz`` names every file by its folder (``study5/finetune/...``): ``tar xJf raw.tar.xz -C runs`` brings
the folders back.

Writes into ``--out``:

- ``runs.csv``: task, backbone, ``--runs`` folder, method, seed, the score after pre-training (the pre-training
  run's own evaluation), the lowest score in the first 10% of the online phase (the evaluations after step 0 up to
  10% of ``online_steps``: at the ``cpu`` preset the one at step 1,000), the final score, the area under the
  curve (the mean of the normalized score over the online phase, trapezoids between evaluations), the mixing
  strategy's rounds, the mean of their rewards and the share of rounds rewarded 0, PEX's share of steps taken by the
  new policy and Balanced Replay's offline share of the batches (each the mean of its logged values), online steps,
  wall time;
- ``pretrain.csv``: the score after pre-training of every pre-training run, and its ``--runs`` folder;
- ``tables.md``: per task, backbone and ``--runs`` folder (or ``--pool`` of folders), mean ± standard error over seeds
  for every method, and two columns of marks, one by the final score and one by the area under the curve: the best
  fixed ratio by that metric (the best of the fixed rows in that table, over the seeds that every one of them ran,
  or over all their seeds where they share none; ties broken by the other metric, then by the lowest ratio), and
  whether each ROAD row is above it, within noise of it, or below it by that metric, judged on the seeds the two rows
  share (named where those are not all the seeds of both; within noise: the difference of the means is at most
  twice its standard error, ``sqrt(se1**2 + se2**2)``, unpaired although the seeds share their pre-training; not
  judged on one seed); rows with a prefix (``pex+road``) are set against the best
  fixed ratio with the same prefix (``pex+fixed:...``);
  ``--pool study11 study12`` makes one table per task and backbone of those folders' runs, for a cell whose seeds
  were run in several sessions (seed 0 in one, seed 1 in the next): refused where a seed of a cell has fine-tuning
  runs in two of the pooled folders, since its methods would then not share one pre-training;
- ``raw.tar.xz``: every run's ``config.yml``, ``progress.csv``, ``mixing_history.csv`` and ``summary.yml``.
"""

import argparse
import csv
import glob
import io
import math
import os
import tarfile

import numpy as np
import yaml

from sb3_road.plots import last_per_step

STEP, SCORE = "time/total_timesteps", "eval/normalized_score"
RAW_FILES = ("config.yml", "progress.csv", "mixing_history.csv", "summary.yml")
METRICS = ("pretrain_score", "min_first_10pct", "final_score", "auc")


def logged_mean(path: str, key: str) -> float:
    """:return: the mean of a logged value over a run's rows of ``progress.csv`` (NaN when it was never logged)"""
    with open(os.path.join(path, "progress.csv"), newline="") as file:
        values = [float(row[key]) for row in csv.DictReader(file) if row.get(key, "") != ""]
    return float(np.mean(values)) if values else math.nan


def evaluations(path: str) -> tuple[np.ndarray, np.ndarray]:
    """:return: the steps and normalized scores of a run's evaluations (a step logged twice: its last value)"""
    steps, scores = [], []
    with open(os.path.join(path, "progress.csv"), newline="") as file:
        for row in csv.DictReader(file):
            if row.get(SCORE, "") != "" and row.get(STEP, "") != "":
                steps.append(float(row[STEP]))
                scores.append(float(row[SCORE]))
    return last_per_step(np.asarray(steps), np.asarray(scores))


def bandit_columns(path: str) -> dict:
    """
    :return: what the mixing strategy saw (``mixing_history.csv``): its number of rounds, the mean of their rewards
        and the share of rounds whose reward was 0 (a bandit whose rewards are all 0 chooses by its bonus alone);
        NaN for a run without a history (fixed ratios log one too, their "rounds" are the same episodes)
    """
    history = os.path.join(path, "mixing_history.csv")
    rewards = []
    if os.path.isfile(history):
        with open(history, newline="") as file:
            rewards = [float(row["reward"]) for row in csv.DictReader(file) if row.get("reward", "") != ""]
    if not rewards:
        return {"rounds": 0, "round_reward_mean": math.nan, "zero_reward_share": math.nan}
    return {
        "rounds": len(rewards),
        "round_reward_mean": float(np.mean(rewards)),
        "zero_reward_share": float(np.mean(np.asarray(rewards) == 0.0)),
    }


def pretrain_folder(path: str, root: str) -> str:
    """:return: the pre-training run of the fine-tuning run ``path`` in ``root`` (``run_study.py``'s layout)"""
    task, backbone, _, seed = os.path.relpath(path, os.path.join(root, "finetune")).split(os.sep)
    return os.path.join(root, "pretrain", task, backbone, seed)


def run_row(path: str, root: str) -> dict:
    config = yaml.safe_load(open(os.path.join(path, "config.yml")))
    summary = yaml.safe_load(open(os.path.join(path, "summary.yml")))
    parts = os.path.relpath(path, os.path.join(root, "finetune")).split(os.sep)
    steps, scores = evaluations(path)
    total = float(config["online_steps"])
    early = scores[(steps > 0) & (steps <= 0.1 * total)]
    auc = float(np.trapezoid(scores, steps) / (steps[-1] - steps[0])) if len(steps) > 1 else math.nan
    pretrain_score, pretrain = math.nan, pretrain_folder(path, root)
    if os.path.isdir(pretrain):
        _, pre_scores = evaluations(pretrain)
        pretrain_score = float(pre_scores[0]) if len(pre_scores) else math.nan
    return {
        "task": parts[0],
        "backbone": parts[1],
        "runs": os.path.basename(os.path.abspath(root)),
        "method": config.get("label") or config.get("mixing"),
        "seed": int(config["seed"]),
        "pretrain_score": pretrain_score,
        "start_score": float(scores[0]) if len(scores) else math.nan,
        "min_first_10pct": float(early.min()) if len(early) else math.nan,
        "final_score": float(scores[-1]) if len(scores) else math.nan,
        "auc": auc,
        **bandit_columns(path),
        "pex_new_policy_share": logged_mean(path, "pex/new_policy_share"),
        "br_offline_fraction": logged_mean(path, "br/offline_fraction"),
        "online_steps": int(summary.get("online_steps", 0)),
        "wall_time_s": summary.get("wall_time_s"),
        "path": _archive_name(path, root),
    }


def _archive_name(path: str, root: str) -> str:
    """:return: ``path`` named from its ``--runs`` folder on: ``study5/finetune/...``"""
    return os.path.relpath(path, os.path.dirname(os.path.abspath(root)))


def mean_se(values: list[float]) -> tuple[float, float]:
    values = [v for v in values if not math.isnan(v)]
    if not values:
        return math.nan, math.nan
    se = float(np.std(values, ddof=1) / math.sqrt(len(values))) if len(values) > 1 else math.nan
    return float(np.mean(values)), se


#: the rows marked against the best fixed ratio: ROAD and its appendix variants
BANDITS = ("road", "discounted-ucb", "sliding-window-ucb", "delayed-ucb")


def pool_names(pools: list[list[str]], names: list[str]) -> dict[str, str]:
    """
    :param pools: groups of ``--runs`` folder names (``--pool``) whose runs make one table per task and backbone
    :param names: the ``--runs`` folder names
    :return: the table group of each folder name: its pool's names joined by ``+``, or the folder's own name
    """
    group = {name: name for name in names}
    for pool in pools:
        unknown = [name for name in pool if name not in group]
        if unknown:
            raise SystemExit(f"--pool names folders that are not among --runs: {', '.join(unknown)}. Pass them to --runs too.")
        taken = [name for name in pool if group[name] != name]
        if taken or len(pool) < 2 or len(set(pool)) < len(pool):
            raise SystemExit(f"--pool {' '.join(pool)}: a pool needs two or more distinct folders, each in one pool only.")
        for name in pool:
            group[name] = "+".join(pool)
    return group


def tables(rows: list[dict], group: "dict[str, str] | None" = None) -> str:
    """
    :param rows: :func:`run_row`'s rows
    :param group: the table group of each ``--runs`` folder name (:func:`pool_names`); by default each its own
    :return: one table per task, backbone and group: the rows of one seed in a table share their pre-training, so a
        method run again in a later session's folder is a row of that folder's table unless the two are pooled,
        and pooling two folders that fine-tuned the same seed of a cell is refused
    """
    group = group or {}
    rows = [{**r, "group": group.get(r["runs"], r["runs"])} for r in rows]
    lines = [
        "Written by `summarize.py`. Mean ± standard error over seeds. *lowest in first 10%*: the lowest evaluation after",
        "step 0 up to a tenth of the online steps. *AUC*: the mean normalized score over the online phase (trapezoids).",
        "*best fixed*: the best of the fixed rows of that table, on the seeds they all ran (ties: the other metric).",
        "A bandit row is *above* or *below* it when the means differ by more than twice `sqrt(se1^2 + se2^2)` on the",
        "seeds the two rows share (named when not all of both), else *within noise*.",
        "",
    ]
    for task, backbone, runs in sorted({(r["task"], r["backbone"], r["group"]) for r in rows}):
        cell = [r for r in rows if (r["task"], r["backbone"], r["group"]) == (task, backbone, runs)]
        for seed in sorted({r["seed"] for r in cell}):
            folders = sorted({r["runs"] for r in cell if r["seed"] == seed})
            if len(folders) > 1:
                raise SystemExit(
                    f"--pool: seed {seed} of {task}, {backbone} was fine-tuned in each of {', '.join(folders)}, from "
                    "different pre-trainings, and one table cannot hold both. Leave these folders in separate pools."
                )
        methods = sorted({r["method"] for r in cell}, key=_method_order)
        stats, seeds = {}, {}
        for method in methods:
            mine = [r for r in cell if r["method"] == method]
            stats[method] = {key: mean_se([r[key] for r in mine]) for key in METRICS}
            stats[method]["n"] = len(mine)
            seeds[method] = {r["seed"] for r in mine}
        by_final = _marks(cell, methods, seeds, "final_score", "auc")
        by_auc = _marks(cell, methods, seeds, "auc", "final_score")
        present = "+".join(dict.fromkeys(r["runs"] for r in cell))  # the folders with runs in this cell, in --runs order
        lines += [f"### {task}, {backbone} (`{present}`)", ""]
        lines += [
            "| method | seeds | after pre-training | lowest in first 10% | final | AUC "
            "| vs best fixed, by final | vs best fixed, by AUC |",
            "| --- | ---: | ---: | ---: | ---: | ---: | --- | --- |",
        ]
        for method in methods:
            cells = [_fmt(*stats[method][key]) for key in METRICS]
            lines.append(
                f"| {method} | {stats[method]['n']} | " + " | ".join(cells) + f" | {by_final[method]} | {by_auc[method]} |"
            )
        lines.append("")
    return "\n".join(lines)


def _marks(cell: list[dict], methods: list[str], seeds: dict[str, set], key: str, tie: str) -> dict[str, str]:
    """
    :param cell: the rows of one table
    :param methods: its methods
    :param seeds: the seeds of each method
    :param key: the metric that ranks the fixed ratios and judges the bandit rows (``final_score`` or ``auc``)
    :param tie: the metric that breaks ties of ``key`` (common with success rates)
    :return: each method's mark: ``**best fixed**`` on the best fixed ratio of its family (PEX's rows are set against
        PEX's fixed rows), chosen on the seeds that all of the family's fixed ratios ran (a seed whose block is half
        run must not pick it); above, within noise or below it on each bandit row, judged on the seeds the two rows
        share; empty on the other rows
    """
    marks = dict.fromkeys(methods, "")
    for family in {_family(m) for m in methods}:
        fixed = [m for m in methods if _family(m) == family and m[len(family) :].startswith("fixed:")]
        if not fixed:
            continue
        shared = set.intersection(*(seeds[m] for m in fixed)) or set.union(*(seeds[m] for m in fixed))
        rank = {m: (_rankable(_on(cell, m, shared, key)[0]), _rankable(_on(cell, m, shared, tie)[0])) for m in fixed}
        best = max(fixed, key=rank.__getitem__)
        if rank[best][0] == -math.inf:
            continue  # no fixed ratio has a value of this metric: none is best, and nothing is judged against one
        marks[best] = "**best fixed**" if not family else f"**best {family}fixed**"
        for method in methods:
            if _family(method) != family or not method[len(family) :].startswith(BANDITS):
                continue
            shared = seeds[method] & seeds[best]  # so that a row with fewer seeds meets the same pre-trainings
            if len(shared) < 2:
                marks[method] = "n/a (one seed)" if min(len(seeds[method]), len(seeds[best])) < 2 else "n/a (< 2 shared seeds)"
            else:
                marks[method] = _compare(_on(cell, method, shared, key), _on(cell, best, shared, key))
                if seeds[method] != seeds[best]:
                    marks[method] += f" (on seeds {', '.join(str(seed) for seed in sorted(shared))})"
    return marks


def _rankable(mean: float) -> float:
    """
    :return: ``mean`` rounded to 9 decimals, so that equal sums of success rates tie exactly (and the tie metric
        decides) however the floating-point sum rounded them; ``-inf`` for NaN, which ``max`` would otherwise keep
    """
    return -math.inf if math.isnan(mean) else round(mean, 9)


def _on(cell: list[dict], method: str, chosen: set, key: str) -> tuple[float, float]:
    """:return: mean and standard error of ``method``'s ``key`` over its rows of ``cell`` whose seed is in ``chosen``"""
    return mean_se([r[key] for r in cell if r["method"] == method and r["seed"] in chosen])


def _family(method: str) -> str:
    """:return: the prefix of a method label that adds to the mixing (``"pex+"`` of ``pex+road``), or ``""``"""
    return method.split("+", 1)[0] + "+" if "+" in method else ""


def _compare(mine: tuple[float, float], best: tuple[float, float]) -> str:
    (m1, s1), (m2, s2) = mine, best
    noise = 2 * math.sqrt((0 if math.isnan(s1) else s1) ** 2 + (0 if math.isnan(s2) else s2) ** 2)
    if m1 - m2 > noise:
        return "above"
    if m2 - m1 > noise:
        return "below"
    return "within noise"


def _fmt(mean: float, se: float) -> str:
    if math.isnan(mean):
        return "-"
    return f"{mean:.2f}" if math.isnan(se) else f"{mean:.2f} ± {se:.2f}"


def _method_order(method: str) -> tuple[int, str]:
    order = ("fixed:", "buffer", "decreasing", "uniform", "road", "discounted", "sliding", "delayed", "balanced", "pex")
    return next((i for i, prefix in enumerate(order) if method.startswith(prefix)), len(order)), method


def write_csv(path: str, rows: list[dict]) -> None:
    if not rows:
        return
    with open(path, "w", newline="") as file:
        writer = csv.DictWriter(file, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)


def finished_runs(root: str, phase: str) -> list[str]:
    """
    :return: the run folders of ``root/phase`` that have finished: a ``summary.yml`` and a ``progress.csv``, and no
        ``RUNNING`` marker (a finished run being resumed to more steps, or killed while it ended, has all three: its
        last evaluation is not its final score)
    """
    return sorted(
        os.path.dirname(p)
        for p in glob.glob(os.path.join(root, phase, "**", "summary.yml"), recursive=True)
        if os.path.isfile(os.path.join(os.path.dirname(p), "progress.csv"))
        and not os.path.exists(os.path.join(os.path.dirname(p), "RUNNING"))
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--runs", nargs="+", default=["runs/study"], help="run_study.py --out folders")
    parser.add_argument("--out", default=os.path.join(os.path.dirname(os.path.abspath(__file__)), "results"))
    parser.add_argument(
        "--pool", nargs="+", action="append", default=[], metavar="NAME",
        help="--runs folder names (e.g. study11 study12) whose runs make one table per task and backbone; repeatable",
    )  # fmt: skip
    args = parser.parse_args(argv)
    names = [os.path.basename(os.path.abspath(root)) for root in args.runs]
    if len(set(names)) < len(names):
        raise SystemExit(f"The --runs folders need distinct names (raw.tar.xz is named by them): {', '.join(args.runs)}.")
    group = pool_names(args.pool, names)
    pre_rows, rows, archived = [], [], []
    for root, name in zip(args.runs, names, strict=True):
        for path in finished_runs(root, "pretrain"):
            task, backbone, seed = os.path.relpath(path, os.path.join(root, "pretrain")).split(os.sep)
            _, scores = evaluations(path)
            score = float(scores[0]) if len(scores) else math.nan
            pre_rows.append({"task": task, "backbone": backbone, "seed": int(seed[1:]), "score": score, "runs": name})
            archived.append((path, root))
        for path in finished_runs(root, "finetune"):
            rows.append(run_row(path, root))
            archived.append((path, root))
    text = tables(rows, group)  # before anything is written: a refused pool leaves --out as it was
    os.makedirs(args.out, exist_ok=True)
    write_csv(os.path.join(args.out, "pretrain.csv"), pre_rows)
    write_csv(os.path.join(args.out, "runs.csv"), rows)
    with open(os.path.join(args.out, "tables.md"), "w") as file:
        file.write(text)
    with tarfile.open(os.path.join(args.out, "raw.tar.xz"), "w:xz") as archive:
        for path, root in archived:
            for file_name in RAW_FILES:
                source = os.path.join(path, file_name)
                if os.path.isfile(source):
                    data = open(source, "rb").read()
                    info = tarfile.TarInfo(os.path.join(_archive_name(path, root), file_name))
                    info.size, info.mtime = len(data), 0
                    archive.addfile(info, io.BytesIO(data))
    print(f"{len(pre_rows)} pre-training runs, {len(rows)} fine-tuning runs -> {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
