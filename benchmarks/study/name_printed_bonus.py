"""
Name the bonus of the study's UCB runs made while ``road`` meant the printed Eq. 3 (``bonus="paper"``, the default
until the study chose UCB1's, see ``benchmarks/study/README.md``).

    python benchmarks/study/name_printed_bonus.py runs/study runs/study5 [--dry-run]

A fine-tuning run whose spec names a UCB strategy (``road``, ``ucb``, ``discounted-ucb``, ``sliding-window-ucb``,
``delayed-ucb``) without a ``bonus`` ran with the printed bonus. Its ``config.yml`` gets the bonus written into
``mixing`` (``road:c=0.1`` -> ``road:bonus=paper:c=0.1``) and into ``label`` where it has one (``pex+road`` ->
``pex+road:bonus=paper``), and its folder the matching name (``road_c=0.1`` -> ``road_bonus=paper_c=0.1``), as
``run_study.py`` names the folder of that spec. Nothing else in the folder changes. Each new spec is checked first:
it must build the printed bonus, and apart from the bonus the strategy of the old spec (the same class, arms, ``c``
and other arguments, as the strategies' ``repr`` shows them), so a run is never renamed to something it did not
run. Every run that the study's folders ``runs/study`` (sessions 1-4) and ``runs/study5`` (session 5) hold ran on
code whose default was the printed bonus.
"""

import argparse
import glob
import os
import sys

import yaml

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from run_study import safe as folder_name  # run_study.py's rule for a method's folder

UCB_NAMES = ("road", "ucb", "discounted-ucb", "sliding-window-ucb", "delayed-ucb")


def with_printed_bonus(spec: str) -> str | None:
    """
    :param spec: a mixing spec or a label (``pex+road``)
    :return: the spec with ``bonus=paper`` after its name (``road:c=2`` -> ``road:bonus=paper:c=2``), or None when it
        is not a UCB strategy or already names its bonus
    """
    name, *fields = spec.split(":")
    strategy = name.rsplit("+", 1)[-1]
    if strategy.lower() not in UCB_NAMES or any(field.strip().startswith("bonus=") for field in fields):
        return None
    positional = fields[:1] if fields and "=" not in fields[0] else []  # a bare first value stays first
    return ":".join([name, *positional, "bonus=paper", *fields[len(positional) :]])


def check_same_strategy(old: str, new: str) -> None:
    """
    :param old: a UCB spec without a bonus
    :param new: ``with_printed_bonus(old)``
    :raise SystemExit: unless ``new`` builds the printed bonus and otherwise the strategy that ``old`` builds
    """
    from sb3_road.mixing import parse_mixing_spec

    def without_bonus(spec: str) -> str:  # the strategy's repr: its class and every argument (arms, c, gamma, ...)
        strategy, _ = parse_mixing_spec(spec, seed=0)
        return repr(strategy).replace(f"bonus={strategy.bonus!r}", "")

    strategy, _ = parse_mixing_spec(new, seed=0)
    if getattr(strategy, "bonus", None) != "paper" or without_bonus(old) != without_bonus(new):
        raise SystemExit(f"{new!r} does not build the strategy of {old!r} with the printed bonus; nothing was changed.")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("runs", nargs="+", help="run_study.py --out folders")
    parser.add_argument("--dry-run", action="store_true", help="print what would change, change nothing")
    args = parser.parse_args(argv)
    moves = []
    for root in args.runs:
        for config_path in sorted(glob.glob(os.path.join(root, "finetune", "*", "*", "*", "s*", "config.yml"))):
            run = os.path.dirname(config_path)
            with open(config_path) as file:
                config = yaml.safe_load(file)
            mixing = with_printed_bonus(str(config["mixing"]))
            if mixing is None:
                continue
            check_same_strategy(str(config["mixing"]), mixing)
            label = with_printed_bonus(str(config["label"])) if config.get("label") else None
            method_folder = os.path.dirname(run)
            new_method_folder = os.path.join(os.path.dirname(method_folder), folder_name(label or mixing))
            if os.path.basename(method_folder) != folder_name(str(config.get("label") or config["mixing"])):
                raise SystemExit(f"{run}: its folder is not named by its spec; not touched.")
            moves.append((run, config_path, config, mixing, label, os.path.join(new_method_folder, os.path.basename(run))))
    for run, _, _, mixing, label, target in moves:
        print(f"{run} -> {target}: mixing {mixing}" + (f", label {label}" if label else ""))
        if os.path.exists(target):
            raise SystemExit(f"{target} exists already; nothing was changed after the runs listed above.")
    if args.dry_run:
        return 0
    for run, config_path, config, mixing, label, target in moves:
        config["mixing"] = mixing
        if label:
            config["label"] = label
        with open(config_path, "w") as file:
            yaml.safe_dump(config, file, sort_keys=True)
        os.makedirs(os.path.dirname(target), exist_ok=True)
        os.rename(run, target)
    for root in args.runs:  # method folders left empty by the moves
        for folder in glob.glob(os.path.join(root, "finetune", "*", "*", "*")):
            if os.path.isdir(folder) and not os.listdir(folder):
                os.rmdir(folder)
    print(f"{len(moves)} runs named with bonus=paper")
    return 0


if __name__ == "__main__":
    sys.exit(main())
