"""`r2diff replay-table`: collect a small dataset of every Meta-World task with a scripted policy and tabulate its
open-loop replay (r2diff.data.replay_table)."""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import sys
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

from r2diff.commands import HelpFormatter, summary
from r2diff.commands.replay import add_controller_arguments, controller_from_args
from r2diff.data import replay_table
from r2diff.data.replay_table import all_tasks, markdown, run_task, settings_of
from r2diff.data.storage import MOTION_POINTS
from r2diff.errors import InputError


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "replay-table",
        help=summary("replay-table"),
        description=replay_table.__doc__.split("\n\n", 1)[1].strip(),
        formatter_class=HelpFormatter,
    )
    p.add_argument("--tasks", default="all", help="comma-separated task names, or 'all' (every task with a scripted policy)")
    p.add_argument("--data-dir", default="data/replay-all", help="folder of the small datasets (<task>.h5)")
    p.add_argument("--records", default="docs/results/replay-all", help="folder of the per-task JSON records")
    p.add_argument("--out", default="docs/results/replay-all.md", help="the Markdown table to write")
    p.add_argument("--train", type=int, default=20, help="train episodes per task")
    p.add_argument("--test", type=int, default=20, help="test episodes per task (the replayed split)")
    p.add_argument("--image-size", type=int, default=64, help="stored image side (replay does not read images)")
    p.add_argument("--camera", default="corner", help="camera of the stored images and (u, v)")
    p.add_argument("--motion-length", type=int, default=100, help="states per stored motion T")
    p.add_argument("--seed-base", type=int, default=0, help="seed base of the collections")
    p.add_argument("--motion-point", default="mocap", choices=MOTION_POINTS,
                   help="what the collected motions follow: the commanded mocap position or the hand (r2diff collect)")
    p.add_argument("--jobs", type=int, default=2, help="tasks at once, one process each")
    add_controller_arguments(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    known = all_tasks()
    tasks = known if args.tasks == "all" else [t.strip() for t in args.tasks.split(",") if t.strip()]
    unknown = [t for t in tasks if t not in known]
    if unknown:
        raise InputError(f"--tasks: {', '.join(unknown)} not among the {len(known)} tasks with a scripted policy")
    if args.jobs < 1:
        raise InputError(f"--jobs must be at least 1, got {args.jobs}")
    for folder in (args.data_dir, args.records):
        if os.path.exists(folder) and not os.path.isdir(folder):
            raise InputError(f"{folder}: is a file, not a folder")
    try:
        controller = controller_from_args(args)
    except ValueError as error:
        raise InputError(str(error)) from None
    settings = settings_of(vars(args), controller)
    os.makedirs(args.data_dir, exist_ok=True)
    rows, failed = [], []
    with ProcessPoolExecutor(args.jobs, mp_context=multiprocessing.get_context("spawn")) as pool, tqdm(total=len(tasks), unit="task", desc="replay-table") as bar:
        futures = {pool.submit(run_task, t, args.data_dir, args.records, settings): t for t in tasks}
        for future in as_completed(futures):
            task = futures[future]
            try:
                record = future.result()
                rows.append(record)
                bar.set_postfix_str(f"{task} {record['replay']['success_rate']:.0%}")
            except Exception as error:  # one task's failure must not lose the others' records
                failed.append(task)
                tqdm.write(f"replay-table: {task}: {type(error).__name__}: {error}", file=sys.stderr)
            bar.update(1)
    command = "r2diff replay-table " + " ".join(sys.argv[2:]) if len(sys.argv) > 2 else "r2diff replay-table"
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(markdown(rows, settings, command, sorted(failed)))
    summary = Path(args.out).with_suffix(".json")
    summary.write_text(json.dumps({"settings": settings, "tasks": {r["task"]: {k: v for k, v in r.items() if k != "restored"}
                                                                   for r in rows}}, indent=1))
    good = sum(r["replay"]["success_rate"] >= 0.95 for r in rows)
    print(f"wrote {args.out} and {summary}: {good} of {len(rows)} tasks replay at >= 95 %"
          + (f"; failed to run: {', '.join(sorted(failed))}" if failed else ""))
    return 1 if failed else 0
