"""
Run the study's grid (``benchmarks/study/protocol.yml``) as plain ``sb3-road train`` processes.

Each (task, backbone, seed) is pre-trained once (``--online-steps 0``); every method then fine-tunes from that saved
model (``--pretrained``). Runs that already finished are skipped, and a run that a kill left unfinished goes on
with ``sb3-road train --resume``, so the same command continues an interrupted grid; each run checkpoints at each
evaluation (``--checkpoint-every``), so a kill loses at most one evaluation interval. Fine-tuning runs are ordered
seed by seed (all methods of seed 0 first), so that a partial grid is balanced; ``--order block`` runs each block of
the protocol over all seeds before the next (the main block's five seeds before the appendix rows).

    python benchmarks/study/run_study.py --out runs/study --workers 2                 # the whole CPU grid
    python benchmarks/study/run_study.py --out runs/study --phase pretrain            # scores after pre-training only
    python benchmarks/study/run_study.py --out runs/study --tasks door-cloned --methods road fixed:0.3 --seeds 0 1
    python benchmarks/study/run_study.py --out runs/study --tasks door-cloned --order block   # main block first
    python benchmarks/study/run_study.py --out runs/study --dry-run                   # what it would run
    python benchmarks/study/run_study.py --out runs/study --library ../study-code      # runs on a frozen library

Each process runs with one torch thread (the fastest on shared cores, measured in issue 6); ``--workers`` processes
run at once. Logs go to ``OUT/logs/``; failures are listed in ``OUT/failed.txt`` and do not stop the grid.

On a wiped machine (``tar xJf results/raw.tar.xz -C runs`` brings back the records, not the models) a run on record
counts as finished; a pre-training on record whose seed still has runs to do is made again in ``OUT/restore/``, and
its model is taken only where ``same_run.py`` finds the record's run in every logged value (else it fails, and its
runs are skipped). ``--library DIR`` runs the training processes on the library of a checkout (their
``PYTHONPATH``; a worktree of main at the version a block began with), while this script runs on the installed one.
"""

import argparse
import os
import shlex
import subprocess
import sys
import time
from dataclasses import dataclass, field

import yaml

from sb3_road.training import is_unfinished_run, running_pid

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(HERE))
if HERE not in sys.path:
    sys.path.insert(0, HERE)  # same_run.py, beside this script
from same_run import copy_model, differences  # noqa: E402


@dataclass
class Job:
    """One ``sb3-road train`` run of the grid."""

    name: str
    out: str
    args: list[str]
    depends_on: "Job | None" = None
    state: str = "waiting"  # waiting, running, done, failed, skipped
    restore: "str | None" = None  # a pre-training on record whose model is gone: the folder where it is made again
    dependents: list["Job"] = field(default_factory=list)

    @property
    def checkpoint_every(self) -> int:
        """:return: the ``--checkpoint-every`` of its arguments (0: none given), which a resumed run is given again"""
        if "--checkpoint-every" not in self.args:
            return 0
        return int(self.args[self.args.index("--checkpoint-every") + 1])


def safe(text: str) -> str:
    """:return: ``text`` as a folder name (the CLI's rule: ``/`` and ``:`` become ``_``)"""
    return "".join(char if char.isalnum() or char in "-_.=" else "_" for char in text)


RECORD_FILES = ("config.yml", "progress.csv", "summary.yml")  # what results/raw.tar.xz keeps of a finished run


def has_files(path: str, names: tuple[str, ...]) -> bool:
    """:return: whether every one of ``names`` is a file in ``path``"""
    return all(os.path.isfile(os.path.join(path, name)) for name in names)


def finished(path: str) -> bool:
    """:return: whether ``path`` holds a finished run (its record's files and the model)"""
    return has_files(path, (*RECORD_FILES, "model.zip"))


def recorded(path: str) -> bool:
    """
    :return: whether ``path`` holds the record of a finished run whose model is gone, as ``results/raw.tar.xz``
        brings it back on a wiped machine (``config.yml``, ``progress.csv``, a ``summary.yml`` that says finished,
        no ``model.zip``, no ``RUNNING`` marker)
    """
    if not has_files(path, RECORD_FILES):
        return False
    if os.path.exists(os.path.join(path, "model.zip")) or is_unfinished_run(path):
        return False
    with open(os.path.join(path, "summary.yml")) as file:
        summary = yaml.safe_load(file)
    return isinstance(summary, dict) and summary.get("status") == "finished"


def plan(jobs: list[Job], out: str) -> None:
    """
    Mark what a grid brought back from the records needs (a wiped machine): a fine-tuning run on record is done; a
    pre-training on record is done too unless a fine-tuning run still needs its model, which it then makes again in
    ``OUT/restore/`` (``Job.restore``) and takes only where the run is the record's in every logged value
    (``same_run.py``: the same seed, library, data and kind of CPU give the same run).
    """
    for job in jobs:
        if finished(job.out) or (job.depends_on is not None and recorded(job.out)):
            job.state = "done"
    for job in jobs:
        if job.depends_on is None and job.state == "waiting" and recorded(job.out):
            if all(dependent.state == "done" for dependent in job.dependents):
                job.state = "done"
            else:
                job.restore = os.path.join(out, "restore", os.path.relpath(job.out, out))


def take_restored(job: Job) -> list[str]:
    """
    :param job: a pre-training made again in ``job.restore``
    :return: what differs from its record (nothing: its model is copied into the record's folder)
    """
    try:
        found = differences(job.restore, job.out)
    except Exception as error:  # an unreadable progress.csv: not shown to be the record's run
        found = [f"could not compare the two runs ({type(error).__name__}: {error})"]
    if not found:
        copy_model(job.restore, job.out)
    return found


def load_protocol(path: str, preset: str) -> tuple[dict, dict]:
    with open(path) as file:
        protocol = yaml.safe_load(file)
    if preset not in protocol["presets"]:
        raise SystemExit(f"Unknown preset {preset!r}: use one of {', '.join(protocol['presets'])}.")
    unknown = sorted(set(protocol["presets"][preset].get("task_params") or {}) - set(protocol["tasks"]))
    if unknown:
        raise SystemExit(f"Preset {preset!r}: task_params names tasks that {path} does not have: {', '.join(unknown)}.")
    return protocol, protocol["presets"][preset]


def method_entry(method: "str | dict") -> tuple[str, str, dict]:
    """
    :param method: a mixing spec, or ``{mixing: SPEC, params: {key: value}, label: NAME}`` for a method that also
        sets algorithm options (PEX: ``params: {policy_expansion: true}``)
    :return: ``(label, mixing spec, params)``
    """
    if isinstance(method, str):
        return method, method, {}
    return str(method.get("label") or method["mixing"]), str(method["mixing"]), dict(method.get("params") or {})


def cells(protocol: dict, tasks, backbones, methods, seeds, order: str = "seed") -> list[tuple[str, str, "str | dict", int]]:
    """
    :param order: ``"seed"``: all selected cells of the first seed first, across the blocks (a grid cut short has
        every selected method on its first seeds); ``"block"``: each block of the protocol over all seeds before the
        next block, seed by seed within it (the main block's seeds before the appendix rows)
    :return: the ``(task, backbone, method, seed)`` cells of the grid that pass the filters, without repeats, in
        ``order`` (the protocol's order within a seed)
    """
    if order not in ("seed", "block"):
        raise SystemExit(f"Unknown order {order!r}: use seed or block.")
    out: list[tuple[tuple[str, str, str | dict, int], int]] = []  # (cell, index of the first block that has it)
    for index, block in enumerate(protocol["grid"]):
        block_methods = protocol["methods"][block["methods"]]
        for seed in seeds:
            for task in block["tasks"]:
                for backbone in block["backbones"]:
                    for method in block_methods:
                        if (tasks and task not in tasks) or (backbones and backbone not in backbones):
                            continue
                        if methods and method_entry(method)[0] not in methods:
                            continue
                        cell = (task, backbone, method, seed)
                        if all(cell != seen for seen, _ in out):  # a PEX method is a dict: no set of cells
                            out.append((cell, index))
    # a stable sort keeps the blocks' order within a seed
    key = (lambda pair: pair[0][3]) if order == "seed" else (lambda pair: (pair[1], pair[0][3]))
    return [cell for cell, _ in sorted(out, key=key)]


def base_args(protocol: dict, preset: dict, task: str, backbone: str, seed: int, root: str = ROOT) -> list[str]:
    """:param root: the checkout whose ``zoo_configs/`` the runs read (``--library``'s, else this one)"""
    spec = protocol["tasks"][task]
    args = [
        os.path.join(root, "zoo_configs", f"{backbone}.yml"),
        "--env", spec["env"], "--dataset", spec["dataset"], "--algo", backbone, "--seed", str(seed),
        "--eval-every", str(preset["eval_every"]), "--eval-episodes", str(spec.get("eval_episodes", preset["eval_episodes"])),
    ]  # fmt: skip
    offline_steps = spec.get("offline_steps", preset.get("offline_steps"))
    if offline_steps is not None:
        args += ["--offline-steps", str(offline_steps)]
    # the preset's params, and on top of them its params for this task (a task that needs wider networks)
    params = {**(preset.get("params") or {}), **((preset.get("task_params") or {}).get(task) or {})}
    for key, value in params.items():
        args += ["-p", f"{key}={value}"]
    # the task's name in the run's config.yml, for `sb3-road plot` and sweeps (door-cloned and door-cloned-low
    # share one environment)
    args += ["-p", f"task={task}"]
    return args


def make_jobs(
    protocol: dict,
    preset: dict,
    grid: list[tuple[str, str, str, int]],
    out: str,
    phase: str,
    checkpoint_every: int = 0,
    root: str = ROOT,
) -> list[Job]:
    """
    :param root: see :func:`base_args`
    :param checkpoint_every: ``--checkpoint-every`` of every run (steps between two checkpoints, so that a kill
        loses at most that many steps); 0 leaves the CLI's default (a run under 100,000 steps: only its final one)
    :return: one pre-training job per (task, backbone, seed) of ``grid``, then (``phase="all"``) one fine-tuning job
        per cell, each depending on its pre-training
    """
    checkpoint = ["--checkpoint-every", str(checkpoint_every)] if checkpoint_every else []
    pretrain: dict[tuple[str, str, int], Job] = {}
    jobs: list[Job] = []
    for task, backbone, _, seed in grid:
        key = (task, backbone, seed)
        if key not in pretrain:
            folder = os.path.join(out, "pretrain", task, backbone, f"s{seed}")
            args = [
                *base_args(protocol, preset, task, backbone, seed, root),
                "--online-steps",
                "0",
                "--mixing",
                "fixed:0.5",
                *checkpoint,
            ]
            pretrain[key] = Job(f"pretrain {task} {backbone} s{seed}", folder, args)
            jobs.append(pretrain[key])
    if phase == "pretrain":
        return jobs
    for task, backbone, method, seed in grid:
        parent = pretrain[(task, backbone, seed)]
        label, mixing, params = method_entry(method)
        folder = os.path.join(out, "finetune", task, backbone, safe(label), f"s{seed}")
        args = [
            *base_args(protocol, preset, task, backbone, seed, root),
            "--mixing",
            mixing,
            "--pretrained",
            parent.out,
            *checkpoint,
        ]
        for key, value in params.items():
            args += ["-p", f"{key}={value}"]
        if label != mixing:
            args += ["-p", f"label={label}"]
        if preset.get("online_steps") is not None:
            args += ["--online-steps", str(preset["online_steps"])]
        name = f"finetune {task} {backbone} {label} s{seed}"
        job = Job(name, folder, args, depends_on=parent)
        parent.dependents.append(job)
        jobs.append(job)
    return jobs


def train_args(job: Job) -> list[str]:
    """
    :return: the ``sb3-road train`` arguments of ``job``: ``--resume`` for a run that a kill left unfinished (it goes
        on from its last checkpoint, or from the start when it has none; with the job's ``--checkpoint-every``, which
        a resumed run may change, so that a run begun without checkpoints gets them), else the job's own arguments
    """
    target = job.restore or job.out
    if is_unfinished_run(target):
        return ["--resume", target, *(["--checkpoint-every", str(job.checkpoint_every)] if job.checkpoint_every else [])]
    return [*job.args, "--out", target]


def _report(job: Job, found: list[str], out: str, why: str) -> int:
    """Print and list a failed job (its dependents are skipped). :return: 1 if it failed, else 0"""
    if job.state != "failed":
        return 0
    for line in found:
        print(f"  not the run of its record: {job.name}: {line}", flush=True)
    if found:
        why = f"made again in {job.restore}, not the run of its record ({len(found)} differences; same_run.py lists them)"
    with open(os.path.join(out, "failed.txt"), "a") as file:
        file.write(f"{job.name}\t{job.out}\t{why}\n")
    for dependent in job.dependents:
        dependent.state = "skipped"
    return 1


def check_library(path: str) -> str:
    """
    :param path: a checkout of this project (a worktree of main at the version a block runs)
    :return: its absolute path, which becomes the ``PYTHONPATH`` of the training processes (whose
        ``zoo_configs/`` they read too)
    """
    path = os.path.abspath(path)
    for name in ("sb3_road/__init__.py", "zoo_configs"):
        if not os.path.exists(os.path.join(path, name)):
            raise SystemExit(
                f"--library {path}: no {name} there; give a checkout of the project (its library and zoo_configs), "
                "e.g. `git worktree add --detach ../study-code COMMIT` and --library ../study-code."
            )
    return path


def child_environment(library: "str | None" = None) -> dict[str, str]:
    """
    :param library: the checkout whose library the training processes run (None: the installed one)
    :return: the environment of the training processes (one torch thread each)
    """
    environment = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    if library is not None:  # before the installed package on the path of `sb3-road`
        environment["PYTHONPATH"] = os.pathsep.join([library, *filter(None, [os.environ.get("PYTHONPATH")])])
    return environment


def run(jobs: list[Job], workers: int, out: str, library: "str | None" = None) -> int:
    """
    Run the jobs, at most ``workers`` at once, each after the job it depends on.

    :param library: see :func:`child_environment`
    :return: the number that failed
    """
    logs = os.path.join(out, "logs")
    os.makedirs(logs, exist_ok=True)
    plan(jobs, out)
    failed = 0
    for job in jobs:  # made again before a kill took the session, not yet compared with its record
        if job.restore is not None and finished(job.restore):
            found = take_restored(job)
            job.state = "failed" if found else "done"
            failed += _report(job, found, out, "")
    todo = [job for job in jobs if job.state == "waiting"]
    done, left_out = sum(job.state == "done" for job in jobs), sum(job.state in ("failed", "skipped") for job in jobs)
    not_run = f", {left_out} failed or skipped" if left_out else ""
    print(f"{len(jobs)} runs in the grid, {done} already finished{not_run}, {len(todo)} to run", flush=True)
    running: dict[subprocess.Popen, tuple[Job, float]] = {}
    environment = child_environment(library)
    while todo or running:
        for process, (job, start) in list(running.items()):
            code = process.poll()
            if code is None:
                continue
            del running[process]
            found = take_restored(job) if job.restore is not None and code == 0 and finished(job.restore) else []
            job.state = "done" if code == 0 and not found and finished(job.out) else "failed"
            done = sum(j.state == "done" for j in jobs)
            print(f"[{done}/{len(jobs)}] {job.state:6s} {time.time() - start:6.0f} s  {job.name}", flush=True)
            failed += _report(job, found, out, f"exit {code}")
        todo = [job for job in todo if job.state == "waiting"]
        ready = [job for job in todo if job.depends_on is None or job.depends_on.state == "done"]
        while ready and len(running) < workers:
            job = ready.pop(0)
            todo.remove(job)
            job.state = "running"
            os.makedirs(os.path.dirname(job.restore or job.out), exist_ok=True)
            command = ["sb3-road", "train", *train_args(job), "--num-threads", "1", "--no-progress"]
            log = open(os.path.join(logs, safe(job.name) + ".log"), "w")
            log.write(shlex.join(command) + "\n")
            log.flush()
            running[subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT, env=environment)] = (job, time.time())
        if not ready and not running and todo:
            break  # everything left waits on a failed run
        time.sleep(1.0)
    skipped = [job for job in jobs if job.state == "skipped"]
    if skipped:
        print(f"{len(skipped)} runs skipped because the pre-training they need failed", flush=True)
    return failed


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--protocol", default=os.path.join(HERE, "protocol.yml"), help="the grid's YAML file")
    parser.add_argument("--preset", default="cpu", help="the protocol's preset: steps, networks, seeds (cpu or paper)")
    parser.add_argument("--out", default="runs/study", help="folder of the run folders and logs; reused to resume")
    parser.add_argument("--workers", type=int, default=2, help="runs at once, each with one torch thread")
    parser.add_argument("--phase", choices=["pretrain", "all"], default="all", help="pre-training only, or everything")
    parser.add_argument("--tasks", nargs="*", help="only these tasks of the protocol (default: all of its blocks)")
    parser.add_argument("--backbones", nargs="*", help="only these backbones (cql, calql)")
    parser.add_argument("--methods", nargs="*", help="these mixing specs instead of the blocks' (e.g. fixed:0.3 road)")
    parser.add_argument("--seeds", nargs="*", type=int, help="these seeds instead of the preset's")
    parser.add_argument(
        "--order",
        choices=["seed", "block"],
        default="seed",
        help="fine-tune seed by seed across the blocks (seed), or block by block, each over all seeds (block)",
    )
    parser.add_argument(
        "--checkpoint-every",
        type=int,
        metavar="N",
        help="each run checkpoints every N steps, so a kill loses at most N (default: the preset's eval_every; 0: the "
        "CLI's default, every 20,000 steps for a run of 100,000 or more, else only a final checkpoint)",
    )
    parser.add_argument(
        "--library",
        metavar="DIR",
        help="run the training processes on the library and zoo_configs of this checkout (put first on their PYTHONPATH; "
        "e.g. a worktree of main at the version a block runs), the harness itself on the installed one",
    )
    parser.add_argument(
        "--dry-run",
        action="store_true",
        help="print the commands that would run (--resume for a killed run; a finished run as a comment), run nothing",
    )
    args = parser.parse_args(argv)
    if args.workers < 1:
        parser.error(f"--workers {args.workers}: at least one run must run at a time; pass --workers 1 or more.")
    protocol, preset = load_protocol(args.protocol, args.preset)
    unknown = [task for task in args.tasks or [] if task not in protocol["tasks"]]
    if unknown:
        raise SystemExit(f"Unknown task(s) {unknown}: the protocol has {', '.join(protocol['tasks'])}.")
    grid = cells(protocol, args.tasks, args.backbones, args.methods, args.seeds or preset["seeds"], args.order)
    if not grid:
        raise SystemExit("No run matches the filters.")
    if args.checkpoint_every is not None and args.checkpoint_every < 0:
        parser.error(f"--checkpoint-every {args.checkpoint_every}: give a number of steps, or 0 for the CLI's default.")
    every = preset["eval_every"] if args.checkpoint_every is None else args.checkpoint_every
    library = None if args.library is None else check_library(args.library)
    jobs = make_jobs(protocol, preset, grid, args.out, args.phase, every, library or ROOT)
    prefix = [] if library is None else [f"PYTHONPATH={shlex.quote(child_environment(library)['PYTHONPATH'])}"]
    if args.dry_run:
        plan(jobs, args.out)
        for job in jobs:  # what `run` would do with each: skip it, resume it, start it, or make it again
            if job.state == "done" and not finished(job.out):
                print(f"# on record (its model is not kept), skipped: {job.name} ({job.out})")
            elif job.state == "done":
                print(f"# finished, skipped: {job.name} ({job.out})")
            elif (pid := running_pid(job.restore or job.out)) is not None:  # `sb3-road train --resume` would refuse it
                print(f"# running now (pid {pid}), not started again: {job.name} ({job.restore or job.out})")
            elif job.restore is not None:  # made again, then taken only if it is the record's run
                command = [] if finished(job.restore) else [*prefix, shlex.join(["sb3-road", "train", *train_args(job)]), "&&"]
                check = shlex.join(["python", os.path.join(HERE, "same_run.py"), job.restore, job.out, "--copy-model"])
                print(" ".join([*command, check]))
            else:
                print(" ".join([*prefix, shlex.join(["sb3-road", "train", *train_args(job)])]))  # runs as printed
        return 0
    return 1 if run(jobs, args.workers, args.out, library) else 0


if __name__ == "__main__":
    sys.exit(main())
