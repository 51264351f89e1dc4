"""
Whether a run made again is the run on record: after a machine was wiped (the models are gone, the records stay in
``results/raw.tar.xz``), a pre-training made again with the same seed, library, dataset and kind of CPU replaces the
lost model only where its ``progress.csv`` equals the record in every logged value.

    python benchmarks/study/same_run.py runs/study17/pretrain/pen-cloned/calql/s2 runs/study14/pretrain/pen-cloned/calql/s2
    python benchmarks/study/same_run.py AGAIN RECORD --copy-model    # and then puts AGAIN's model.zip into RECORD

The two ``progress.csv`` are compared column by column by name (their column order may differ), over the rows of the
shorter one (a run made again with fewer online steps compares as a prefix of the record), leaving out the
wall-clock columns (``time/fps``, ``time/time_elapsed``). Exit code 0: the same run; 1: not (the differences are
listed); 2: a folder without ``progress.csv``, or ``--copy-model`` into a record that has a model already.
"""

import argparse
import os
import shutil
import sys

import pandas as pd

#: Columns that measure the machine's speed, not the run.
CLOCK_COLUMNS = ("time/fps", "time/time_elapsed")


def differences(again: str, record: str) -> list[str]:
    """
    :param again: the run folder made again
    :param record: the recorded run folder
    :return: what differs between their ``progress.csv`` (empty: the same run, as far as it went)
    """
    a, b = (pd.read_csv(os.path.join(folder, "progress.csv")) for folder in (again, record))
    columns_a, columns_b = set(a.columns) - set(CLOCK_COLUMNS), set(b.columns) - set(CLOCK_COLUMNS)
    found = [f"column {name!r} only in {again}" for name in sorted(columns_a - columns_b)]
    found += [f"column {name!r} only in {record}" for name in sorted(columns_b - columns_a)]
    rows = min(len(a), len(b))
    if rows == 0:
        found.append(f"no rows to compare ({len(a)} and {len(b)} rows)")
    for name in sorted(columns_a & columns_b):
        x, y = a[name].iloc[:rows].reset_index(drop=True), b[name].iloc[:rows].reset_index(drop=True)
        differ = ~((x == y) | (x.isna() & y.isna()))
        if differ.any():
            first = int(differ.idxmax())
            found.append(f"{name}: {int(differ.sum())} of {rows} rows differ, first row {first} ({x[first]} / {y[first]})")
    return found


def main(argv: "list[str] | None" = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("again", help="the run folder made again")
    parser.add_argument("record", help="the recorded run folder")
    parser.add_argument("--copy-model", action="store_true", help="if they are the same, copy AGAIN's model.zip into RECORD")
    args = parser.parse_args(argv)
    for folder in (args.again, args.record):
        if not os.path.isfile(os.path.join(folder, "progress.csv")):
            parser.error(f"{folder} has no progress.csv: give two run folders.")
    if args.copy_model:
        if os.path.exists(os.path.join(args.record, "model.zip")):
            parser.error(f"{args.record} has a model.zip already: nothing to restore.")
        if not os.path.isfile(os.path.join(args.again, "model.zip")):
            parser.error(f"{args.again} has no model.zip to copy: let its run finish first.")
    found = differences(args.again, args.record)
    if found:
        print(f"not the same run: {args.again} / {args.record}")
        for line in found:
            print(f"  {line}")
        return 1
    rows = min(len(pd.read_csv(os.path.join(folder, "progress.csv"))) for folder in (args.again, args.record))
    print(f"the same run ({rows} rows of progress.csv, every logged value but the wall-clock columns)")
    if args.copy_model:
        shutil.copy2(os.path.join(args.again, "model.zip"), os.path.join(args.record, "model.zip"))
        print(f"copied {os.path.join(args.again, 'model.zip')} into {args.record}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
