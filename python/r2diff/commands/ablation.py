"""`r2diff ablation`: the table and chart of a recipe ablation from its results (r2diff.evaluation.ablation)."""

from __future__ import annotations

import argparse
import json

from r2diff.commands import HelpFormatter, summary
from r2diff.errors import InputError
from r2diff.evaluation import ablation
from r2diff.evaluation.ablation import add_row, write


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("ablation", help=summary("ablation"),
                              description=ablation.__doc__.split("\n\n", 1)[1], formatter_class=HelpFormatter)
    p.add_argument("manifest", help="manifest JSON: title, intro (lines), rows (task, recipe, train, check, eval, and "
                   "optionally short, the chart's label), notes")
    p.add_argument("--out", required=True, help="markdown file to write")
    p.add_argument("--chart", default=None, help="also draw the success per row and method to this PNG")
    p.add_argument("--add-row", default=None, metavar="JSON",
                   help="first put this row (a JSON object: task, recipe, train, check, eval, optionally short) into the "
                   "manifest, after its task's rows, replacing a row with the same check file")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    try:
        if args.add_row is not None:
            row = json.loads(args.add_row)
            if not isinstance(row, dict):
                raise ValueError("--add-row must be a JSON object")
            add_row(args.manifest, row)
        write(args.manifest, args.out, args.chart)
    except OSError as err:
        raise InputError(f"{err.filename or args.manifest}: {err.strerror or err}") from None
    except (KeyError, StopIteration) as err:
        raise InputError(f"{args.manifest}: a row or result lacks the field {err}") from None
    except ValueError as err:  # json.JSONDecodeError included
        raise InputError(f"{args.manifest}: not a JSON manifest of ablation rows ({err})") from None
    return 0
