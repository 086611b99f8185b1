"""`r2diff ablation`: a recipe ablation's rows run (--run) and its table and chart from their results
(r2diff.evaluation.ablation)."""

from __future__ import annotations

import argparse
import json

from r2diff.commands import HelpFormatter, at_least, summary
from r2diff.commands.argv import command_line
from r2diff.errors import InputError
from r2diff.evaluation import ablation
from r2diff.evaluation.ablation import RECIPES, AblationRun, add_row, run_ablation, write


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
    d = AblationRun("", "", None, (), ())
    p.add_argument("--run", action="store_true",
                   help="first run the rows of --tasks x --recipes that are not finished (train, export, denoise-check, "
                   "eval; resumable), each added to the manifest as it finishes")
    p.add_argument("--tasks", default="reach-v3,push-v3", help="with --run: comma-separated tasks, each DATA_DIR/TASK.h5")
    p.add_argument("--recipes", default=",".join(RECIPES),
                   help="with --run: comma-separated recipes of r2diff.evaluation.ablation.REFINEMENT_RECIPES, run in that "
                   "order; a recipe that exports another's run waits for it")
    p.add_argument("--data-dir", default=d.data_dir, help="with --run: the datasets (r2diff collect --train 500 --test 100)")
    p.add_argument("--run-dir", default=d.run_dir, help="with --run: training runs, model files and stage logs")
    p.add_argument("--iterations", type=at_least(1), default=d.iterations,
                   help="with --run: training iterations of each row (the rows' budget; smaller only to try a run)")
    p.add_argument("--episodes", type=at_least(1), default=d.episodes, help="with --run: validation episodes and test starts")
    p.add_argument("--jobs", type=at_least(1), default=d.jobs, help="with --run: rows at once, one torch thread each")
    p.set_defaults(func=run)


def ablation_run(args: argparse.Namespace) -> AblationRun:
    names = [n for n in args.recipes.split(",") if n]
    unknown = [n for n in names if n not in RECIPES]
    if unknown or not names:
        raise InputError(f"--recipes: unknown recipe {', '.join(unknown) or '(none given)'}; known: {', '.join(RECIPES)}")
    tasks = tuple(t for t in args.tasks.split(",") if t)
    if not tasks:
        raise InputError("--tasks: name at least one task")
    return AblationRun(args.manifest, args.out, args.chart, tasks, tuple(RECIPES[n] for n in names), args.data_dir,
                       args.run_dir, args.iterations, args.episodes, args.jobs)


def run(args: argparse.Namespace) -> int:
    if args.run:
        try:
            run_ablation(ablation_run(args), command_line)
        except FileNotFoundError as err:
            raise InputError(str(err)) from None
        return 0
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
