"""The ``sb3-road`` command line: a thin dispatcher, one ``_add_<cmd>_parser`` and handler per subcommand."""

import argparse
from collections.abc import Sequence


def _add_collect_parser(subparsers: argparse._SubParsersAction) -> None:
    from sb3_road.datasets.cli import add_collect_arguments

    parser = subparsers.add_parser("collect", help="make a D4RL-style dataset and write it into the local Minari store")
    add_collect_arguments(parser)
    parser.set_defaults(handler=_run_collect)


def _run_collect(args: argparse.Namespace) -> int:
    from sb3_road.datasets.cli import run_collect

    return run_collect(args)


def build_parser() -> argparse.ArgumentParser:
    """
    :return: the ``sb3-road`` argument parser
    """
    parser = argparse.ArgumentParser(prog="sb3-road", description="Offline-to-online RL with ROAD for Stable-Baselines3")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    _add_collect_parser(subparsers)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """
    Entry point of ``sb3-road``.

    :param argv: arguments (None: ``sys.argv[1:]``)
    :return: exit code
    """
    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "handler", None) is None:
        parser.print_help()
        return 2
    return args.handler(args)


if __name__ == "__main__":
    raise SystemExit(main())
