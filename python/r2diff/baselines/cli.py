"""`r2diff baseline KIND`: train a learned baseline of the evaluation on a dataset."""

from __future__ import annotations

import argparse
import importlib

from r2diff.commands import HelpFormatter, summary


def register(subparsers: argparse._SubParsersAction) -> None:
    from r2diff.baselines import KINDS, MODULES

    parser = subparsers.add_parser(
        "baseline",
        help=summary("baseline"), formatter_class=HelpFormatter,
        description="Trains one of the learned baselines that `r2diff eval` compares R2-Diff with, on the train "
        "split of a dataset, into a run directory that `r2diff eval --<kind>-run` reads (e.g. --rt1-run).",
    )
    kinds = parser.add_subparsers(dest="kind", metavar="KIND", required=True)
    for kind in KINDS:
        importlib.import_module(MODULES[kind]).register(kinds)
