"""`r2diff dataset info|check|show`: inspect a collected dataset."""

from __future__ import annotations

import argparse
import os

from r2diff.commands import HelpFormatter, summary
from r2diff.data import storage
from r2diff.errors import InputError, check_output_path


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("dataset", help=summary("dataset"), formatter_class=HelpFormatter,
                                   description="Inspect an HDF5 dataset written by `r2diff collect`.")
    actions = parser.add_subparsers(dest="action", metavar="ACTION", required=True)

    p = actions.add_parser("info", formatter_class=HelpFormatter, help="print the collection parameters and per-split summaries")
    p.add_argument("path", help="dataset file (.h5)")
    p.set_defaults(func=run_info)

    p = actions.add_parser("check", formatter_class=HelpFormatter, help="validate shapes, ranges, NaNs and train/test disjointness",
                           description="Exits 1 and names every problem found, or prints 'ok'.")
    p.add_argument("path", help="dataset file (.h5)")
    p.set_defaults(func=run_check)

    p = actions.add_parser("show", formatter_class=HelpFormatter, help="draw an episode's motion on its first frame into a PNG")
    p.add_argument("path", help="dataset file (.h5)")
    p.add_argument("--split", default="train", choices=storage.SPLITS, help="split (default: %(default)s)")
    p.add_argument("--index", type=int, default=0, help="episode index within the split (default: %(default)s)")
    p.add_argument("--out", required=True, help="output PNG path")
    p.set_defaults(func=run_show)


def run_info(args: argparse.Namespace) -> int:
    print(storage.info(args.path))
    return 0


def run_check(args: argparse.Namespace) -> int:
    if not os.path.isfile(args.path):
        raise InputError(f"{args.path}: {'is a directory, not' if os.path.isdir(args.path) else 'no such'} dataset file")
    problems = storage.check(args.path)
    for problem in problems:
        print(f"problem: {problem}")
    if problems:
        return 1
    print(f"ok: {args.path}")
    return 0


def run_show(args: argparse.Namespace) -> int:
    from r2diff.data.show import overlay

    check_output_path(args.out, "overlay PNG")
    try:
        overlay(args.path, args.split, args.index, args.out)
    except ValueError as error:
        raise InputError(str(error)) from None
    print(f"wrote {args.out}")
    return 0
