"""`r2diff suite`: collect, train, export and evaluate several tasks, then write the tables and charts
(r2diff.evaluation.suite)."""

from __future__ import annotations

import argparse
import math
import shlex
import sys

from r2diff.commands import HelpFormatter, summary
from r2diff.errors import InputError
from r2diff.evaluation.protocol import (CORRECTION_CANDIDATES, CORRECTION_RULE, RETRIEVAL_CANDIDATES, RETRIEVAL_RULE,
                                        SCHEDULE_VARIANTS)
from r2diff.commands.argv import command_line
from r2diff.evaluation.suite import TASK_SETS, SuiteOptions, run_suite


def register(subparsers: argparse._SubParsersAction) -> None:
    from r2diff.baselines import BASELINE_ITERATIONS, KINDS
    from r2diff.model.config import PRESETS

    d = SuiteOptions(tasks=[])
    p = subparsers.add_parser(
        "suite",
        help=summary("suite"),
        description="For each task: collect the dataset (kept if DATA_DIR/<task>.h5 already holds enough episodes), "
        "train R2-Diff (tuned schedule) and Basic diffusion (linear schedule) at a preset (default cpu), export both, "
        "measure R2-Diff's denoising of ground-truth motions (r2diff denoise-check) and run `r2diff eval`; then, on "
        "--baseline-tasks, train and evaluate the learned baselines; then the sweeps. Writes RESULTS/README.md (tables "
        "in the paper's layout), RESULTS/results.json and PNG charts. Resumable: run the same command again after a "
        "kill. Each finished part of a task (its diffusion rows, each baseline, each sweep) is recorded in "
        "RESULTS/runs/<task>/<part>.json with the options and the commit that produced it, and reused by a later "
        "suite with the same options, on this machine or another one.",
        formatter_class=HelpFormatter,
    )
    tasks = p.add_mutually_exclusive_group()
    tasks.add_argument("--tasks", default=None, help="comma-separated Meta-World v3 tasks (default: the easy8 set)")
    tasks.add_argument("--task-set", choices=sorted(TASK_SETS), default=None,
                       help="a named set: " + "; ".join(f"{k}: {', '.join(v)}" for k, v in TASK_SETS.items()))
    p.add_argument("--out", default=d.out, help="work directory: runs, model files, eval results, logs")
    p.add_argument("--data-dir", default=d.data_dir, help="datasets DATA_DIR/<task>.h5 (collected when missing)")
    p.add_argument("--results", default=d.results, help="where the tables, JSON, charts and records go")
    p.add_argument("--train-episodes", type=int, default=d.train_episodes, help="training demonstrations per task")
    p.add_argument("--val-episodes", type=int, default=d.val_episodes,
                   help="demonstrations after the training ones, held out for validation (denoise-check; collected into the train split)")
    p.add_argument("--test-episodes", type=int, default=d.test_episodes, help="test starts collected per task")
    p.add_argument("--eval-episodes", type=int, default=d.eval_episodes, help="test starts evaluated per task (0: all)")
    p.add_argument("--iterations", type=int, default=d.iterations, help="training iterations of each diffusion model")
    p.add_argument("--batch-size", type=int, default=d.batch_size, help="batch size of the diffusion models")
    p.add_argument("--preset", default=d.preset, choices=sorted(PRESETS), help="architecture preset of the diffusion models")
    p.add_argument("--train-flags", default="", help="more r2diff train options of both diffusion models, one string "
                   "(e.g. '--motion-conv 5 --snr-gamma 5'); recorded with the task's results")
    p.add_argument("--lr", type=float, default=d.lr, help="learning rate of the diffusion models")
    p.add_argument("--lr-schedule", default=d.lr_schedule, choices=["step", "cosine"],
                   help="learning-rate schedule of the diffusion models (see r2diff train --help)")
    p.add_argument("--baseline-tasks", default="", help="tasks that also train and evaluate the --baselines (all: every task)")
    p.add_argument("--baselines", default="dp,vinn", help=f"comma-separated learned baselines of --baseline-tasks ({', '.join(KINDS)})")
    for kind in KINDS:
        p.add_argument(f"--{kind}-iterations", type=int, default=BASELINE_ITERATIONS[kind],
                       help=f"training iterations of the {kind} baseline")
        p.add_argument(f"--{kind}-flags", default="", help=f"more `r2diff baseline {kind}` options, one string; recorded")
    p.add_argument("--baseline-minutes", type=float, default=d.baseline_minutes,
                   help="cap of wall clock (minutes) of each baseline's training on one core; the table marks a run it stopped")
    p.add_argument("--sweep-n-tasks", default="", help="tasks whose r2diff-ret is swept over n = 0, N/4, N/2, 3N/4, N")
    p.add_argument("--choose-n", action="store_true",
                   help="choose R2-Diff's start step n per task on the validation episodes (R2-Diff (ret) from N/4, N/2, "
                   "3N/4 and N; the most successes, ties to N/2) and write it into the model file, which every "
                   "evaluation then starts from (default: the paper's N/2)")
    p.add_argument("--choose-correction", action="store_true",
                   help="choose the kept correction terms K' of R2-Diff per task on the validation episodes "
                   f"(r2diff denoise-check --correction-terms {','.join(map(str, CORRECTION_CANDIDATES))}; the "
                   f"{CORRECTION_RULE}) and write it into the model file (r2diff export --correction-terms); with "
                   "--choose-n, n is chosen after it (default: the whole correction, the paper's)")
    p.add_argument("--choose-retrieval", action="store_true",
                   help="choose R2-Diff's retrieval rule per task on the validation episodes among "
                   f"{', '.join(RETRIEVAL_CANDIDATES)} (R2-Diff (ret) from a model file under each, with the n and K' "
                   f"chosen before it; {RETRIEVAL_RULE}) and write it into the model file (r2diff export --retrieval), "
                   "which every evaluation then starts from (default: feature-map-mean, the export default)")
    p.add_argument("--sweep-schedule-tasks", default="", help="tasks that train and evaluate the --schedule-variants")
    p.add_argument("--schedule-variants", default=",".join(d.schedule_variants),
                   help="R2-Diff variants of --sweep-schedule-tasks: " + "; ".join(f"{n}: {label}" for n, _, label in SCHEDULE_VARIANTS))
    p.add_argument("--demonstration-tasks", default="", help="tasks whose R2-Diff (ret), Basic diffusion (rand) and "
                   "--demonstration-baseline are trained again on the first E demonstrations of each --demonstration-sizes")
    p.add_argument("--demonstration-sizes", default="25,50,100", help="the E of --demonstration-tasks (below --train-episodes)")
    p.add_argument("--demonstration-baseline", default=d.demonstration_baseline, choices=KINDS,
                   help="the baseline trained again on E demonstrations (default: none)")
    p.add_argument("--ddim-steps", type=int, default=d.ddim_steps,
                   help="also evaluate R2-Diff (ret) with DDIM over this many steps (success and latency; 0: not)")
    p.add_argument("--no-retrieval-mean", action="store_true",
                   help="do not evaluate the MSE-mean start (mse-mean) and its refinement (mse-mean-refine)")
    p.add_argument("--basic-same-start", action="store_true",
                   help="also evaluate Basic diffusion refining R2-Diff's own start (basic-same-start, in a results file "
                   "of its own): the paper's Basic diffusion (ret), which differs from R2-Diff (ret) in the schedule alone; "
                   "basic-ret refines the start of Basic diffusion's own model file")
    p.add_argument("--overlay-count", type=int, default=d.overlay_count, help="test episodes per task drawn into RESULTS/overlays")
    p.add_argument("--jobs", type=int, default=d.jobs, help="tasks processed in parallel (one process each)")
    p.add_argument("--collect-workers", type=int, default=d.collect_workers, help="simulator workers of each collection")
    p.add_argument("--ship", default="", help="tasks whose R2-Diff model file is copied to SHIP_DIR/<task>.safetensors")
    p.add_argument("--ship-dir", default=d.ship_dir, help="where --ship puts the model files (the README's default model)")
    p.add_argument("--report", choices=["suite", "comparison"], default="suite",
                   help="suite: every table of the suite's results; comparison: the paper's comparison (its five methods, "
                   "the diffusion and retrieval tables with task averages, standard errors and the paper's averages, the "
                   "training budgets, the demonstration sweep, the targets)")
    p.add_argument("--report-only", action="store_true",
                   help="only rewrite the tables and charts from the recorded parts (runs and ships nothing)")
    p.set_defaults(func=run)


def split(text: str) -> tuple[str, ...]:
    return tuple(t.strip() for t in text.split(",") if t.strip())


def options_from_args(args: argparse.Namespace) -> SuiteOptions:
    from r2diff.baselines import KINDS

    tasks = list(TASK_SETS[args.task_set] if args.task_set else split(args.tasks) if args.tasks is not None else TASK_SETS["easy8"])
    if not tasks:
        raise InputError("--tasks is empty")
    unknown = [t for t in tasks if tasks.count(t) > 1]
    if unknown:
        raise InputError(f"--tasks names {unknown[0]} twice")
    if not args.task_set:
        from r2diff.data.replay_table import all_tasks

        known = all_tasks()
        unknown = [t for t in tasks if t not in known]
        if unknown:
            raise InputError(f"--tasks: {', '.join(unknown)} not among the {len(known)} Meta-World v3 tasks with a "
                             "scripted policy")
    baselines = split(args.baselines)
    for kind in baselines:
        if kind not in KINDS:
            raise InputError(f"--baselines: unknown baseline {kind!r}; known: {', '.join(KINDS)}")
    variants = split(args.schedule_variants)
    known_variants = [name for name, _, _ in SCHEDULE_VARIANTS]
    for name in variants:
        if name not in known_variants:
            raise InputError(f"--schedule-variants: unknown variant {name!r}; known: {', '.join(known_variants)}")
    try:
        sizes = tuple(int(e) for e in split(args.demonstration_sizes))
    except ValueError:
        raise InputError(f"--demonstration-sizes must be comma-separated integers, got {args.demonstration_sizes!r}") from None
    if split(args.demonstration_tasks) and (not sizes or any(not 0 < e < args.train_episodes for e in sizes)):
        raise InputError(f"--demonstration-sizes must lie in 1..{args.train_episodes - 1} (the full runs train on "
                         f"--train-episodes {args.train_episodes}), got {args.demonstration_sizes}")
    for flag, value in (("--iterations", args.iterations), ("--batch-size", args.batch_size), ("--jobs", args.jobs),
                        ("--train-episodes", args.train_episodes), ("--test-episodes", args.test_episodes),
                        ("--collect-workers", args.collect_workers),
                        *((f"--{kind}-iterations", getattr(args, f"{kind.replace('-', '_')}_iterations")) for kind in KINDS)):
        if value < 1:
            raise InputError(f"{flag} must be at least 1, got {value}")
    if args.baseline_minutes is not None and not (math.isfinite(args.baseline_minutes) and args.baseline_minutes > 0):
        raise InputError(f"--baseline-minutes must be a positive number of minutes, got {args.baseline_minutes}")
    for flag, value in (("--val-episodes", args.val_episodes), ("--eval-episodes", args.eval_episodes),
                        ("--ddim-steps", args.ddim_steps), ("--overlay-count", args.overlay_count)):
        if value < 0:
            raise InputError(f"{flag} must not be negative, got {value}")
    opts = SuiteOptions(tasks=tasks, out=args.out, data_dir=args.data_dir, results=args.results,
                        train_episodes=args.train_episodes, val_episodes=args.val_episodes, test_episodes=args.test_episodes,
                        eval_episodes=args.eval_episodes or None, iterations=args.iterations, batch_size=args.batch_size,
                        lr=args.lr, lr_schedule=args.lr_schedule, baselines=baselines,
                        baseline_tasks=tuple(tasks) if args.baseline_tasks == "all" else split(args.baseline_tasks),
                        baseline_iterations={kind: getattr(args, f"{kind.replace('-', '_')}_iterations") for kind in KINDS},
                        baseline_minutes=args.baseline_minutes,
                        baseline_flags={kind: tuple(shlex.split(getattr(args, f"{kind.replace('-', '_')}_flags")))
                                        for kind in KINDS if getattr(args, f"{kind.replace('-', '_')}_flags")},
                        sweep_n_tasks=split(args.sweep_n_tasks), choose_n=args.choose_n, choose_correction=args.choose_correction,
                        choose_retrieval=args.choose_retrieval,
                        sweep_schedule_tasks=split(args.sweep_schedule_tasks), schedule_variants=variants,
                        demonstration_tasks=split(args.demonstration_tasks), demonstration_sizes=sizes,
                        demonstration_baseline=args.demonstration_baseline, ddim_steps=args.ddim_steps,
                        retrieval_mean=not args.no_retrieval_mean, basic_same_start=args.basic_same_start,
                        overlay_count=args.overlay_count, jobs=args.jobs,
                        collect_workers=args.collect_workers, ship=split(args.ship), ship_dir=args.ship_dir,
                        preset=args.preset, train_flags=tuple(shlex.split(args.train_flags)))
    for flag, named in (("--baseline-tasks", opts.baseline_tasks), ("--sweep-n-tasks", opts.sweep_n_tasks),
                        ("--sweep-schedule-tasks", opts.sweep_schedule_tasks), ("--demonstration-tasks", opts.demonstration_tasks),
                        ("--ship", opts.ship)):
        outside = [t for t in named if t not in tasks]
        if outside:
            raise InputError(f"{flag} names {', '.join(outside)}, not among the suite's tasks")
    for flag, on in (("--choose-n", opts.choose_n), ("--choose-correction", opts.choose_correction),
                     ("--choose-retrieval", opts.choose_retrieval)):
        if on and not opts.val_episodes:
            raise InputError(f"{flag} chooses on the validation episodes: it needs --val-episodes > 0")
    return opts


def run(args: argparse.Namespace) -> int:
    opts = options_from_args(args)
    # The tables are those of the suite command itself, also when --report-only rewrites them.
    command = "r2diff " + " ".join(shlex.quote(a) for a in sys.argv[1:] if a != "--report-only")
    run_suite(opts, command, command_line, args.report, args.report_only)
    return 0
