"""
The paper's figures from run folders (``sb3-road plot``).

A run folder, as ``sb3-road train`` writes it, holds:

- ``config.yml``: the fully resolved configuration (``env``, ``algo``, ``mixing``, ``seed``, ...);
- ``progress.csv``: SB3's CSV logger (``time/total_timesteps``, ``eval/normalized_score``, ``road/mixing_ratio``, ...);
- ``mixing_history.csv``: one row per update of the mixing strategy, ``step,m,reward``: the step at which the
  interval ended, the ``m`` in play during it, and its reward;
- ``model.zip`` and TensorBoard logs (not read here).

Each figure also writes a CSV of the numbers behind it, next to the image (``FIG.csv`` for ``FIG.png``).
matplotlib (and rliable, for ``aggregate``) are imported only here, inside the functions.
"""

import contextlib
import csv
import glob
import math
import os
import re
import warnings
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import yaml

PLOT_KINDS = ("curves", "mixing", "pulls", "sensitivity", "aggregate", "fixed-average")
STEP_KEY = "time/total_timesteps"
SCORE_KEY = "eval/normalized_score"
#: The marker of a run that has not finished (:data:`sb3_road.training.RUNNING`, not imported: it loads torch).
RUNNING = "RUNNING"
#: The method of a run without an online phase (``online_steps: 0``): its score is the one after pre-training.
PRETRAINING = "pre-training"


def last_per_step(steps: np.ndarray, values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """
    A resumed run may log a step twice (once before the kill, once after): keep the last value of each step.

    :param steps: the logged steps, in the order of the rows
    :param values: the value logged with each
    :return: ``(steps, values)``, one per distinct step, in the order of the steps
    """
    steps, values = np.asarray(steps), np.asarray(values)
    unique_steps, last = np.unique(steps[::-1], return_index=True)
    return unique_steps, values[len(steps) - 1 - last]


@dataclass
class Run:
    """
    One run folder, read back.

    :param path: the folder
    :param config: its ``config.yml``
    :param progress: columns of ``progress.csv`` (name -> float array, NaN where a row has no value)
    :param mixing_history: ``(steps, m, reward)`` arrays from ``mixing_history.csv`` (empty when absent)
    :param algo_in_task: name the task with the algorithm, ``"TASK (ALGO)"``, so that one task run with two
        algorithms counts as two tasks (``sb3-road plot --tasks-by-algo``)
    """

    path: str
    config: dict[str, Any]
    progress: dict[str, np.ndarray] = field(default_factory=dict)
    mixing_history: tuple[np.ndarray, np.ndarray, np.ndarray] = field(
        default_factory=lambda: (np.zeros(0), np.zeros(0), np.zeros(0))
    )
    algo_in_task: bool = False

    @property
    def task(self) -> str:
        """
        The task's name: the config's ``task``; else the dataset when it is a Minari id (two datasets of one env are
        two tasks; a file path is not a name, it differs from machine to machine); else the env. With
        ``algo_in_task``, followed by the algorithm in parentheses.
        """
        name = self._task_name()
        return f"{name} ({self.config.get('algo', '?')})" if self.algo_in_task else name

    def _task_name(self) -> str:
        if self.config.get("task"):
            return str(self.config["task"])
        dataset = str(self.config.get("dataset") or "")
        is_path = dataset.endswith((".npz", ".hdf5")) or os.path.isabs(dataset) or dataset.startswith(".")
        if dataset and not is_path and not os.path.exists(dataset):
            return dataset
        return str(self.config.get("env", "?"))

    @property
    def seed(self) -> Any:
        return self.config.get("seed")

    def method(self, with_algo: bool = False) -> str:
        """
        :param with_algo: prefix the algorithm (``calql/road``)
        :return: the run's label, else its mixing spec; a run without an online phase (``online_steps: 0``, a
            pre-training as ``run_study.py`` and ``sb3-road sweep`` save them) is ``PRETRAINING``: its spec never acted
        """
        if self.config.get("label"):
            mixing = str(self.config["label"])
        elif self.config.get("online_steps") == 0:
            mixing = PRETRAINING
        else:
            mixing = str(self.config.get("mixing", "?"))
        return f"{self.config.get('algo', '?')}/{mixing}" if with_algo else mixing

    @property
    def mixing_spec(self) -> str:
        """:return: the mixing spec the run was configured with (whatever its label says)"""
        return str(self.config.get("mixing", ""))

    def scores(self) -> tuple[np.ndarray, np.ndarray]:
        """:return: ``(steps, normalized scores)`` of the evaluations"""
        if SCORE_KEY not in self.progress or STEP_KEY not in self.progress:
            return np.zeros(0), np.zeros(0)
        steps, scores = self.progress[STEP_KEY], self.progress[SCORE_KEY]
        keep = ~np.isnan(scores) & ~np.isnan(steps)
        return last_per_step(steps[keep], scores[keep])

    def final_score(self) -> float:
        """:return: the last evaluation's normalized score (NaN without evaluations)"""
        _, scores = self.scores()
        return float(scores[-1]) if len(scores) else math.nan


def is_run_dir(path: str) -> bool:
    """:return: whether ``path`` is a run folder (it has ``config.yml`` and ``progress.csv``)"""
    return os.path.isfile(os.path.join(path, "config.yml")) and os.path.isfile(os.path.join(path, "progress.csv"))


def _read_csv_columns(path: str) -> dict[str, np.ndarray]:
    with open(path, newline="") as file:
        reader = csv.DictReader(file)
        rows = list(reader)
        names = reader.fieldnames or []
    columns: dict[str, np.ndarray] = {}
    for name in names:
        values = []
        for row in rows:
            text = row.get(name)
            try:
                values.append(float(text) if text not in (None, "") else math.nan)
            except ValueError:
                values.append(math.nan)
        columns[name] = np.asarray(values, dtype=np.float64)
    return columns


def load_run(path: str) -> Run:
    """
    :param path: a run folder
    :return: the run, read back
    """
    if not is_run_dir(path):
        raise ValueError(f"{path!r} is not a run folder (it needs config.yml and progress.csv, as `sb3-road train` writes).")
    with open(os.path.join(path, "config.yml")) as file:
        config = yaml.safe_load(file) or {}
    run = Run(path=path, config=config, progress=_read_csv_columns(os.path.join(path, "progress.csv")))
    history_path = os.path.join(path, "mixing_history.csv")
    if os.path.isfile(history_path):
        history = _read_csv_columns(history_path)
        if history and "step" in history and "m" in history:
            run.mixing_history = (history["step"], history["m"], history.get("reward", np.full(len(history["m"]), np.nan)))
    return run


def is_unfinished(path: str) -> bool:
    """:return: whether the run folder ``path`` is still running or was killed (it has the ``RUNNING`` marker)"""
    return os.path.isfile(os.path.join(path, RUNNING))


def find_runs(patterns: list[str], include_unfinished: bool = False) -> list[Run]:
    """
    :param patterns: run folders, globs, or folders that hold run folders (searched recursively)
    :param include_unfinished: also read runs that have not finished (``RUNNING`` marker); by default they are
        left out with a warning, since their last evaluation would count as their final score
    :return: the runs, sorted by path
    """
    paths: set[str] = set()
    for pattern in patterns:
        matches = sorted(glob.glob(pattern)) or ([pattern] if os.path.exists(pattern) else [])
        if not matches:
            raise ValueError(f"No run folder matches {pattern!r}.")
        for match in matches:
            if is_run_dir(match):
                paths.add(os.path.normpath(match))
            elif os.path.isdir(match):
                for root, folders, files in os.walk(match):
                    if "manifest.json" in files:  # a checkpoint (a run's, or a copy Tune keeps): not a run
                        folders.clear()
                    elif is_run_dir(root):
                        paths.add(os.path.normpath(root))
                        folders.clear()  # not into a run's own folders: its checkpoints/ hold earlier copies of it
    if not paths:
        raise ValueError(f"No run folders (config.yml + progress.csv) found in {', '.join(patterns)}.")
    unfinished = sorted(path for path in paths if is_unfinished(path))
    if unfinished and not include_unfinished:
        if len(unfinished) == len(paths):
            raise ValueError(
                f"Every run found ({len(paths)}) is unfinished (it has a {RUNNING} marker: still running, or killed; "
                "`sb3-road train --resume RUN` finishes a killed one). Wait for them, or pass --include-unfinished "
                "to plot them as they are."
            )
        shown = ", ".join(unfinished[:3]) + (f" and {len(unfinished) - 3} more" if len(unfinished) > 3 else "")
        warnings.warn(
            f"Left out {len(unfinished)} unfinished run(s) ({RUNNING} marker: still running, or killed): {shown}. "
            "Pass --include-unfinished to plot them as they are.",
            stacklevel=2,
        )
        paths -= set(unfinished)
    return [load_run(path) for path in sorted(paths)]


def _group(runs: list[Run]) -> dict[str, dict[str, list[Run]]]:
    """
    task -> method -> runs; the method names carry the algorithm when the runs use several, unless the task names
    carry it (``Run.algo_in_task``).
    """
    with_algo = len({run.config.get("algo") for run in runs}) > 1 and not any(run.algo_in_task for run in runs)
    groups: dict[str, dict[str, list[Run]]] = {}
    for run in runs:
        groups.setdefault(run.task, {}).setdefault(run.method(with_algo), []).append(run)
    return groups


def _write_csv(path: str, header: list[str], rows: list[list[Any]]) -> None:
    temporary = f"{path}.tmp"
    with open(temporary, "w", newline="") as file:
        writer = csv.writer(file)
        writer.writerow(header)
        writer.writerows(rows)
    os.replace(temporary, path)


def _figure(n_panels: int, width: float = 4.0, height: float = 3.2):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n_cols = min(n_panels, 4)
    n_rows = math.ceil(n_panels / n_cols)
    figure, axes = plt.subplots(n_rows, n_cols, figsize=(width * n_cols, height * n_rows), squeeze=False)
    for extra in axes.flat[n_panels:]:
        extra.set_visible(False)
    return figure, list(axes.flat[:n_panels])


def _method_colours(methods: list[str]) -> dict[str, Any]:
    """:return: a distinct colour for each method (tab10 up to 10 methods, tab20 beyond)"""
    import matplotlib

    cmap = matplotlib.colormaps["tab10" if len(methods) <= 10 else "tab20"]
    return {method: cmap(i % cmap.N) for i, method in enumerate(methods)}


def _save(figure, out: str) -> None:
    import matplotlib.pyplot as plt

    root, extension = os.path.splitext(out)
    temporary = f"{root}.tmp{extension or '.png'}"
    figure.tight_layout()
    figure.savefig(temporary, dpi=120, bbox_inches="tight")  # keeps a legend placed outside the axes
    plt.close(figure)
    os.replace(temporary, out)


def _check_out(out: str) -> None:
    """:raises ValueError: when ``out`` cannot be an image file: empty, a folder, or under a file"""
    if not out or os.path.basename(out) in ("", ".", ".."):
        raise ValueError(f"--out {out!r}: give the path of an image file, e.g. fig/curves.png.")
    if os.path.isdir(out):
        example = os.path.join(out, "curves.png")
        raise ValueError(f"--out {out!r} is a folder: give the path of an image file in it, e.g. {example}.")
    parent = os.path.dirname(os.path.abspath(out))
    while parent and not os.path.exists(parent):
        parent = os.path.dirname(parent)
    if parent and not os.path.isdir(parent):
        raise ValueError(f"--out {out!r} cannot be written: {parent} is a file, not a folder.")


def csv_path_for(out: str) -> str:
    """:return: where the numbers behind the figure ``out`` go"""
    return os.path.splitext(out)[0] + ".csv"


# ---------------------------------------------------------------------------------------------- curves
def curve_statistics(runs: list[Run]) -> list[list[Any]]:
    """
    Mean and standard deviation over seeds of the normalized score, on the evaluation steps that every seed
    of a method reached (each seed's curve interpolated linearly between its evaluations).

    :param runs: the runs
    :return: rows ``task, method, step, mean, std, n_seeds``
    """
    rows = []
    for task, methods in sorted(_group(runs).items()):
        for method, group in sorted(methods.items()):
            curves = [run.scores() for run in group]
            curves = [(s, v) for s, v in curves if len(s)]
            if not curves:
                continue
            low = max(s[0] for s, _ in curves)
            high = min(s[-1] for s, _ in curves)
            grid = np.unique(np.concatenate([s for s, _ in curves]))
            grid = grid[(grid >= low) & (grid <= high)]
            values = np.stack([np.interp(grid, s, v) for s, v in curves])
            for step, mean, std in zip(grid, values.mean(axis=0), values.std(axis=0), strict=True):
                rows.append([task, method, int(step), float(mean), float(std), len(curves)])
    return rows


def plot_curves(runs: list[Run], out: str) -> str:
    """
    Normalized return curves: mean and a band of one standard deviation over seeds, one line per method,
    one panel per task (the paper's Figures 3 and 4).

    :param runs: the runs
    :param out: the image path
    :return: the CSV path
    """
    rows = curve_statistics(runs)
    if not rows:
        logged = any(np.isfinite(run.progress.get("eval/mean_reward", np.zeros(0))).any() for run in runs)
        hint = (
            " The runs evaluated, but without a normalized score: their dataset has no reference scores "
            "(ref_min_score, ref_max_score), so eval/normalized_score is NaN; give the dataset its reference scores."
            if logged
            else ""
        )
        raise ValueError(f"No evaluations ({SCORE_KEY}) in the runs' progress.csv: nothing to plot.{hint}")
    tasks = sorted({row[0] for row in rows})
    figure, axes = _figure(len(tasks))
    methods = sorted({row[1] for row in rows})
    colours = _method_colours(methods)  # one colour per method, the same in every panel
    for axis, task in zip(axes, tasks, strict=True):
        for method in sorted({row[1] for row in rows if row[0] == task}):
            data = np.array([row[2:5] for row in rows if row[0] == task and row[1] == method], dtype=np.float64)
            axis.plot(data[:, 0], data[:, 1], label=method, color=colours[method])
            axis.fill_between(data[:, 0], data[:, 1] - data[:, 2], data[:, 1] + data[:, 2], alpha=0.15, color=colours[method])
        axis.set_title(task)
        axis.set_xlabel("environment steps")
        axis.set_ylabel("normalized return")
    # one legend outside the panels, so that it hides no curve
    entries: dict[str, Any] = {}
    for axis in axes:
        for handle, label in zip(*axis.get_legend_handles_labels()):
            entries.setdefault(label, handle)
    figure.legend(list(entries.values()), list(entries), loc="center left", bbox_to_anchor=(1.0, 0.5), fontsize="small")
    _save(figure, out)
    csv_path = csv_path_for(out)
    _write_csv(csv_path, ["task", "method", "step", "mean", "std", "n_seeds"], rows)
    return csv_path


# ---------------------------------------------------------------------------------------------- mixing
def mixing_statistics(runs: list[Run]) -> list[list[Any]]:
    """
    The mixing ratio over training steps, averaged over seeds.

    A ``mixing_history.csv`` row ``(step, m, reward)`` says that ``m`` was in play during the interval that ended at
    ``step``, which began at the previous row's step (the first interval at step 0, where fine-tuning starts). A
    row of the result at ``step`` holds the mean over seeds of the ``m`` in play just before ``step`` (during the
    interval of the grid that ends there); the row at step 0 holds the first interval's ``m``. The grid is 0 and the
    union of the steps at which the seeds' intervals ended, up to the earliest last step over the seeds (beyond it,
    a seed has no recorded ratio).

    :param runs: the runs
    :return: rows ``task, method, step, mean_m, std_m, n_seeds``
    """
    rows = []
    for task, methods in sorted(_group(runs).items()):
        for method, group in sorted(methods.items()):
            histories = [run.mixing_history[:2] for run in group if len(run.mixing_history[0])]
            if not histories:
                continue
            orders = [np.argsort(steps, kind="stable") for steps, _ in histories]
            histories = [(steps[order], ratios[order]) for (steps, ratios), order in zip(histories, orders, strict=True)]
            end = min(steps[-1] for steps, _ in histories)
            grid = np.unique(np.concatenate([[0], *[steps for steps, _ in histories]]))
            grid = grid[grid <= end]
            # the m in play just before each grid step: that of the first interval ending at or after it
            stacked = np.stack([ratios[np.searchsorted(steps, grid, side="left")] for steps, ratios in histories])
            for step, mean, std in zip(grid, stacked.mean(axis=0), stacked.std(axis=0), strict=True):
                rows.append([task, method, int(step), float(mean), float(std), len(histories)])
    return rows


def mixing_path(steps: np.ndarray, values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """
    The vertices of the step line that draws ``values[i]`` over the interval from ``steps[i - 1]`` to ``steps[i]``,
    for the rows of :func:`mixing_statistics` (whose ``values[0]``, at step 0, is the first interval's value).

    :param steps: the grid, increasing
    :param values: one value per grid step
    :return: x and y of the line's vertices
    """
    if len(steps) < 2:
        return np.asarray(steps), np.asarray(values)
    x = np.empty(2 * (len(steps) - 1))
    x[0::2], x[1::2] = steps[:-1], steps[1:]
    return x, np.repeat(values[1:], 2)


def plot_mixing(runs: list[Run], out: str) -> str:
    """
    The mixing-ratio pattern over training steps (the paper's Figure 5): each ``m`` drawn over the interval in
    which it was in play, the band one standard deviation over seeds.

    :param runs: the runs
    :param out: the image path
    :return: the CSV path
    """
    rows = mixing_statistics(runs)
    if not rows:
        raise ValueError("No mixing_history.csv with rows in the runs: nothing to plot (fixed-ratio runs have none).")
    tasks = sorted({row[0] for row in rows})
    figure, axes = _figure(len(tasks))
    for axis, task in zip(axes, tasks, strict=True):
        for method in sorted({row[1] for row in rows if row[0] == task}):
            data = np.array([row[2:5] for row in rows if row[0] == task and row[1] == method], dtype=np.float64)
            x, mean = mixing_path(data[:, 0], data[:, 1])
            _, std = mixing_path(data[:, 0], data[:, 2])
            axis.plot(x, mean, label=method)
            axis.fill_between(x, mean - std, mean + std, alpha=0.2)
        axis.set_title(task)
        axis.set_xlabel("environment steps")
        axis.set_ylabel("mixing ratio m")
        axis.set_ylim(-0.02, 1.02)
        axis.legend(fontsize="small")
    _save(figure, out)
    csv_path = csv_path_for(out)
    _write_csv(csv_path, ["task", "method", "step", "mean_m", "std_m", "n_seeds"], rows)
    return csv_path


# ---------------------------------------------------------------------------------------------- pulls
def pull_statistics(runs: list[Run]) -> list[list[Any]]:
    """
    The share of the strategy's intervals spent on each arm ``m`` over the whole run, mean and standard deviation
    over seeds: does the bandit settle on an arm, or spread its pulls like Uniform?

    :param runs: the runs (those without a ``mixing_history.csv`` are left out)
    :return: rows ``task, method, m, mean_share, std_share, n_seeds``
    """
    rows = []
    for task, methods in sorted(_group(runs).items()):
        for method, group in sorted(methods.items()):
            histories = [run.mixing_history[1] for run in group if len(run.mixing_history[1])]
            if not histories:
                continue
            # the strategy's arms (an arm it never pulled has share 0), and any other ratio the histories hold
            declared = [arm for run in group for arm in _strategy_arms(run.mixing_spec)]
            arms = np.unique(np.round(np.concatenate([*histories, np.asarray(declared, dtype=np.float64)]), 6))
            shares = np.array([[np.mean(np.isclose(ratios, arm)) for arm in arms] for ratios in histories])
            for arm, mean, std in zip(arms, shares.mean(axis=0), shares.std(axis=0), strict=True):
                rows.append([task, method, float(arm), float(mean), float(std), len(histories)])
    return rows


def _strategy_arms(spec: str) -> tuple[float, ...]:
    """:return: the arms of the mixing strategy that ``spec`` builds (``road``: 0.1, ..., 0.5), or () without any"""
    try:
        from sb3_road.mixing import parse_mixing_spec

        strategy = parse_mixing_spec(spec)
    except Exception:  # a spec of another version, or one that names no strategy (``buffer``)
        return ()
    strategy = strategy[0] if isinstance(strategy, tuple) else strategy
    return tuple(float(arm) for arm in getattr(strategy, "arms", None) or ())


def pull_bar_layout(rows: list[list[Any]]) -> tuple[list[float], dict[str, tuple[np.ndarray, float, np.ndarray, np.ndarray]]]:
    """
    Where the bars of one panel of :func:`plot_pulls` stand: one slot per arm of any method in the panel, so that
    methods with different arm sets (``road`` and ``road:arms=0.1,0.3,0.5,0.7,0.9``) put each bar over its own arm.

    :param rows: the rows of :func:`pull_statistics` for one task
    :return: the arms in slot order, and per method the bars' x positions, their width, shares and standard deviations
    """
    arms = sorted({float(row[2]) for row in rows})
    slot = {arm: index for index, arm in enumerate(arms)}
    methods = sorted({row[1] for row in rows})
    width = 0.8 / max(len(methods), 1)
    bars = {}
    for index, method in enumerate(methods):
        data = np.array([row[2:5] for row in rows if row[1] == method], dtype=np.float64)
        positions = np.array([slot[float(arm)] for arm in data[:, 0]]) + (index - (len(methods) - 1) / 2) * width
        bars[method] = (positions, width, data[:, 1], data[:, 2])
    return arms, bars


def plot_pulls(runs: list[Run], out: str) -> str:
    """
    Bars of the share of pulls per arm at the end of training, one group per method.

    :param runs: the runs
    :param out: the image path
    :return: the CSV path
    """
    rows = pull_statistics(runs)
    if not rows:
        raise ValueError("No mixing_history.csv with rows in the runs: nothing to plot (fixed-ratio runs have none).")
    tasks = sorted({row[0] for row in rows})
    figure, axes = _figure(len(tasks))
    for axis, task in zip(axes, tasks, strict=True):
        arms, bars = pull_bar_layout([row for row in rows if row[0] == task])
        for method, (positions, width, shares, stds) in bars.items():
            axis.bar(positions, shares, width, yerr=stds, capsize=2, label=method)
        axis.set_xticks(np.arange(len(arms)), [f"{arm:g}" for arm in arms])
        for n_arms in sorted({len(positions) for positions, *_ in bars.values()}):
            axis.axhline(1 / n_arms, color="grey", linestyle="--", linewidth=1, label=f"uniform over {n_arms} arms")
        axis.set_title(task)
        axis.set_xlabel("arm (mixing ratio m)")
        axis.set_ylabel("share of pulls")
        axis.legend(fontsize="small")
    _save(figure, out)
    csv_path = csv_path_for(out)
    _write_csv(csv_path, ["task", "method", "m", "mean_share", "std_share", "n_seeds"], rows)
    return csv_path


# ---------------------------------------------------------------------------------------------- sensitivity
def exploration_parameter(spec: str) -> float | None:
    """
    The exploration parameter ``c`` of a UCB-type mixing spec (``road:c=0.5``). A spec without ``c`` uses the
    strategy's default, read from ``sb3_road.mixing`` when it is importable.

    :param spec: a mixing spec
    :return: ``c``, or None for strategies without one
    """
    match = re.search(r"(?:^|[:,])c=([^,:]+)", str(spec))
    if match:
        return float(match.group(1))
    try:
        from sb3_road.mixing import parse_mixing_spec

        strategy = parse_mixing_spec(str(spec))
        strategy = strategy[0] if isinstance(strategy, tuple) else strategy
        c = getattr(strategy, "c", None)
        return None if c is None else float(c)
    except Exception:
        return None


def without_exploration_parameter(spec: str) -> str:
    """
    The strategy of a mixing spec, with its ``c`` left out: ``road:bonus=ucb1:c=2`` -> ``road:bonus=ucb1``, and
    ``road:0.5`` (``c`` as the bare first value of road/ucb) -> ``road``. The sensitivity plot draws one line per
    strategy, so that the two readings of Eq. 3 (``road:bonus=paper``, ``road:bonus=ucb1``) are not averaged together.

    :param spec: a mixing spec
    :return: the spec without its ``c`` field
    """
    from sb3_road.mixing import positional_argument

    name, *fields = [field.strip() for field in str(spec).split(":")]
    if fields and "=" not in fields[0].split()[0] and positional_argument(name) == "c":
        fields[0] = fields[0].split(maxsplit=1)[1] if len(fields[0].split()) > 1 else ""
    # only the c=value token goes: a sweep's label may go on after it ("road:c=0.5 cql_min_q_weight=5")
    fields = [re.sub(r"^c\s*=\s*\S+\s*", "", field) for field in fields]
    return ":".join([name, *(field for field in fields if field)])


def sensitivity_statistics(runs: list[Run]) -> list[list[Any]]:
    """
    Final normalized score against the exploration parameter ``c``, mean and standard deviation over seeds, for
    each strategy (the run's label or spec without its ``c``: ``road:bonus=paper`` and ``road:bonus=ucb1`` are two lines).

    :param runs: the runs (those without ``c`` are left out)
    :return: rows ``task, algo, strategy, c, mean, std, n_seeds``
    """
    table: dict[tuple[str, str, str, float], list[float]] = {}
    for run in runs:
        spec = str(run.config.get("mixing", ""))
        c = exploration_parameter(spec)
        score = run.final_score()
        if c is None or math.isnan(score):
            continue
        # by the run's label where it has one (`pex+road`: PEX's runs are not averaged into plain ROAD's)
        key = (run.task, str(run.config.get("algo", "?")), without_exploration_parameter(run.method()), c)
        table.setdefault(key, []).append(score)
    return [
        [task, algo, strategy, c, float(np.mean(scores)), float(np.std(scores)), len(scores)]
        for (task, algo, strategy, c), scores in sorted(table.items())
    ]


def plot_sensitivity(runs: list[Run], out: str) -> str:
    """
    Score against the exploration parameter ``c`` (the paper's Figure 6).

    :param runs: the runs
    :param out: the image path
    :return: the CSV path
    """
    rows = sensitivity_statistics(runs)
    if not rows:
        raise ValueError("No run with a UCB mixing spec (e.g. road:c=0.5) and an evaluation: nothing to plot.")
    tasks = sorted({row[0] for row in rows})
    figure, axes = _figure(len(tasks))
    for axis, task in zip(axes, tasks, strict=True):
        for algo, strategy in sorted({(row[1], row[2]) for row in rows if row[0] == task}):
            mine = [row[3:6] for row in rows if row[0] == task and row[1] == algo and row[2] == strategy]
            data = np.array(mine, dtype=np.float64)
            axis.errorbar(data[:, 0], data[:, 1], yerr=data[:, 2], marker="o", capsize=3, label=f"{algo} {strategy}")
        axis.set_title(task)
        axis.set_xlabel("exploration parameter c")
        axis.set_ylabel("final normalized return")
        axis.legend(fontsize="small")
    _save(figure, out)
    csv_path = csv_path_for(out)
    _write_csv(csv_path, ["task", "algo", "strategy", "c", "mean", "std", "n_seeds"], rows)
    return csv_path


# ---------------------------------------------------------------------------------------------- aggregate
def score_matrices(runs: list[Run]) -> tuple[dict[str, np.ndarray], list[str]]:
    """
    Final scores as rliable wants them: one ``(n_seeds, n_tasks)`` matrix per method, a row per seed that the
    method has an evaluated run of on every task (a seed that misses a task is left out of that method's rows, with a
    warning that names it).

    :param runs: the runs
    :return: ``(method -> matrix, task names)``
    """
    groups = _group(runs)
    tasks = sorted(groups)
    methods = sorted({method for per_task in groups.values() for method in per_task})
    matrices: dict[str, np.ndarray] = {}
    for method in methods:
        by_seed = []  # per task: seed -> final score, over the runs that were evaluated
        for task in tasks:
            scores: dict[Any, float] = {}
            for run in groups[task].get(method, []):
                score = run.final_score()
                if math.isnan(score):
                    continue
                if run.seed in scores:
                    raise ValueError(
                        f"Two runs of {method!r} on {task!r} have seed {run.seed!r} (one is {run.path}): a row of the "
                        "aggregate is one seed. Give one run folder per seed (a seed run in two folders is two runs)."
                    )
                scores[run.seed] = score
            if not scores:
                raise ValueError(f"Method {method!r} has no evaluated run on task {task!r}; aggregate needs every pair.")
            by_seed.append(scores)
        seeds = sorted(set.intersection(*(set(scores) for scores in by_seed)), key=_seed_order)
        if not seeds:
            raise ValueError(
                f"Method {method!r} has no seed that was evaluated on every task ({', '.join(tasks)}); a row of the "
                "aggregate is one seed's scores on all tasks."
            )
        left_out = sorted(set.union(*(set(scores) for scores in by_seed)) - set(seeds), key=_seed_order)
        if left_out:  # said, so that a seed missing on one task is not dropped from the others unnoticed
            where = "; ".join(
                f"seed {seed}: none on {', '.join(task for task, scores in zip(tasks, by_seed) if seed not in scores)}"
                for seed in left_out
            )
            warnings.warn(
                f"aggregate: {method!r} leaves out {len(left_out)} seed(s) not evaluated on every task ({where}).",
                stacklevel=2,
            )
        matrices[method] = np.array([[scores[seed] for scores in by_seed] for seed in seeds], dtype=np.float64)
    return matrices, tasks


def _seed_order(seed: Any) -> tuple[int, Any]:
    """:return: a sort key that puts integer seeds in numeric order (2 before 10), then the others as text"""
    return (0, int(seed)) if isinstance(seed, int) and not isinstance(seed, bool) else (1, str(seed))


def aggregate_statistics(runs: list[Run], reps: int = 2000, seed: int = 0) -> tuple[list[list[Any]], list[list[Any]]]:
    """
    IQM and mean with 95% stratified-bootstrap intervals per method, and the probability of improvement, computed
    with rliable: of each bandit strategy (a spec with an exploration parameter ``c``) over each other method when
    the runs hold both kinds, else of each method over each other one.

    :param runs: the runs
    :param reps: bootstrap repetitions
    :param seed: seed of the bootstrap
    :return: ``(rows method, metric, estimate, low, high, n_seeds, n_tasks ; rows x, y, probability, low, high)``
    """
    from rliable import library as rly
    from rliable import metrics

    matrices, tasks = score_matrices(runs)

    def iqm_and_mean(scores: np.ndarray) -> np.ndarray:
        return np.array([metrics.aggregate_iqm(scores), metrics.aggregate_mean(scores)])

    with warnings.catch_warnings(), _global_numpy_seed(seed):
        # rliable 1.2 hands arch a RandomState, which arch 7 accepts with a FutureWarning
        warnings.simplefilter("ignore", FutureWarning)
        point, interval = rly.get_interval_estimates(
            matrices, iqm_and_mean, reps=reps, random_state=np.random.RandomState(seed)
        )
    rows = []
    for method in sorted(matrices):
        for index, metric in enumerate(("IQM", "mean")):
            rows.append(
                [
                    method,
                    metric,
                    float(point[method][index]),
                    float(interval[method][0, index]),
                    float(interval[method][1, index]),
                    matrices[method].shape[0],
                    len(tasks),
                ]
            )
    improvement_rows = []
    # P(bandit > other) when the runs hold both kinds (what the paper's claim needs; all pairs grow like n^2 and
    # each is a bootstrap), else every ordered pair
    adaptive = _adaptive_methods(runs, matrices)
    wanted = (lambda x, y: x in adaptive and y not in adaptive) if 0 < len(adaptive) < len(matrices) else (lambda x, y: x != y)
    pairs = {f"{x},{y}": (matrices[x], matrices[y]) for x in sorted(matrices) for y in sorted(matrices) if wanted(x, y)}
    if pairs:
        with warnings.catch_warnings(), _global_numpy_seed(seed):
            warnings.simplefilter("ignore", FutureWarning)
            pair_point, pair_interval = rly.get_interval_estimates(
                pairs, metrics.probability_of_improvement, reps=reps, random_state=np.random.RandomState(seed)
            )
        for key in pairs:
            x, y = key.split(",", 1)
            improvement_rows.append(
                [x, y, float(np.squeeze(pair_point[key])), *(float(v) for v in np.ravel(pair_interval[key])[:2])]
            )
    return rows, improvement_rows


@contextlib.contextmanager
def _global_numpy_seed(seed: int) -> Iterator[None]:
    """
    Seed NumPy's global generator for the block, and give back the caller's state after it. rliable 1.2's
    stratified bootstraps draw their resampling indices with ``np.random.choice`` and leave the ``random_state``
    they are handed to arch, which draws nothing with it: without this, the intervals change from call to call.

    :param seed: seed of the global generator inside the block
    """
    state = np.random.get_state()
    np.random.seed(seed)
    try:
        yield
    finally:
        np.random.set_state(state)


def _adaptive_methods(runs: list[Run], methods: "dict[str, Any]") -> set[str]:
    """
    :return: the methods whose runs ran a bandit strategy (a spec with an exploration parameter): read from the
        runs' mixing specs, so that a labelled run (``pex+road``, ``ROAD every 5 episodes``) counts by what it ran
    """
    adaptive = set()
    for per_task in _group(runs).values():
        for method, group in per_task.items():
            if (
                method in methods
                and method != PRETRAINING
                and any(exploration_parameter(run.mixing_spec) is not None for run in group)
            ):
                adaptive.add(method)
    return adaptive


def plot_aggregate(runs: list[Run], out: str, reps: int = 2000, seed: int = 0) -> str:
    """
    IQM and mean over tasks and seeds with 95% stratified-bootstrap intervals, and the probability of improvement
    (rliable, Agarwal et al. 2021).

    :param runs: the runs
    :param out: the image path
    :param reps: bootstrap repetitions
    :param seed: seed of the bootstrap
    :return: the CSV path (the probabilities of improvement go to ``FIG_improvement.csv``)
    """
    rows, improvement_rows = aggregate_statistics(runs, reps=reps, seed=seed)
    methods = sorted({row[0] for row in rows})
    figure, axes = _figure(3 if improvement_rows else 2, width=4.0, height=0.5 + 0.45 * max(len(methods), 2))
    for axis, metric in zip(axes[:2], ("IQM", "mean"), strict=True):
        data = [row for row in rows if row[1] == metric]
        for position, row in enumerate(data):
            axis.plot([row[3], row[4]], [position, position], linewidth=6, alpha=0.5)
            axis.plot([row[2]], [position], "k|", markersize=12)
        axis.set_yticks(range(len(data)), [row[0] for row in data])
        axis.set_title(metric)
        axis.set_xlabel("normalized score")
    if improvement_rows:
        axis = axes[2]
        for position, row in enumerate(improvement_rows):
            axis.plot([row[3], row[4]], [position, position], linewidth=6, alpha=0.5)
            axis.plot([row[2]], [position], "k|", markersize=12)
        axis.set_yticks(range(len(improvement_rows)), [f"P({row[0]} > {row[1]})" for row in improvement_rows])
        axis.axvline(0.5, color="grey", linestyle="--", linewidth=1)
        axis.set_title("probability of improvement")
    _save(figure, out)
    csv_path = csv_path_for(out)
    _write_csv(csv_path, ["method", "metric", "estimate", "ci_low", "ci_high", "n_seeds", "n_tasks"], rows)
    if improvement_rows:
        _write_csv(
            os.path.splitext(out)[0] + "_improvement.csv",
            ["method_x", "method_y", "probability", "ci_low", "ci_high"],
            improvement_rows,
        )
    return csv_path


# ---------------------------------------------------------------------------------------------- fixed-average
def fixed_average_statistics(runs: list[Run]) -> list[list[Any]]:
    """
    Each method's final score averaged over tasks (the paper's Figures 13/14: the average of every fixed ratio
    against ROAD's). For each seed, the mean over tasks; then the mean and standard error over the seeds that
    every task has.

    :param runs: the runs
    :return: rows ``method, mean, se, n_seeds, n_tasks``
    """
    matrices, tasks = score_matrices(runs)
    rows = []
    for method, matrix in sorted(matrices.items(), key=lambda item: _fixed_first(item[0])):
        per_seed = matrix.mean(axis=1)
        se = float(np.std(per_seed, ddof=1) / np.sqrt(len(per_seed))) if len(per_seed) > 1 else math.nan
        rows.append([method, float(per_seed.mean()), se, matrix.shape[0], len(tasks)])
    return rows


def _fixed_first(method: str) -> tuple[int, str]:
    return (0 if "fixed:" in method else 1, method)


def plot_fixed_average(runs: list[Run], out: str) -> str:
    """
    Bars of each method's final score averaged over tasks, fixed ratios first.

    :param runs: the runs
    :param out: the image path
    :return: the CSV path
    """
    rows = fixed_average_statistics(runs)
    figure, axes = _figure(1, width=max(4.0, 0.6 * len(rows)))
    axis = axes[0]
    colours = ["tab:grey" if "fixed:" in row[0] else "tab:blue" for row in rows]
    axis.bar(range(len(rows)), [row[1] for row in rows], yerr=[row[2] for row in rows], capsize=3, color=colours)
    axis.set_xticks(range(len(rows)), [row[0] for row in rows], rotation=45, ha="right")
    axis.set_ylabel(f"final normalized score,\nmean over {rows[0][4]} task(s)")  # two lines: one is taller than the axes
    axis.set_title("fixed ratios (grey) against the others")
    _save(figure, out)
    csv_path = csv_path_for(out)
    _write_csv(csv_path, ["method", "mean", "se", "n_seeds", "n_tasks"], rows)
    return csv_path


PLOTTERS = {
    "curves": plot_curves,
    "mixing": plot_mixing,
    "pulls": plot_pulls,
    "sensitivity": plot_sensitivity,
    "aggregate": plot_aggregate,
    "fixed-average": plot_fixed_average,
}


def plot(
    patterns: list[str],
    out: str,
    kind: str = "curves",
    reps: int = 2000,
    tasks_by_algo: bool = False,
    include_unfinished: bool = False,
) -> str:
    """
    Draw one of :data:`PLOT_KINDS` from run folders.

    :param patterns: run folders or globs
    :param out: the image path (``.png``, ``.pdf``, ``.svg``)
    :param kind: the figure
    :param reps: bootstrap repetitions (``aggregate`` only)
    :param tasks_by_algo: count each (task, algorithm) pair as a task, ``"TASK (ALGO)"``, and name the methods
        without the algorithm: ``aggregate`` and ``fixed-average`` then pool, say, Cal-QL's and CQL's runs of
        ``road`` into one row over all the pairs
    :param include_unfinished: also draw runs that have not finished (``RUNNING`` marker), their last evaluation
        counting as their final score; by default they are left out with a warning
    :return: the path of the CSV with the numbers behind the figure
    """
    if kind not in PLOTTERS:
        raise ValueError(f"Unknown plot kind {kind!r}; choose one of {', '.join(PLOT_KINDS)}.")
    _check_out(out)
    if kind == "aggregate" and (isinstance(reps, bool) or not isinstance(reps, int) or reps < 1):
        raise ValueError(f"reps (--reps) must be a whole number of bootstrap draws, at least 1, got {reps!r}; e.g. 2000.")
    runs = find_runs(patterns, include_unfinished=include_unfinished)
    for run in runs:
        run.algo_in_task = tasks_by_algo
    directory = os.path.dirname(os.path.abspath(out))
    os.makedirs(directory, exist_ok=True)
    if kind == "aggregate":
        return plot_aggregate(runs, out, reps=reps)
    return PLOTTERS[kind](runs, out)
