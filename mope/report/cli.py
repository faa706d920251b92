"""``python -m mope.report <folder> [<folder> ...] [--out DIR]``: the paper's tables and figures from finished runs.

The command line of :func:`mope.report.build.make_report`: prints Table 1, the unfinished and
skipped runs, the notes and the files written.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Sequence

from mope.report.build import RECORDS_DIR, make_report, unfinished_runs


def main(argv: Sequence[str] | None = None) -> int:
    """Runs the report from the command line.

    Args:
        argv: the arguments (``None``: ``sys.argv[1:]``).

    Returns:
        The exit status: 0, or 2 when the folder does not exist.
    """
    parser = argparse.ArgumentParser(prog="python -m mope.report", description=__doc__.split("\n\n")[0])
    parser.add_argument("folder", type=Path, nargs="+",
                        help="folder(s) searched recursively for results.json, in order (a run found twice "
                             "counts from the first); a committed report's records/ folder is one")
    parser.add_argument("--out", type=Path, default=None, help="output folder (default: <first folder>/report)")
    parser.add_argument("--confidence", type=float, default=0.95, help="level of the intervals over seeds")
    args = parser.parse_args(argv)
    try:
        rep = make_report(args.folder, args.out, args.confidence)
    except FileNotFoundError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(rep.table)
    c = rep.collection
    unfinished = unfinished_runs(c)
    if unfinished:
        print(f"unfinished runs ({len(unfinished)}):")
        for p, how in unfinished:
            print(f"  {p}: {how}")
    again = {str(b.path) for _, b in c.repeats}  # listed with their comparison below
    for p, why in c.skipped:
        if str(p) not in again:
            print(f"skipped {p}: {why}")
    if rep.reproductions:
        print(f"runs found twice ({len(rep.reproductions)}), the second compared with the first "
              f"(report.md, reproductions.csv):")
        for r in rep.reproductions:
            print(f"  {r.summary()}")
    for n in rep.notes:
        print(f"note: {n}")
    records = [f for f in rep.files if f.is_relative_to(rep.out / RECORDS_DIR)]
    print("written:")
    for f in rep.files:
        if f not in records:
            print(f"  {f}")
    if records:
        print(f"  {rep.out / RECORDS_DIR}/: {len(records)} run record(s)")
    return 0
