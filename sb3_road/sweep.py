"""
``sb3-road sweep``: a grid of tasks x methods x algorithms x seeds, run as trials of Ray Tune.

A grid file (YAML) names a base configuration and the axes of the grid::

    base: ../calql-cpu.yml            # what `sb3-road train CONFIG.yml` reads (flat or rl-zoo3), relative to this file
    name: study-cpu                   # the experiment's name (default: the grid file's name)
    imports: [my_package.envs]        # modules each trial imports first (environments registered elsewhere)
    params: {eval_episodes: 5}        # like -p key=value: set in every cell
    axes:
      task:                           # env id, or env + dataset (+ name, + any key set for this task only)
        - {env: sb3_road/door-binary-v0, dataset: sb3_road/door-cloned-v0}
        - {env: sb3_road/door-binary-v0, dataset: sb3_road/door-cloned-low-v0}
      mixing: [fixed:0.5, buffer, road, "road:bonus=paper"]
      algo: [calql, cql]
      seed: [0, 1, 2, 3]
      cql_min_q_weight: [1, 5]        # any other configuration key is an axis too (like -p cql_min_q_weight=...)

A parameter of the mixing strategy (``c: [0.5, 1]``, ``window``, ...) is an axis too, appended to every cell's spec
(``road:c=0.5``), so every spec of that grid must take it.

Each cell (one value on every axis) is one configuration, resolved by :func:`sb3_road.config.resolve_config`
exactly as ``sb3-road train`` resolves its options, and each trial runs :func:`sb3_road.training.train_run` and
writes its run folder under ``OUT/runs/<cell>``. Everything is checked before Ray starts: every cell's keys, its
mixing spec, every environment and every dataset.

With ``pretraining: shared`` the cells that differ only in their online phase (the mixing spec and its parameters)
fine-tune from one offline pre-training: the sweep first runs each distinct pre-training (``online_steps: 0``) as a
trial of its own, into ``OUT/pretrain/<name>``, then every cell with ``pretrained`` set to it, as
``sb3-road train --pretrained`` does.

Ray is imported only inside the functions that run the sweep: ``import sb3_road`` and parsing a grid do not load it.
"""

import copy
import csv
import importlib
import itertools
import json
import math
import os
import re
import shutil
import socket
import sys
import time
import warnings
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import yaml

from sb3_road.config import (
    RUN_DEFAULTS,
    _suggest,
    algorithm_arguments,
    algorithm_class,
    load_dataset,
    make_env_factory,
    mixing_from_spec,
    read_yaml_file,
    resolve_config,
)

#: Keys of a grid file.
GRID_KEYS = ("base", "name", "imports", "params", "axes", "pretraining")
#: Values of a grid's ``pretraining``: each cell pre-trains itself, or cells that differ only online share one.
PRETRAINING = ("own", "shared")
#: Keys that act on the online phase only: cells that differ in nothing else share a pre-training. The PEX keys too:
#: the policy expands when fine-tuning starts, and a model pre-trained with or without it has the same parameters.
ONLINE_ONLY_KEYS = (
    "mixing",
    "mixing_kwargs",
    "online_steps",
    "label",
    "offline_fraction",
    "policy_expansion",
    "pex_inv_temperature",
    "pex_backup",
)
#: Keys that change when and what a run saves, not what it learns (``tests/test_kill_resume.py``): a pre-training
#: takes its first user's.
NOT_LEARNED_KEYS = ("checkpoint_every",)
#: Axes with a meaning of their own; any other axis is a configuration key.
NAMED_AXES = ("task", "algo", "mixing", "seed")
#: Keys of a task entry besides configuration keys.
TASK_KEYS = ("env", "dataset", "name")
#: The columns of ``results.csv`` that follow the axes.
RESULT_COLUMNS = (
    "status",
    "final_normalized_score",
    "auc_normalized_score",
    "best_normalized_score",
    "online_steps",
    "wall_time_s",
    "restarts",
    "run_path",
)


@dataclass
class Cell:
    """
    One point of the grid: one configuration, one trial, one run folder.

    :param name: the trial's name and the run folder's name (unique in the grid)
    :param axes: the value of each axis (the task by its name)
    :param config: the resolved configuration (:func:`sb3_road.config.resolve_config`)
    """

    name: str
    axes: dict[str, Any]
    config: dict[str, Any]


@dataclass
class Grid:
    """
    A grid file, read.

    :param path: the grid file
    :param name: the experiment's name
    :param base: the base configuration file (absolute path)
    :param imports: modules each trial imports before it builds its environment
    :param params: keys set in every cell
    :param tasks: the task entries, each with ``env``, ``name`` and optional ``dataset`` and keys
    :param axes: the other axes, name -> values
    :param mixing_parameters: the axes that are parameters of the mixing strategy (``c``, ``window``, ...) rather
        than configuration keys: each value is appended to the cell's mixing spec (``road:c=0.5``)
    :param pretraining: ``"own"`` (each cell pre-trains offline itself) or ``"shared"`` (cells that differ only in
        :data:`ONLINE_ONLY_KEYS` fine-tune from one pre-training, see :func:`shared_pretrainings`)
    """

    path: str
    name: str
    base: str
    imports: list[str] = field(default_factory=list)
    params: dict[str, Any] = field(default_factory=dict)
    tasks: list[dict[str, Any]] = field(default_factory=list)
    axes: dict[str, list[Any]] = field(default_factory=dict)
    mixing_parameters: list[str] = field(default_factory=list)
    pretraining: str = "own"

    def cells(self) -> list[Cell]:
        """
        :return: every cell, resolved (task-major, then algo, mixing, other axes, seed)
        :raises ValueError: when a cell does not resolve (the message names the cell)
        """
        cells = []
        names = list(self.axes)
        for task in self.tasks:
            for values in itertools.product(*(self.axes[name] for name in names)):
                axes = {"task": task["name"], **dict(zip(names, values))}
                overrides = copy.deepcopy(self.params)
                overrides.update({k: copy.deepcopy(v) for k, v in task.items() if k not in ("env", "name")})
                chosen = dict(zip(names, values))
                overrides.update({k: copy.deepcopy(v) for k, v in chosen.items() if k not in self.mixing_parameters})
                for key in self.mixing_parameters:  # ``c: [0.5, 1]`` with ``mixing: road`` runs ``road:c=0.5``, ...
                    spec = overrides.get("mixing") or _base_value(self.base, task["env"], "mixing")
                    overrides["mixing"] = f"{spec}:{key}={_spec_value(chosen[key])}"
                overrides["task"] = task["name"]
                if "mixing" in overrides:
                    axes["mixing"] = overrides["mixing"]
                named = {k: v for k, v in axes.items() if k not in self.mixing_parameters}
                try:
                    config = resolve_config(self.base, overrides, task["env"])
                    if "checkpoint_every" not in overrides and config["checkpoint_every"] == 0 and config["eval_every"]:
                        # a short run gets no checkpoints by default; a trial checkpoints at each evaluation, so that
                        # a restart loses at most one evaluation interval
                        overrides["checkpoint_every"] = config["eval_every"]
                        config = resolve_config(self.base, overrides, task["env"])
                except ValueError as error:
                    raise ValueError(f"{self.path}: cell {cell_name(named)}: {error}") from error
                named.update({key: config[key] for key in ("algo", "mixing", "seed")})
                others = {k: v for k, v in named.items() if k not in NAMED_AXES and len(self.axes.get(k, ())) > 1}
                if others and not config.get("label"):
                    # `sb3-road plot` groups runs by label, else spec: cells that differ in another axis
                    # (cql_min_q_weight: [1, 5]) must not be drawn as seeds of one method
                    overrides["label"] = " ".join([str(config["mixing"]), *(f"{k}={_short(v)}" for k, v in others.items())])
                    config = resolve_config(self.base, overrides, task["env"])
                cells.append(Cell(name=cell_name(named), axes=axes, config=config))
        return cells


def cell_name(axes: dict[str, Any]) -> str:
    """
    :param axes: the value of each axis
    :return: a file-safe name such as ``door-cloned-calql-road-s0`` (task, algo, mixing, other axes as
        ``key=value``, seed)
    """
    parts = [str(axes["task"])]
    parts += [str(axes[key]) for key in ("algo", "mixing") if key in axes]
    parts += [f"{key}={_short(value)}" for key, value in axes.items() if key not in NAMED_AXES]
    if "seed" in axes:
        parts.append(f"s{axes['seed']}")
    name = "-".join(parts)
    return "".join(char if char.isalnum() or char in "-_.=" else "_" for char in name)


def _spec_value(value: Any) -> str:
    return ",".join(str(v) for v in value) if isinstance(value, (list, tuple)) else str(value)


def _base_value(base: str, env_id: str, key: str) -> Any:
    return resolve_config(base, None, env_id)[key]


def _short(value: Any) -> str:
    return json.dumps(value, sort_keys=True) if isinstance(value, (dict, list)) else str(value)


def task_name(entry: dict[str, Any]) -> str:
    """:return: the task's name: ``name``, else the dataset id without prefix and version, else the env id"""
    if entry.get("name"):
        return str(entry["name"])
    source = entry.get("dataset") or entry["env"]
    name = os.path.basename(str(source)) if str(source).endswith(".npz") else str(source)
    for prefix in ("sb3_road/", "D4RL/"):
        if name.startswith(prefix):
            name = name[len(prefix) :]
    name = name.removesuffix(".npz")
    head, _, version = name.rpartition("-v")
    if head and version.isdigit():
        name = head
    return name.replace("/", "-")


# ---------------------------------------------------------------------------------------------- reading a grid
def load_grid(path: str | os.PathLike) -> Grid:
    """
    Read a grid file and check its form (the cells are resolved by :meth:`Grid.cells`).

    :param path: the grid file (YAML)
    :return: the grid
    :raises ValueError: on a file that does not parse, an unknown key or axis, or an empty grid
    """
    path = os.fspath(path)
    content = read_yaml_file(path, "Grid file")
    if not isinstance(content, dict):
        raise ValueError(f"Grid file {path!r} must be a mapping with 'base' and 'axes' (see docs/cli.md).")
    for key in content:
        if key not in GRID_KEYS:
            raise ValueError(f"{path}: unknown key {key!r}{_suggest(key, GRID_KEYS)}; a grid file has {', '.join(GRID_KEYS)}.")
    if not content.get("base"):
        raise ValueError(f"{path}: no 'base' configuration (a file that `sb3-road train CONFIG.yml` reads).")
    base = os.path.join(os.path.dirname(os.path.abspath(path)), os.fspath(content["base"]))
    if not os.path.isfile(base):
        raise ValueError(f"{path}: the base configuration {content['base']!r} does not exist ({base}).")
    # the name makes folders (the sweep's and Tune's): the file's own name made safe, or a plain name the grid gives
    name = str(content.get("name") or re.sub(r"[^A-Za-z0-9_.-]", "_", os.path.splitext(os.path.basename(path))[0]))
    if not re.fullmatch(r"[A-Za-z0-9_][A-Za-z0-9_.-]*", name):
        raise ValueError(
            f"{path}: 'name' {name!r} must be a plain folder name (letters, digits, '_', '-', '.'; no '/' or '..'), "
            "e.g. name: study-cpu."
        )
    imports = content.get("imports") or []
    if isinstance(imports, str):
        imports = [imports]
    params = content.get("params") or {}
    if not isinstance(params, dict):
        raise ValueError(f"{path}: 'params' must map configuration keys to values, not {params!r}.")
    axes = content.get("axes") or {}
    if not isinstance(axes, dict):
        raise ValueError(f"{path}: 'axes' must map axis names to lists of values, not {axes!r}.")

    pretraining = str(content.get("pretraining") or "own")
    if pretraining not in PRETRAINING:
        raise ValueError(
            f"{path}: pretraining {content.get('pretraining')!r}: use 'own' (each cell pre-trains itself) or 'shared' "
            "(the cells that differ only in their online phase fine-tune from one pre-training)."
        )
    grid = Grid(path=path, name=name, base=base, imports=[str(module) for module in imports], params=dict(params))
    grid.pretraining = pretraining
    for axis, values in axes.items():
        if values is None:
            raise ValueError(f"{path}: axis {axis!r} has no values; give a list, e.g. {axis}: [0, 1, 2].")
        if not isinstance(values, list):
            values = [values]
        if not values:
            raise ValueError(f"{path}: the grid is empty: axis {axis!r} has no values.")
        if axis == "task":
            grid.tasks = [_task_entry(path, value) for value in values]
        else:
            grid.axes[str(axis)] = values
    _check_axes(grid)
    return grid


def _task_entry(path: str, value: Any) -> dict[str, Any]:
    entry = {"env": value} if isinstance(value, str) else value
    if not isinstance(entry, dict) or not entry.get("env"):
        raise ValueError(f"{path}: a task is an env id or a mapping with 'env' (and 'dataset'), not {value!r}.")
    return dict(entry)


def _check_axes(grid: Grid) -> None:
    """Unknown axes and keys fail here with the axis's name; the values fail in :meth:`Grid.cells`."""
    if not grid.tasks:  # no task axis
        try:
            env = resolve_config(grid.base, dict(grid.params)).get("env")
        except ValueError as error:
            raise ValueError(
                f"{grid.path}: no 'task' axis, and the base configuration gives no single env ({error})"
            ) from error
        grid.tasks = [_task_entry(grid.path, env)]
    algos = [str(algo).lower() for algo in grid.axes.get("algo", [])] or [_base_algo(grid)]
    allowed = set(RUN_DEFAULTS) | {"replay_buffer_kwargs"}
    for algo in algos:
        allowed |= algorithm_arguments(algorithm_class(algo))
    from sb3_road.mixing import STRATEGIES, _strategy_parameters, leaves_open

    strategy_parameters = set().union(*(_strategy_parameters(cls) for cls in STRATEGIES.values())) - {"seed"}
    for axis in grid.axes:
        if axis not in allowed and axis in strategy_parameters:
            grid.mixing_parameters.append(axis)
        elif axis not in allowed:
            known = [*NAMED_AXES, *allowed, *strategy_parameters]
            raise ValueError(
                f"{grid.path}: unknown axis {axis!r}{_suggest(axis, known)}; an axis is task, algo, mixing, seed, a "
                "configuration key or a parameter of the mixing strategy (c, window, ...)."
            )
        if axis in ("env", "dataset"):
            raise ValueError(f"{grid.path}: give {axis!r} inside the 'task' axis ({{env: ..., dataset: ...}}).")
    for axis in grid.axes:
        if axis not in allowed or axis in NAMED_AXES:
            continue
        takers = [spec for spec in grid.axes.get("mixing", []) if leaves_open(spec, axis)]
        if takers:  # the configuration key wins: say so where a spec of the grid would take the same name
            warnings.warn(
                f"{grid.path}: axis {axis!r} sets the configuration key {axis!r} of the algorithm, not the mixing "
                f"parameter of {takers[0]!r}; to sweep that, write it into the mixing axis ({takers[0].split(':')[0]}:"
                f"{axis}=VALUE, one spec per value).",
                stacklevel=3,
            )
    for task in grid.tasks:
        for key in task:
            if key not in TASK_KEYS and key not in allowed:
                raise ValueError(
                    f"{grid.path}: task {task.get('name') or task['env']}: unknown key {key!r}"
                    f"{_suggest(key, [*TASK_KEYS, *allowed])}."
                )
    for task in grid.tasks:
        if not task.get("name") and "dataset" not in task:  # named after the dataset the base config gives it
            try:
                dataset = resolve_config(grid.base, dict(grid.params), task["env"]).get("dataset")
            except ValueError as error:
                raise ValueError(f"{grid.path}: task {task['env']}: {error}") from error
            task["name"] = task_name({"env": task["env"], "dataset": dataset if isinstance(dataset, str) else None})
        else:
            task["name"] = task_name(task)
    names = [task["name"] for task in grid.tasks]
    duplicates = sorted({name for name in names if names.count(name) > 1})
    if duplicates:
        raise ValueError(f"{grid.path}: two tasks are named {duplicates[0]!r}; give them distinct 'name's.")


def _is_flat(path: str) -> bool:
    from sb3_road.config import _is_zoo_layout

    with open(path) as file:
        content = yaml.safe_load(file) or {}
    return isinstance(content, dict) and not _is_zoo_layout(content)


def _base_algo(grid: Grid) -> str:
    with open(grid.base) as file:
        content = yaml.safe_load(file) or {}
    entries = [content] if _is_flat(grid.base) else [v for v in content.values() if isinstance(v, dict)]
    algos = {str(entry.get("algo", RUN_DEFAULTS["algo"])).lower() for entry in entries}
    return str(grid.params.get("algo", algos.pop() if len(algos) == 1 else RUN_DEFAULTS["algo"])).lower()


def check_cells(grid: Grid) -> list[Cell]:
    """
    Resolve every cell and check what a run would fail on: mixing specs, environments, datasets (each read once,
    and checked against its environment's spaces as :func:`sb3_road.config.build_model` does).

    :param grid: the grid
    :return: the cells
    :raises ValueError: on the first problem, naming the cell, task or value
    """
    for module in grid.imports:
        try:
            importlib.import_module(module)
        except ImportError as error:
            raise ValueError(f"{grid.path}: cannot import {module!r} (from 'imports'): {error}") from error
    cells = grid.cells()
    if not cells:
        raise ValueError(f"{grid.path}: the grid is empty.")
    names = [cell.name for cell in cells]
    twice = sorted({name for name in names if names.count(name) > 1})
    if twice:
        raise ValueError(f"{grid.path}: two cells are both named {twice[0]!r}; give the tasks or the values distinct names.")
    checked: set[tuple[str, str, str]] = set()
    for cell in cells:
        config = cell.config
        try:
            mixing_from_spec(config["mixing"], seed=config["seed"])
        except ValueError as error:
            hint = ""
            if grid.mixing_parameters:
                names = ", ".join(repr(axis) for axis in grid.mixing_parameters)
                axes = f"axes {names} are" if len(grid.mixing_parameters) > 1 else f"axis {names} is"
                hint = (
                    f" The {axes} appended to every mixing spec of the grid: run the specs that do not take it in a "
                    "grid file of their own, or write the value into the spec (road:c=0.5)."
                )
            raise ValueError(f"{grid.path}: cell {cell.name}: {error}{hint}") from error
        key = (config["env"], json.dumps(config["env_kwargs"], sort_keys=True), str(config["dataset"]))
        if key in checked:
            continue
        checked.add(key)
        try:
            env = make_env_factory(config["env"], config["env_kwargs"])()
            try:
                dataset = load_dataset(config["dataset"])
                dataset.check_spaces(env.observation_space, env.action_space)
            finally:
                env.close()
        except ValueError as error:
            raise ValueError(
                f"{grid.path}: task {cell.axes['task']} ({config['env']}, dataset {config['dataset']}): {error}"
            ) from error
    return cells


def shared_pretrainings(grid: Grid, cells: list[Cell]) -> tuple[list[Cell], dict[str, str]]:
    """
    The pre-trainings of a grid with ``pretraining: shared``: a cell's pre-training is its configuration with
    ``online_steps: 0``, ``mixing: fixed:0.5`` and the other keys of :data:`ONLINE_ONLY_KEYS` at their defaults, and
    cells whose pre-trainings are equal (but for :data:`NOT_LEARNED_KEYS`) share one. It is named after the cell
    without its online axes (``pretrain-door-cloned-calql-s0``).

    :param grid: the grid
    :param cells: its cells (:meth:`Grid.cells`)
    :return: the pre-training cells (in the order of their first user), and for each cell's name the name of the
        pre-training it fine-tunes from
    :raises ValueError: for a cell without offline steps, or one that names its own ``pretrained``
    """
    pretrainings: dict[str, Cell] = {}
    of: dict[str, str] = {}
    online_axes = {*grid.mixing_parameters, *ONLINE_ONLY_KEYS}
    for cell in cells:
        config = cell.config
        if config.get("pretrained"):
            raise ValueError(
                f"{grid.path}: cell {cell.name} sets pretrained={config['pretrained']!r}, but with pretraining: shared "
                "the sweep makes the pre-trainings itself; remove pretrained, or use pretraining: own."
            )
        if int(config.get("offline_steps") or 0) <= 0:
            raise ValueError(
                f"{grid.path}: cell {cell.name} has offline_steps={config.get('offline_steps')!r}: pretraining: shared "
                "needs offline pre-training (offline_steps > 0, algo cql or calql); set it, or use pretraining: own."
            )
        pretraining = copy.deepcopy(config)
        for key in ONLINE_ONLY_KEYS:  # run keys at their defaults, algorithm arguments left to the algorithm's
            if key in RUN_DEFAULTS:
                pretraining[key] = copy.deepcopy(RUN_DEFAULTS[key])
            else:
                pretraining.pop(key, None)
        pretraining.update(online_steps=0, mixing="fixed:0.5")
        named = {key: value for key, value in cell.axes.items() if key not in online_axes}
        named.update({key: config[key] for key in ("algo", "seed")})
        name = "pretrain-" + cell_name(named)
        if name in pretrainings and _learned(pretrainings[name].config) != _learned(pretraining):  # a safeguard
            differ = sorted(k for k in _learned(pretraining) if pretrainings[name].config.get(k) != pretraining[k])
            first = next(other for other, shared in of.items() if shared == name)
            raise ValueError(
                f"{grid.path}: cells {first} and {cell.name} would share the pre-training {name}, but their "
                f"configurations differ in {', '.join(differ)}, which pre-training uses; use pretraining: own."
            )
        pretrainings.setdefault(name, Cell(name=name, axes=named, config=pretraining))
        of[cell.name] = name
    return list(pretrainings.values()), of


def _learned(config: dict[str, Any]) -> dict[str, Any]:
    return {key: value for key, value in config.items() if key not in NOT_LEARNED_KEYS}


# ---------------------------------------------------------------------------------------------- one trial
def run_trial(trial_config: dict[str, Any]) -> None:
    """
    The Tune trainable: one cell's run, exactly as ``sb3-road train`` runs it (:func:`sb3_road.training.train_run`),
    in the run folder ``spec["run_dir"]``.

    Each evaluation reports ``eval/normalized_score`` and ``road/mixing_ratio`` to Tune. Each run checkpoint
    (``checkpoints/ckpt-*`` of the run folder, ``sb3_road.common.checkpoints``) is also handed to Tune's checkpoint
    API. A trial that Tune restarts goes on from the run folder's own last checkpoint (``train_run(resume=...)``), or,
    when that folder is gone (another node without a shared file system), from Tune's copy of it. A trial whose run
    folder is finished reports it and trains nothing.

    :param trial_config: Tune's trial configuration, ``{"cell": {"name", "config", "run_dir", "imports",
        "num_threads"}}`` as :func:`run_sweep` makes it
    """
    import tempfile

    import torch as th
    from ray import tune

    from sb3_road.common.checkpoints import latest_checkpoint
    from sb3_road.training import CHECKPOINTS, RUNNING, is_run_dir, is_unfinished_run, train_run

    spec = trial_config["cell"]
    th.set_num_threads(int(spec["num_threads"]))
    for module in spec["imports"]:
        importlib.import_module(module)
    run_dir = spec["run_dir"]
    if is_run_dir(run_dir):  # finished before its worker died, or before the sweep was interrupted
        tune.report({**final_metrics(run_dir), "done": True})
        return
    if spec.get("shared_pretraining") and not is_run_dir(spec["config"]["pretrained"]):
        raise RuntimeError(
            f"the pre-training this cell fine-tunes from, {spec['config']['pretrained']}, did not finish (see its trial "
            "in the sweep's pre-training experiment); `sb3-road sweep ... --resume` runs it again, then this cell."
        )

    os.makedirs(os.path.dirname(run_dir), exist_ok=True)  # runs/, or pretrain/ for a shared pre-training
    starts_file = os.path.join(os.path.dirname(run_dir), f".{os.path.basename(run_dir)}.trial.json")
    starts = 1
    if os.path.isfile(starts_file):
        with open(starts_file) as file:
            starts = int(json.load(file)["starts"]) + 1
    checkpoint = tune.get_checkpoint()
    local = latest_checkpoint(os.path.join(run_dir, CHECKPOINTS)) if is_unfinished_run(run_dir) else None
    if checkpoint is not None and local is None:  # the run folder is not here: rebuild it from Tune's copy
        with checkpoint.as_directory() as folder:
            with open(os.path.join(folder, "trial.json")) as file:
                saved = json.load(file)
            starts = max(starts, int(saved["starts"]) + 1)
            shutil.rmtree(run_dir, ignore_errors=True)
            os.makedirs(os.path.join(run_dir, CHECKPOINTS))
            shutil.copyfile(os.path.join(folder, "config.yml"), os.path.join(run_dir, "config.yml"))
            shutil.copytree(os.path.join(folder, saved["checkpoint"]), os.path.join(run_dir, CHECKPOINTS, saved["checkpoint"]))
            with open(os.path.join(run_dir, RUNNING), "w") as file:
                file.write("restored from the sweep's Tune checkpoint\n")
    with open(starts_file, "w") as file:
        json.dump({"starts": starts}, file)

    def on_evaluation(step: int, score: float, mixing_ratio: float | None) -> None:
        ratio = math.nan if mixing_ratio is None else mixing_ratio
        tune.report({"step": step, "eval/normalized_score": score, "road/mixing_ratio": ratio, "trial_starts": starts})

    def on_checkpoint(path: str, result: Any) -> None:
        with tempfile.TemporaryDirectory() as folder:
            name = os.path.basename(path)
            shutil.copytree(path, os.path.join(folder, name))
            shutil.copyfile(os.path.join(run_dir, "config.yml"), os.path.join(folder, "config.yml"))
            step = result.evaluations[-1][0] if result.evaluations else 0
            with open(os.path.join(folder, "trial.json"), "w") as file:
                json.dump({"starts": starts, "checkpoint": name, "step": step}, file)
            tune.report({"checkpoint": name, "trial_starts": starts}, checkpoint=tune.Checkpoint.from_directory(folder))

    hooks = {"progress_bar": False, "on_checkpoint": on_checkpoint, "on_evaluation": on_evaluation}
    if is_unfinished_run(run_dir):
        train_run(resume=run_dir, **hooks)
    else:
        train_run(spec["config"], out=run_dir, **hooks)
    os.replace(starts_file, os.path.join(run_dir, "trial.json"))
    tune.report({**final_metrics(run_dir), "trial_starts": starts, "done": True})


def is_finished(run_dir: str) -> bool:
    """:return: whether ``run_dir`` holds a finished run (:func:`sb3_road.training.is_run_dir`)"""
    from sb3_road.training import is_run_dir

    return is_run_dir(run_dir)


def final_metrics(run_dir: str) -> dict[str, Any]:
    """
    :param run_dir: a finished run folder
    :return: its final, area-under-curve and best normalized scores, online steps and wall time
    """
    from sb3_road.plots import load_run

    with open(os.path.join(run_dir, "summary.yml")) as file:
        summary = yaml.safe_load(file) or {}
    steps, scores = load_run(run_dir).scores()
    return {
        "final_normalized_score": float(scores[-1]) if len(scores) else math.nan,
        "auc_normalized_score": area_under_curve(steps, scores),
        "best_normalized_score": float(np.max(scores)) if len(scores) else math.nan,
        "online_steps": int(summary.get("online_steps", 0)),
        "wall_time_s": float(summary.get("wall_time_s", math.nan)),
    }


def area_under_curve(steps: np.ndarray, scores: np.ndarray) -> float:
    """
    :param steps: evaluation steps (increasing)
    :param scores: normalized scores at those steps
    :return: the area under the score curve divided by its span of steps (the mean score over training,
        trapezoid rule); the score itself for a single evaluation, NaN for none
    """
    if len(scores) == 0:
        return math.nan
    if len(scores) == 1 or steps[-1] == steps[0]:
        return float(scores[-1])
    trapezoid = getattr(np, "trapezoid", None) or np.trapz
    return float(trapezoid(scores, steps) / (steps[-1] - steps[0]))


# ---------------------------------------------------------------------------------------------- the sweep
@dataclass
class SweepResult:
    """
    :param out: the sweep's folder
    :param rows: one row of ``results.csv`` per cell
    :param tables: the written results tables (``results.csv``, and ``results.parquet`` with pyarrow)
    :param figures: the figures written (``figures/curves.png``, ``figures/aggregate.png``)
    """

    out: str
    rows: list[dict[str, Any]]
    tables: list[str] = field(default_factory=list)
    figures: list[str] = field(default_factory=list)

    @property
    def unfinished(self) -> list[str]:
        return [row["name"] for row in self.rows if row["status"] != "finished"]


def run_sweep(
    grid_path: str,
    out: str | None = None,
    address: str | None = None,
    num_cpus: int | None = None,
    cpus_per_trial: float = 1.0,
    gpus_per_trial: float = 0.0,
    resume: bool = False,
    num_threads: int = 1,
    max_failures: int = 3,
    figures: bool = True,
    stream: Any = None,
) -> SweepResult:
    """
    Run every cell of a grid file as a Ray Tune trial, then write ``results.csv`` and the figures.

    :param grid_path: the grid file
    :param out: the sweep's folder (default ``runs/sweeps/<name>``): ``runs/<cell>/`` (the run folders),
        ``tune/<name>/`` (Tune's experiment and checkpoints), ``results.csv``, ``figures/``, ``sweep.yml``; with
        ``pretraining: shared`` also ``pretrain/<pre-training>/`` and ``tune/<name>-pretraining/``
    :param address: a Ray cluster (``auto``, ``HOST:PORT``, ``ray://HOST:PORT``); None starts Ray in this process
        (when Ray is not already initialized)
    :param num_cpus: CPUs of the embedded Ray (default: all of this machine's)
    :param cpus_per_trial: CPUs reserved by each trial
    :param gpus_per_trial: GPUs reserved by each trial
    :param resume: continue the sweep in ``out`` (Tune's restore): only the trials that did not finish run
    :param num_threads: PyTorch threads of each trial
    :param max_failures: restarts of a trial (from its last checkpoint) before it counts as failed
    :param figures: draw ``curves`` and ``aggregate`` with ``sb3-road plot`` at the end (needs the ``plots`` extra)
    :param stream: where the progress lines go (default stdout)
    :return: the :class:`SweepResult`
    """
    stream = stream or sys.stdout
    grid = load_grid(grid_path)
    cells = check_cells(grid)
    pretrainings, pretraining_of = shared_pretrainings(grid, cells) if grid.pretraining == "shared" else ([], {})
    for bad, message in (
        (not cpus_per_trial > 0, f"--cpus-per-trial must be > 0, got {cpus_per_trial!r}"),
        (not gpus_per_trial >= 0, f"--gpus-per-trial must be >= 0, got {gpus_per_trial!r}"),
        (not num_threads >= 1, f"--num-threads must be at least 1, got {num_threads!r}"),
        (not max_failures >= 0, f"--max-failures must be >= 0, got {max_failures!r}"),
    ):
        if bad:
            raise ValueError(message + ".")
    out = os.path.abspath(out or os.path.join("runs", "sweeps", grid.name))
    storage = os.path.join(out, "tune")
    phases = [(f"{grid.name}-pretraining", "pretrain", pretrainings)] if pretrainings else []
    phases.append((grid.name, "runs", cells))
    _check_out(out, [os.path.join(storage, name) for name, _, _ in phases], cells, pretrainings, resume)

    # Tune's own progress tables and its warning about frequent experiment snapshots (one per checkpoint, which
    # is what makes --resume exact) are turned off: the sweep prints one line per trial instead.
    os.environ.setdefault("RAY_AIR_NEW_OUTPUT", "0")
    os.environ.setdefault("TUNE_WARN_EXCESSIVE_EXPERIMENT_CHECKPOINT_SYNC_THRESHOLD_S", "0")
    import ray
    from ray import tune

    started = _connect(address, num_cpus)
    try:
        _check_resources(cpus_per_trial, gpus_per_trial)
        if not resume:
            os.makedirs(os.path.join(out, "runs"), exist_ok=True)
            _write_sweep_file(out, grid, cells, pretrainings, address, cpus_per_trial, gpus_per_trial, num_threads)
        trainable = tune.with_resources(run_trial, {"cpu": cpus_per_trial, "gpu": gpus_per_trial})
        for experiment_name, folder, phase_cells in phases:
            specs = []
            for cell in phase_cells:
                config = cell.config
                if cell.name in pretraining_of:  # fine-tunes from its shared pre-training
                    config = {**config, "pretrained": os.path.join(out, "pretrain", pretraining_of[cell.name])}
                run_dir = os.path.join(out, folder, cell.name)
                specs.append(
                    {
                        "name": cell.name,
                        "config": config,
                        "run_dir": run_dir,
                        "imports": grid.imports,
                        "num_threads": num_threads,
                        "shared_pretraining": cell.name in pretraining_of,
                    }
                )
            what = "pre-training trials" if folder == "pretrain" else "trials"
            results = _fit(trainable, specs, storage, experiment_name, what, resume, max_failures, out, stream)
            if folder == "pretrain":
                failed = {result.config["cell"]["name"] for result in results if result.error is not None}
                stopped = [spec["name"] for spec in specs if not is_finished(spec["run_dir"]) and spec["name"] not in failed]
                if stopped:  # interrupted (Ctrl-C): the fine-tunings wait for --resume
                    print(f"stopped before the pre-trainings {', '.join(stopped)} finished: no trial fine-tunes; run "
                          "the same command with --resume", file=stream, flush=True)  # fmt: skip
                    break
                if failed:  # the other cells fine-tune; these fail at once, and --resume runs them again
                    print(f"{len(failed)} pre-training(s) failed ({', '.join(sorted(failed))}): the cells that fine-tune "
                          "from them fail too; --resume retries both", file=stream, flush=True)  # fmt: skip
    finally:
        if started:
            ray.shutdown()
    result = SweepResult(out=out, rows=results_rows(grid, cells, out, pretraining_of))
    result.tables = write_results(result.rows, out)
    if figures and not result.unfinished:
        result.figures = draw_figures(out, stream)
    return result


def _fit(
    trainable: Any,
    specs: list[dict[str, Any]],
    storage: str,
    name: str,
    what: str,
    resume: bool,
    max_failures: int,
    out: str,
    stream: Any,
) -> Any:
    """
    Run ``specs`` as the Tune experiment ``storage/name``, or go on with it (``resume`` and it is there).

    Tune does not run a trial again that it saw terminate. So when a resumed experiment leaves trials that Tune
    counts as done but whose run folders are not complete (deleted by hand since), the experiment starts afresh:
    there every trial whose run folder is complete reports it and trains nothing, the others run.

    :return: Tune's ``ResultGrid``
    """
    from ray import tune

    experiment = os.path.join(storage, name)
    finished = sum(is_finished(spec["run_dir"]) for spec in specs)
    if resume and tune.Tuner.can_restore(experiment):  # the pending, running and errored trials run, the terminated not
        print(f"resuming {experiment}: {finished} of {len(specs)} {what} finished", file=stream, flush=True)
        tuner = tune.Tuner.restore(experiment, trainable, resume_unfinished=True, resume_errored=True)
        results = tuner.fit()
        done = {
            result.config["cell"]["name"] for result in results if result.error is None and (result.metrics or {}).get("done")
        }
        gone = [spec["name"] for spec in specs if spec["name"] in done and not is_finished(spec["run_dir"])]
        if not gone:
            return results
        print(f"{len(gone)} {what} had finished, but their run folders are no longer complete ({', '.join(gone)}): "
              f"they run again from the start, in a new {experiment}", file=stream, flush=True)  # fmt: skip
        shutil.rmtree(experiment)
        return _fit(trainable, specs, storage, name, what, False, max_failures, out, stream)
    print(f"{len(specs)} {what} -> {out}", file=stream, flush=True)
    tuner = tune.Tuner(
        trainable,
        param_space={"cell": tune.grid_search(specs)},
        tune_config=tune.TuneConfig(trial_name_creator=_trial_name, trial_dirname_creator=_trial_name, reuse_actors=True),
        run_config=tune.RunConfig(
            name=name,
            storage_path=storage,
            failure_config=tune.FailureConfig(max_failures=max_failures),
            checkpoint_config=tune.CheckpointConfig(num_to_keep=1),
            callbacks=[_progress_callback(len(specs))],
            verbose=0,
        ),
    )
    return tuner.fit()


def _trial_name(trial: Any) -> str:
    return str(trial.config["cell"]["name"])


def _check_out(out: str, experiments: list[str], cells: list[Cell], pretrainings: list[Cell], resume: bool) -> None:
    if not resume:
        if os.path.isfile(out) or (os.path.isdir(out) and os.listdir(out)):
            hint = " (it holds a sweep: continue it with --resume)" if os.path.isfile(os.path.join(out, "sweep.yml")) else ""
            raise ValueError(f"--out {out} already exists and is not empty{hint}; choose another folder.")
        return
    from ray import tune

    sweep_file = os.path.join(out, "sweep.yml")
    saved = {}
    if os.path.isfile(sweep_file):
        with open(sweep_file) as file:
            saved = yaml.safe_load(file) or {}
        mode = saved.get("pretraining", "own")  # a sweep from before the key: own
        wanted = "shared" if pretrainings else "own"
        if mode != wanted:
            raise ValueError(
                f"--resume: the sweep in {out} ran with pretraining: {mode}, this grid has pretraining: {wanted}; resume "
                f"with the grid as it was (pretraining: {mode}), or start a new sweep in another --out."
            )
    # the first experiment is there as soon as the sweep started (with shared pre-training, the pre-trainings')
    if not os.path.isfile(sweep_file) or not tune.Tuner.can_restore(experiments[0]):
        raise ValueError(
            f"--resume: {out} holds no sweep of this grid (no sweep.yml and {experiments[0]}); run it without --resume."
        )
    names = [cell["name"] for cell in saved.get("cells", [])]
    saved_pretrainings = [cell["name"] for cell in saved.get("pretraining_cells", [])]
    if names != [cell.name for cell in cells] or saved_pretrainings != [cell.name for cell in pretrainings]:
        raise ValueError(f"--resume: the grid's cells differ from those of the sweep in {out}; resume it with its own grid.")


def _connect(address: str | None, num_cpus: int | None) -> bool:
    """Connect to Ray (or start it here); :return: whether this call started it"""
    import logging

    import ray

    if ray.is_initialized():
        if address is not None or num_cpus is not None:
            raise ValueError("Ray is already initialized in this process: give neither --address nor --num-cpus.")
        return False
    if address is None:
        ray.init(num_cpus=num_cpus, include_dashboard=False, logging_level=logging.WARNING, log_to_driver=False)
        return True
    if address != "auto":
        _check_reachable(address)
    try:
        ray.init(address=address, logging_level=logging.WARNING, log_to_driver=False)
    except (ConnectionError, RuntimeError, ValueError) as error:
        raise ValueError(
            f"Cannot connect to the Ray cluster at --address {address}: {' '.join(str(error).split())} "
            "(start one with `ray start --head`, or leave --address out to run Ray here)."
        ) from error
    return True


def _check_reachable(address: str, timeout: float = 5.0) -> None:
    """Fail fast on an address nothing listens at: ``ray.init`` would retry it for minutes."""
    host_port = address.removeprefix("ray://")
    host, _, port = host_port.rpartition(":")
    if not host or not port.isdigit():
        raise ValueError(f"--address {address}: expected auto, HOST:PORT or ray://HOST:PORT.")
    try:
        with socket.create_connection((host, int(port)), timeout=timeout):
            pass
    except OSError as error:
        raise ValueError(
            f"Cannot reach the Ray cluster at --address {address} ({error}); start one with `ray start --head` "
            "and pass the address it prints, or leave --address out to run Ray here."
        ) from error


def _check_resources(cpus_per_trial: float, gpus_per_trial: float) -> None:
    import ray

    resources = ray.cluster_resources()
    if gpus_per_trial > 0 and resources.get("GPU", 0) < gpus_per_trial:
        raise ValueError(
            f"--gpus-per-trial {gpus_per_trial:g}, but the Ray cluster has {resources.get('GPU', 0):g} GPUs; "
            "use --gpus-per-trial 0 or a cluster with GPUs."
        )
    if resources.get("CPU", 0) < cpus_per_trial:
        raise ValueError(
            f"--cpus-per-trial {cpus_per_trial:g}, but the Ray cluster has {resources.get('CPU', 0):g} CPUs; "
            "no trial could start."
        )


def _write_sweep_file(
    out: str,
    grid: Grid,
    cells: list[Cell],
    pretrainings: list[Cell],
    address: str | None,
    cpus: float,
    gpus: float,
    num_threads: int,
) -> None:
    os.makedirs(out, exist_ok=True)
    shutil.copyfile(grid.path, os.path.join(out, "grid.yml"))
    content = {
        "grid": os.path.abspath(grid.path),
        "name": grid.name,
        "started": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "address": address,
        "cpus_per_trial": cpus,
        "gpus_per_trial": gpus,
        "num_threads": num_threads,
        "pretraining": grid.pretraining,
        "cells": [{"name": cell.name, "axes": cell.axes} for cell in cells],
    }
    if pretrainings:
        content["pretraining_cells"] = [{"name": cell.name, "axes": cell.axes} for cell in pretrainings]
    with open(os.path.join(out, "sweep.yml"), "w") as file:
        yaml.safe_dump(content, file, sort_keys=False)


def _progress_callback(total: int) -> Any:
    """A Tune callback that prints one line per finished, failed or restarted trial, with the overall count."""
    from ray import tune

    class SweepProgress(tune.Callback):
        def __init__(self, total: int) -> None:
            self.total = total

        @staticmethod
        def _done(trials: list[Any], trial: Any) -> int:
            return sum(1 for other in trials if other is not trial and other.status in ("TERMINATED", "ERROR")) + 1

        def on_trial_complete(self, iteration: int, trials: list[Any], trial: Any, **info: Any) -> None:
            last = trial.last_result or {}
            print(
                f"[{self._done(trials, trial)}/{self.total}] {_trial_name(trial)}: final "
                f"{last.get('final_normalized_score', math.nan):.3f}, auc {last.get('auc_normalized_score', math.nan):.3f}, "
                f"{last.get('wall_time_s', math.nan):.0f} s",
                flush=True,
            )

        def on_trial_error(self, iteration: int, trials: list[Any], trial: Any, **info: Any) -> None:
            print(
                f"[{self._done(trials, trial)}/{self.total}] {_trial_name(trial)}: FAILED, see {trial.error_file}", flush=True
            )

        def on_trial_recover(self, iteration: int, trials: list[Any], trial: Any, **info: Any) -> None:
            print(f"{_trial_name(trial)}: its worker failed; restarting it from its last checkpoint", flush=True)

    return SweepProgress(total)


# ---------------------------------------------------------------------------------------------- results
def results_rows(
    grid: Grid, cells: list[Cell], out: str, pretraining_of: dict[str, str] | None = None
) -> list[dict[str, Any]]:
    """
    :param pretraining_of: with shared pre-training, the name of each cell's pre-training (under ``OUT/pretrain/``)
    :return: one row per cell: name, the axes (task with its env and dataset), status, the final, area-under-curve
        and best normalized scores, online steps, wall time, restarts and the run folder; with shared pre-training
        also the pre-training's folder and its score (``pretrained_normalized_score``, the score the fine-tuning
        starts from)
    """
    rows = []
    pretrained_scores: dict[str, float | None] = {}  # each shared pre-training's score, read once
    for name in dict.fromkeys((pretraining_of or {}).values()):
        pretrain_dir = os.path.join(out, "pretrain", name)
        pretrained_scores[name] = final_metrics(pretrain_dir)["final_normalized_score"] if is_finished(pretrain_dir) else None
    for cell in cells:
        run_dir = os.path.join(out, "runs", cell.name)
        row: dict[str, Any] = {"name": cell.name, "task": cell.axes["task"], "env": cell.config["env"]}
        row["dataset"] = str(cell.config["dataset"])
        for key in ("algo", "mixing", "seed"):
            row[key] = cell.config[key]
        for key in grid.axes:
            if key not in NAMED_AXES:
                row[key] = _short(cell.axes[key])
        row.update(dict.fromkeys(RESULT_COLUMNS))
        if pretraining_of:
            row["pretraining"] = os.path.join(out, "pretrain", pretraining_of[cell.name])
            row["pretrained_normalized_score"] = pretrained_scores[pretraining_of[cell.name]]
        if is_finished(run_dir):
            row.update(final_metrics(run_dir))
            row["status"] = "finished"
            row["run_path"] = run_dir
            trial_file = os.path.join(run_dir, "trial.json")
            if os.path.isfile(trial_file):
                with open(trial_file) as file:
                    row["restarts"] = int(json.load(file)["starts"]) - 1
        else:
            row["status"] = "not finished"
        rows.append(row)
    return rows


def write_results(rows: list[dict[str, Any]], out: str) -> list[str]:
    """
    Write ``results.csv``, and ``results.parquet`` when pyarrow is installed.

    :return: the files written
    """
    path = os.path.join(out, "results.csv")
    names = list(rows[0]) if rows else ["name", *RESULT_COLUMNS]
    with open(path, "w", newline="") as file:
        writer = csv.DictWriter(file, fieldnames=names)
        writer.writeheader()
        writer.writerows([{key: "" if value is None else value for key, value in row.items()} for row in rows])
    written = [path]
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        return written
    pq.write_table(pa.Table.from_pylist(rows), os.path.join(out, "results.parquet"))
    written.append(os.path.join(out, "results.parquet"))
    return written


def draw_figures(out: str, stream: Any) -> list[str]:
    """
    Draw ``figures/curves.png`` and ``figures/aggregate.png`` from the run folders with ``sb3-road plot``'s code.

    :return: the figures written (a figure that cannot be drawn is reported on ``stream`` and skipped)
    """
    try:
        from sb3_road.plots import plot
    except ImportError as error:  # pragma: no cover - plots imports matplotlib lazily
        print(f"no figures: {error}", file=stream)
        return []
    written = []
    for kind in ("curves", "aggregate"):
        figure = os.path.join(out, "figures", f"{kind}.png")
        try:
            with warnings.catch_warnings(record=True) as caught:  # unfinished trials, left out of the figures
                warnings.simplefilter("always")
                plot([os.path.join(out, "runs")], figure, kind=kind)
            for warning in caught:
                print(f"{kind} figure: {warning.message}", file=stream)
            written.append(figure)
        except (ImportError, ValueError) as error:
            print(f"no {kind} figure: {' '.join(str(error).split())}", file=stream)
    return written


def format_summary(result: SweepResult) -> str:
    """:return: the lines ``sb3-road sweep`` prints at the end"""
    finished = len(result.rows) - len(result.unfinished)
    lines = [f"sweep folder   {result.out}", f"trials         {finished} of {len(result.rows)} finished"]
    if result.unfinished:
        lines.append(f"not finished   {', '.join(result.unfinished)} (run the same command with --resume)")
    lines.append(f"results        {' '.join(result.tables)}")
    if result.figures:
        lines.append(f"figures        {' '.join(result.figures)}")
    lines.append(f"run folders    {os.path.join(result.out, 'runs')}/<trial>/")
    return "\n".join(lines)
