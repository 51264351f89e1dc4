"""
The ``sb3-road`` command line: a thin dispatcher, one ``_add_<cmd>_parser`` and handler per subcommand.

- ``sb3-road train``: one offline-to-online run (:mod:`sb3_road.training`), configured through
  :func:`sb3_road.config.build_model`;
- ``sb3-road plot``: the paper's figures from run folders (:mod:`sb3_road.plots`);
- ``sb3-road demo``: Cal-QL with ROAD and with Fixed-0.5 on a small local PointMaze dataset, side by side;
- ``sb3-road collect``: make a dataset (:mod:`sb3_road.datasets.cli`);
- ``sb3-road sweep``: a grid of runs as Ray Tune trials (:mod:`sb3_road.sweep`).

Bad input (an unknown environment, algorithm, mixing spec or key, a value of the wrong type or range, a config
that does not parse, a dataset that does not fit the environment, ``--resume`` of a folder that is not a run)
exits with code 2 and a one-line message; ``--debug`` shows the traceback instead. A run stopped by a guard
(NaN/inf, ``--max-q``, a failing environment, a full disk) exits with code 3 and keeps its last checkpoint.
"""

import argparse
import os
import sys
import traceback
import warnings
from collections.abc import Sequence
from typing import Any

EXIT_BAD_INPUT = 2
#: a guard stopped the run (divergence, a failing environment, a full disk); its last checkpoint is kept
EXIT_STOPPED = 3


class BadInput(ValueError):
    """A ValueError raised while reading the user's input (exit code 2)."""


# ---------------------------------------------------------------------------------------------- collect
def _add_collect_parser(subparsers: argparse._SubParsersAction) -> None:
    from sb3_road.datasets.cli import add_collect_arguments

    parser = subparsers.add_parser("collect", help="make a D4RL-style dataset and write it into the local Minari store")
    add_collect_arguments(parser)
    parser.set_defaults(handler=_run_collect)


def _run_collect(args: argparse.Namespace) -> int:
    from sb3_road.datasets.cli import run_collect

    return run_collect(args)


# ---------------------------------------------------------------------------------------------- train
def _add_common_run_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--device", choices=["cpu", "cuda", "auto"], default=None, help="PyTorch device (default: auto)")
    parser.add_argument(
        "--num-threads", type=int, default=1, help="PyTorch CPU threads (default 1, the fastest on a few shared cores)"
    )
    parser.add_argument("--no-progress", action="store_true", help="do not show progress bars")
    parser.add_argument("--debug", action="store_true", help="show tracebacks of errors")


def _add_train_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "train",
        help="pre-train offline, then fine-tune online, and write a run folder",
        description="Pre-train offline, then fine-tune online with a mixing strategy; evaluate the normalized score "
        "every --eval-every steps and write config.yml, progress.csv, mixing_history.csv, model.zip and TensorBoard "
        "logs into --out. CONFIG.yml is a flat run config or an rl-zoo3 file (zoo_configs/*.yml, pick the entry "
        "with --env); options and -p key=value replace its values.",
    )
    parser.add_argument("config", nargs="?", default=None, metavar="CONFIG.yml", help="run configuration (YAML)")
    parser.add_argument("--env", default=None, metavar="ID", help="environment id, e.g. sb3_road/PointMaze-UMaze-Eval-v0")
    parser.add_argument("--algo", default=None, help="calql, cql, sac, td3 or tqc (default calql)")
    parser.add_argument("--dataset", default=None, metavar="ID|PATH", help="Minari id, Minari folder or .npz file")
    parser.add_argument(
        "--mixing",
        default=None,
        metavar="SPEC",
        help="road, road:c=0.5, fixed:0.3, buffer, decreasing, uniform, balanced-replay, ...",
    )
    parser.add_argument(
        "--download",
        action="store_true",
        default=None,
        help="download a Minari dataset that is not in the local store (Minari's own download; default: never)",
    )
    parser.add_argument("--offline-steps", type=int, default=None, metavar="N", help="offline gradient steps")
    parser.add_argument("--online-steps", type=int, default=None, metavar="N", help="online environment steps")
    parser.add_argument("--seed", type=int, default=None, metavar="S")
    parser.add_argument("--eval-every", type=int, default=None, metavar="N", help="environment steps between evaluations")
    parser.add_argument("--eval-episodes", type=int, default=None, metavar="N", help="episodes per evaluation")
    parser.add_argument("--out", default=None, metavar="DIR", help="run folder (default runs/<env>-<algo>-<mixing>-s<seed>)")
    parser.add_argument(
        "--resume", default=None, metavar="DIR", help="continue the run in DIR (after a kill: from its last checkpoint)"
    )
    parser.add_argument("--force", action="store_true", help="with --resume: accept a changed configuration")
    parser.add_argument(
        "--checkpoint-every",
        type=int,
        default=None,
        metavar="N",
        help="checkpoint every N steps (default auto: 20000 for runs of 100000 steps or more, else 0 = only at the end)",
    )
    parser.add_argument(
        "--deterministic", action="store_true", default=None, help="deterministic torch algorithms and one thread"
    )
    parser.add_argument("--max-q", type=float, default=None, metavar="Q", help="stop when a logged Q-value exceeds Q")
    parser.add_argument(
        "--pretrained",
        default=None,
        metavar="DIR|ZIP",
        help="fine-tune from the model of a pre-training run (a run folder made with --online-steps 0, or its model.zip)",
    )
    parser.add_argument(
        "-p", "--param", action="append", default=[], metavar="key=value", help="set any config key (repeatable)"
    )
    _add_common_run_arguments(parser)
    parser.set_defaults(handler=_run_train)


def _train_overrides(args: argparse.Namespace) -> dict[str, Any]:
    from sb3_road.config import parse_overrides

    overrides = parse_overrides(args.param)
    keys = (
        "algo",
        "dataset",
        "download",
        "mixing",
        "offline_steps",
        "online_steps",
        "seed",
        "eval_every",
        "eval_episodes",
        "device",
    )
    for key in (*keys, "checkpoint_every", "deterministic", "max_q"):
        value = getattr(args, key)
        if value is not None:
            overrides[key] = value
    if args.pretrained is not None:
        overrides["pretrained"] = os.path.abspath(args.pretrained)  # the run folder records where it started from
    return overrides


def default_out(config: dict[str, Any]) -> str:
    """:return: the default run folder of a resolved configuration"""
    name = f"{config['env']}-{config['algo']}-{config['mixing']}-s{config['seed']}"
    safe = "".join(char if char.isalnum() or char in "-_.=" else "_" for char in name)
    return os.path.join("runs", safe)


def _set_threads(args: argparse.Namespace) -> None:
    if args.num_threads is not None and args.num_threads < 1:
        raise ValueError(f"--num-threads must be at least 1, got {args.num_threads}.")
    if args.num_threads is not None:
        import torch as th

        th.set_num_threads(args.num_threads)


def _run_train(args: argparse.Namespace) -> int:
    from sb3_road.config import resolve_config
    from sb3_road.training import format_summary, train_run

    _set_threads(args)
    overrides = _train_overrides(args)
    if args.resume is not None:
        if args.config is not None or args.env is not None or args.out is not None:
            raise BadInput(
                "--resume DIR reads the run's own config.yml and writes into DIR: give no CONFIG.yml, --env or --out."
            )
        result = train_run(overrides=overrides, resume=args.resume, force=args.force, progress_bar=not args.no_progress)
    else:
        if args.force:
            raise BadInput("--force only goes with --resume DIR (to resume with a changed configuration).")
        if args.config is None and args.env is None and not isinstance(overrides.get("env"), str):
            raise BadInput("Give a CONFIG.yml or --env ID (and --dataset ID|PATH); see `sb3-road train --help`.")
        # fails early, before any folder is made
        resolved = resolve_config(args.config, overrides, args.env, use_domain_defaults=True)
        if resolved["defaults_from"] is not None:
            print(
                f"No CONFIG.yml: using the settings of {resolved['defaults_from']} for {resolved['env']} "
                f"({resolved['offline_steps']} offline steps, {resolved['online_steps']} online steps; options and "
                "-p key=value replace them).",
            )
        out = args.out or default_out(resolved)
        result = train_run(resolved, out=out, progress_bar=not args.no_progress)
    print(format_summary(result))
    return 0


# ---------------------------------------------------------------------------------------------- plot
def _add_plot_parser(subparsers: argparse._SubParsersAction) -> None:
    from sb3_road.plots import PLOT_KINDS

    parser = subparsers.add_parser(
        "plot",
        help="draw the paper's figures from run folders",
        description="Draw a figure from run folders (or globs, or folders holding runs) and write the numbers "
        "behind it to FIG.csv.",
    )
    parser.add_argument("runs", nargs="+", metavar="RUN_DIR_OR_GLOB")
    parser.add_argument("--out", required=True, metavar="FIG.png", help="the image (.png, .pdf or .svg)")
    parser.add_argument("--kind", choices=PLOT_KINDS, default="curves", help="the figure (default curves)")
    parser.add_argument("--reps", type=int, default=2000, help="bootstrap repetitions of --kind aggregate")
    parser.add_argument(
        "--tasks-by-algo",
        action="store_true",
        help="count each (task, algorithm) pair as a task, 'TASK (ALGO)', and name methods without the algorithm: "
        "an aggregate over CQL's and Cal-QL's runs then has one row per method",
    )
    parser.add_argument(
        "--include-unfinished",
        action="store_true",
        help="also draw runs that have not finished (RUNNING marker), their last evaluation as their final score; "
        "by default they are left out with a warning",
    )
    parser.add_argument("--debug", action="store_true", help="show tracebacks of errors")
    parser.set_defaults(handler=_run_plot)


def _run_plot(args: argparse.Namespace) -> int:
    from sb3_road.plots import plot

    with warnings.catch_warnings(record=True) as caught:  # shown as one plain line each, without the source line
        warnings.simplefilter("always")
        csv_path = plot(
            args.runs,
            args.out,
            kind=args.kind,
            reps=args.reps,
            tasks_by_algo=args.tasks_by_algo,
            include_unfinished=args.include_unfinished,
        )
    for warning in caught:
        print(f"warning: {warning.message}", file=sys.stderr)
    print(f"wrote {args.out} and {csv_path}")
    return 0


# ---------------------------------------------------------------------------------------------- demo
def _add_demo_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "demo",
        help="Cal-QL with ROAD vs Fixed-0.5 on a small local PointMaze dataset (a few minutes on CPU)",
        description="Make (or reuse) a small PointMaze dataset in the local Minari store, run Cal-QL with ROAD and "
        "with a fixed mixing ratio of 0.5 side by side, and plot the comparison. Nothing is downloaded.",
    )
    parser.add_argument("--out", default="runs/demo", metavar="DIR", help="where the runs and the plot go")
    parser.add_argument("--maze", default="umaze", choices=["umaze", "medium", "large"])
    parser.add_argument("--dataset-steps", type=int, default=20_000, help="transitions of the generated dataset")
    parser.add_argument("--offline-steps", type=int, default=2_000)
    parser.add_argument("--online-steps", type=int, default=5_000)
    parser.add_argument("--eval-every", type=int, default=1_000)
    parser.add_argument("--eval-episodes", type=int, default=5)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("-p", "--param", action="append", default=[], metavar="key=value", help="set any config key")
    _add_common_run_arguments(parser)
    parser.set_defaults(handler=_run_demo)


def _run_demo(args: argparse.Namespace) -> int:
    from sb3_road.demo import run_demo

    _set_threads(args)
    run_demo(args)
    return 0


# ---------------------------------------------------------------------------------------------- sweep
def _add_sweep_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "sweep",
        help="run a grid of tasks x methods x algorithms x seeds on Ray Tune",
        description="Run every cell of GRID.yml (a base config and its axes) as a Ray Tune trial that writes the run "
        "folder `sb3-road train` writes, under OUT/runs/; then write OUT/results.csv and OUT/figures/. Without "
        "--address Ray runs in this process on this machine's cores; --address auto (or ray://HOST:PORT) runs the "
        "same grid on an existing Ray cluster. Needs the sweep extra: pip install 'sb3_road[sweep]'.",
    )
    parser.add_argument("grid", metavar="GRID.yml", help="grid file (see docs/cli.md)")
    parser.add_argument("--address", default=None, metavar="ADDR", help="Ray cluster: auto, HOST:PORT or ray://HOST:PORT")
    parser.add_argument("--num-cpus", type=int, default=None, metavar="N", help="CPUs of the embedded Ray (default: all)")
    parser.add_argument("--cpus-per-trial", type=float, default=1.0, metavar="C", help="CPUs per trial (default 1)")
    parser.add_argument("--gpus-per-trial", type=float, default=0.0, metavar="G", help="GPUs per trial (default 0)")
    parser.add_argument("--out", default=None, metavar="DIR", help="the sweep's folder (default runs/sweeps/<grid name>)")
    parser.add_argument("--resume", action="store_true", help="continue the sweep in --out: run only unfinished trials")
    parser.add_argument("--max-failures", type=int, default=3, metavar="N", help="restarts of a failed trial (default 3)")
    parser.add_argument("--no-figures", action="store_true", help="do not draw figures/curves.png and aggregate.png")
    parser.add_argument(
        "--num-threads", type=int, default=1, help="PyTorch CPU threads of each trial (default 1, the fastest on shared cores)"
    )
    parser.add_argument("--debug", action="store_true", help="show tracebacks of errors")
    parser.set_defaults(handler=_run_sweep)


def _run_sweep(args: argparse.Namespace) -> int:
    try:
        import ray  # noqa: F401
    except ImportError as error:
        raise BadInput(f"sb3-road sweep needs Ray Tune: pip install 'sb3_road[sweep]' ({error}).") from error
    from sb3_road.sweep import format_summary, run_sweep

    result = run_sweep(
        args.grid,
        out=args.out,
        address=args.address,
        num_cpus=args.num_cpus,
        cpus_per_trial=args.cpus_per_trial,
        gpus_per_trial=args.gpus_per_trial,
        resume=args.resume,
        num_threads=args.num_threads,
        max_failures=args.max_failures,
        figures=not args.no_figures,
    )
    print(format_summary(result))
    return 0 if not result.unfinished else 1


# ---------------------------------------------------------------------------------------------- dispatch
def build_parser() -> argparse.ArgumentParser:
    """
    :return: the ``sb3-road`` argument parser
    """
    parser = argparse.ArgumentParser(prog="sb3-road", description="Offline-to-online RL with ROAD for Stable-Baselines3")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    _add_train_parser(subparsers)
    _add_plot_parser(subparsers)
    _add_demo_parser(subparsers)
    _add_collect_parser(subparsers)
    _add_sweep_parser(subparsers)
    return parser


def _one_line(error: BaseException) -> str:
    text = " ".join(str(error).split())
    return text or type(error).__name__


def main(argv: Sequence[str] | None = None) -> int:
    """
    Entry point of ``sb3-road``.

    :param argv: arguments (None: ``sys.argv[1:]``)
    :return: exit code (2 for bad input)
    """
    from sb3_road.common.guards import TrainingStopped

    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "handler", None) is None:
        parser.print_help()
        return EXIT_BAD_INPUT
    try:
        return args.handler(args)
    except ValueError as error:
        if getattr(args, "debug", False):
            traceback.print_exc()
        print(f"sb3-road {args.command}: error: {_one_line(error)}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except TrainingStopped as error:
        if getattr(args, "debug", False):
            traceback.print_exc()
        print(f"sb3-road {args.command}: stopped: {_one_line(error)}", file=sys.stderr)
        return EXIT_STOPPED
    except KeyboardInterrupt:
        hint = "; continue the run with `sb3-road train --resume DIR`" if args.command == "train" else ""
        print(f"sb3-road {args.command}: interrupted{hint}.", file=sys.stderr)
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
