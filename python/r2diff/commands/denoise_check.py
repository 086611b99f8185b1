"""`r2diff denoise-check`: a model file's noise-prediction error per step band and its refinement of ground-truth
and retrieved motions, without the simulator (r2diff.evaluation.denoise_check)."""

from __future__ import annotations

import argparse
import json

from r2diff.commands import HelpFormatter, add_threads, summary
from r2diff.errors import InputError
from r2diff.evaluation import denoise_check
from r2diff.evaluation.denoise_check import check, format_result


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "denoise-check",
        help=summary("denoise-check"),
        description=denoise_check.__doc__.split("\n\n", 1)[1],
        formatter_class=HelpFormatter,
    )
    p.add_argument("--model", required=True, help="model file (r2diff export)")
    p.add_argument("--data", required=True, help="dataset HDF5 (r2diff collect) the model was trained on")
    p.add_argument("--split", default="validation", choices=["validation", "test"],
                   help="validation: the train episodes the run held out (train --val-episodes), for choosing recipes; "
                   "test: the first test motions")
    p.add_argument("--episodes", type=int, default=16, help="motions of the split to use")
    p.add_argument("--refine-step", type=int, default=None, help="n of the retrieved-motion refinement (default: the model file's)")
    p.add_argument("--start-steps", default=None, help="comma-separated n of the round trips (default: N/4,N/2)")
    p.add_argument("--sampler", default="ddpm", choices=["ddpm", "ddim"], help="reverse process of the round trips and the refinement")
    p.add_argument("--ddim-steps", type=int, default=10, help="S, for --sampler ddim")
    p.add_argument("--correction-terms", default=None, metavar="K,...",
                   help="comma-separated K: also report the round trips and the retrieved motion's refinement keeping "
                   "only the first K DCT terms of each correction (r2diff export --correction-terms), from the same "
                   "refinements; 0 keeps the whole correction")
    p.add_argument("--seed", type=int, default=0, help="seed of the noise")
    add_threads(p)
    p.add_argument("--out", default=None, help="also write the figures as JSON here")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import torch

    torch.set_num_threads(args.threads)
    if args.episodes < 1:
        raise InputError("--episodes must be at least 1")
    try:
        starts = [int(s) for s in args.start_steps.split(",")] if args.start_steps else None
    except ValueError:
        raise InputError(f"--start-steps must be comma-separated integers, got {args.start_steps!r}")
    try:
        terms = [int(s) for s in args.correction_terms.split(",")] if args.correction_terms else None
    except ValueError:
        raise InputError(f"--correction-terms must be comma-separated integers, got {args.correction_terms!r}")
    try:
        result = check(args.model, args.data, args.episodes, starts, args.seed, args.split, args.refine_step,
                       args.sampler, args.ddim_steps, terms)
    except (OSError, ValueError) as err:
        raise InputError(f"{err}")
    print(format_result(result))
    if args.out:
        with open(args.out, "w") as f:
            json.dump(result, f, indent=1)
    return 0
