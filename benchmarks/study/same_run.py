"""
Whether a run made again is the run on record: after a machine was wiped (the models are gone, the records stay in
``results/raw.tar.xz``), a pre-training made again with the same seed, library, dataset and kind of CPU replaces the
lost model only where its ``progress.csv`` equals the record in every logged value.

    python benchmarks/study/same_run.py runs/study17/pretrain/pen-cloned/calql/s2 runs/study14/pretrain/pen-cloned/calql/s2
    python benchmarks/study/same_run.py AGAIN RECORD --copy-model    # and then puts AGAIN's model.zip into RECORD
    python benchmarks/study/same_run.py AGAIN RECORD --prefix        # AGAIN ran fewer steps: its rows only

The two ``progress.csv`` are compared as logged text, column by column by name (their column order may differ),
leaving out the wall-clock columns (``time/fps``, ``time/time_elapsed``); they must have as many rows, unless
``--prefix`` (a run made again with fewer online steps, which compares as the first rows of the record). Their
``config.yml`` must be the same but for the keys that do not change a run (``checkpoint_every``, and with
``--prefix`` ``online_steps``). Exit code 0: the same run; 1: not (the differences are listed); 2: a folder without
``progress.csv``, or ``--copy-model`` into a record that has a model already.
"""

import argparse
import os
import shutil
import sys

import pandas as pd
import yaml

#: Columns that measure the machine's speed, not the run.
CLOCK_COLUMNS = ("time/fps", "time/time_elapsed")
#: ``config.yml`` keys that do not change what a run computes (``online_steps`` too, for a prefix).
FREE_KEYS = ("checkpoint_every",)


def _read_config(folder: str) -> dict:
    path = os.path.join(folder, "config.yml")
    if not os.path.isfile(path):
        return {}
    with open(path) as file:
        return yaml.safe_load(file) or {}


def differences(again: str, record: str, prefix: bool = False) -> list[str]:
    """
    :param again: the run folder made again
    :param record: the recorded run folder
    :param prefix: compare only the rows that ``again`` has (it ran fewer steps), else the two must have as many
    :return: what differs between their ``progress.csv`` and ``config.yml`` (empty: the same run)
    """
    found = []
    free = (*FREE_KEYS, "online_steps") if prefix else FREE_KEYS
    config_a, config_b = _read_config(again), _read_config(record)
    for key in sorted((set(config_a) | set(config_b)) - set(free)):
        if config_a.get(key) != config_b.get(key):
            found.append(f"config.yml: {key} is {config_a.get(key)!r} / {config_b.get(key)!r}")
    a, b = (pd.read_csv(os.path.join(folder, "progress.csv"), dtype=str, keep_default_na=False) for folder in (again, record))
    columns_a, columns_b = set(a.columns) - set(CLOCK_COLUMNS), set(b.columns) - set(CLOCK_COLUMNS)
    found += [f"column {name!r} only in {again}" for name in sorted(columns_a - columns_b)]
    found += [f"column {name!r} only in {record}" for name in sorted(columns_b - columns_a)]
    rows = min(len(a), len(b))
    if rows == 0:
        found.append(f"no rows to compare ({len(a)} and {len(b)} rows)")
    if len(a) > len(b) or (len(a) < len(b) and not prefix):
        found.append(f"progress.csv has {len(a)} rows in {again} and {len(b)} in {record}")
    for name in sorted(columns_a & columns_b):
        x, y = a[name].iloc[:rows].reset_index(drop=True), b[name].iloc[:rows].reset_index(drop=True)
        differ = x != y
        if differ.any():
            first = int(differ.idxmax())
            found.append(f"{name}: {int(differ.sum())} of {rows} rows differ, first row {first} ({x[first]!r} / {y[first]!r})")
    return found


def main(argv: "list[str] | None" = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("again", help="the run folder made again")
    parser.add_argument("record", help="the recorded run folder")
    parser.add_argument("--copy-model", action="store_true", help="if they are the same, copy AGAIN's model.zip into RECORD")
    parser.add_argument("--prefix", action="store_true", help="AGAIN ran fewer steps: compare the rows it has")
    args = parser.parse_args(argv)
    for folder in (args.again, args.record):
        if not os.path.isfile(os.path.join(folder, "progress.csv")):
            parser.error(f"{folder} has no progress.csv: give two run folders.")
    if args.copy_model:
        if os.path.exists(os.path.join(args.record, "model.zip")):
            parser.error(f"{args.record} has a model.zip already: nothing to restore.")
        if not os.path.isfile(os.path.join(args.again, "model.zip")):
            parser.error(f"{args.again} has no model.zip to copy: let its run finish first.")
    if args.copy_model and args.prefix:
        parser.error("--copy-model takes only the whole run: leave out --prefix.")
    found = differences(args.again, args.record, prefix=args.prefix)
    if found:
        print(f"not the same run: {args.again} / {args.record}")
        for line in found:
            print(f"  {line}")
        return 1
    rows = min(len(pd.read_csv(os.path.join(folder, "progress.csv"))) for folder in (args.again, args.record))
    print(f"the same run ({rows} rows of progress.csv, every logged value but the wall-clock columns)")
    if args.copy_model:
        copy_model(args.again, args.record)
        print(f"copied {os.path.join(args.again, 'model.zip')} into {args.record}")
    return 0


def copy_model(again: str, record: str) -> None:
    """Copy ``again``'s ``model.zip`` into ``record`` whole or not at all (a kill midway leaves no ``model.zip``)."""
    partial = os.path.join(record, "model.zip.partial")
    shutil.copy2(os.path.join(again, "model.zip"), partial)
    os.replace(partial, os.path.join(record, "model.zip"))


if __name__ == "__main__":
    sys.exit(main())
