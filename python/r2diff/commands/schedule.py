"""`r2diff schedule`: tune the R2-Diff noise schedule of a dataset's train motions and print it (r2diff.schedule)."""

from __future__ import annotations

import argparse
import json

import numpy as np

from r2diff.commands import HelpFormatter, summary
from r2diff.errors import InputError
from r2diff.schedule import (DEFAULT_BETA0, DEFAULT_SIGMA, DEFAULT_STEPS, DEFAULT_W_GRASP, DEFAULT_W_ROT, FORMULAS,
                             STATISTICS, Normaliser, load_train_motions, tune)


def _summary(values: np.ndarray) -> dict:
    return {
        "min": float(values.min()),
        "mean": float(values.mean()),
        "median": float(np.median(values)),
        "max": float(values.max()),
    }


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "schedule",
        help=summary("schedule"), formatter_class=HelpFormatter,
        description="Normalises the train split's motions to [-1, 1] (per-dimension min/max), finds each "
        "motion's rank-k nearest neighbour among the others by the paper's weighted squared distance, "
        "turns a statistic of the squared differences into alpha_bar_N, and solves beta_n = beta_0 + "
        "gamma n so that prod(1 - beta_n) = alpha_bar_N. Prints the neighbour statistics, alpha_bar_N, "
        "beta_1 and beta_N. See docs/schedule.md.",
    )
    parser.add_argument("dataset", metavar="DATASET", help="dataset HDF5 file written by `r2diff collect`")
    parser.add_argument("--rank", type=int, default=1, help="use the k-th nearest neighbour (default: %(default)s)")
    parser.add_argument("--w-rot", type=float, default=DEFAULT_W_ROT,
                        help="weight w_r of the 6-D rotation dims in the distance (default: %(default)s)")
    parser.add_argument("--w-grasp", type=float, default=DEFAULT_W_GRASP,
                        help="weight w_g of the grasp dim in the distance (default: %(default)s)")
    parser.add_argument("--formula", choices=FORMULAS, default="paper",
                        help="paper: alpha_bar_N = 1/(1+D), D over weighted squared differences of all dims; "
                        "code: sigma^2/(sigma^2+D), D over squared u, v, z differences (default: %(default)s)")
    parser.add_argument("--sigma", type=float, default=DEFAULT_SIGMA,
                        help="sigma of the code formula (default: %(default)s, the authors' configuration)")
    parser.add_argument("--statistic", choices=STATISTICS, default="max",
                        help="statistic D of the per-motion maxima (default: %(default)s, as the paper)")
    parser.add_argument("--diffusion-steps", type=int, default=DEFAULT_STEPS,
                        help="N, the number of diffusion steps (default: %(default)s)")
    parser.add_argument("--beta0", type=float, default=DEFAULT_BETA0,
                        help="beta_0 of beta_n = beta_0 + gamma n (default: %(default)s)")
    parser.add_argument("--lower-beta0", action="store_true",
                        help="when no schedule from --beta0 reaches alpha_bar_N, lower beta_0 (and report it) "
                        "instead of failing")
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of text")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    try:
        raw = load_train_motions(args.dataset)
        motions = Normaliser.from_motions(raw).normalise(raw)
        result = tune(motions, args.rank, args.w_rot, args.w_grasp, args.formula, args.statistic, args.sigma,
                      args.diffusion_steps, args.beta0, args.lower_beta0, progress=not args.json)
    except (OSError, ValueError) as error:
        raise InputError(str(error)) from None
    stats, schedule = result.stats, result.schedule
    report = {
        "dataset": args.dataset,
        "motions": int(motions.shape[0]),
        "motion_length": int(motions.shape[1]),
        "rank": stats.rank,
        "w_rot": stats.w_rot,
        "w_grasp": stats.w_grasp,
        "formula": result.formula,
        "sigma": result.sigma if result.formula == "code" else None,
        "statistic": result.statistic,
        "neighbour_distance": _summary(stats.distance),
        "max_weighted_sq_diff": _summary(stats.max_weighted),
        "max_uv_sq_diff": _summary(stats.max_uv),
        "max_z_sq_diff": _summary(stats.max_z),
        "target_distance": result.distance,
        "alpha_bar_N": schedule.alpha_bar_N,
        "target_alpha_bar_N": schedule.target_alpha_bar,
        "steps": schedule.steps,
        "beta0": schedule.beta0,
        "beta0_requested": schedule.beta0_requested,
        "beta0_lowered": schedule.beta0_lowered,
        "gamma": schedule.gamma,
        "beta_1": float(schedule.betas[1]),
        "beta_N": float(schedule.betas[-1]),
    }
    if args.json:
        print(json.dumps(report, indent=2))
        return 0
    print(f"dataset      {args.dataset}: {report['motions']} train motions x {report['motion_length']} states")
    print(f"neighbours   rank {stats.rank}, weights position 1, rotation {stats.w_rot:g}, grasp {stats.w_grasp:g}")
    for key, label in [("neighbour_distance", "weighted squared distance"),
                       ("max_weighted_sq_diff", "per-motion max of D_0"),
                       ("max_uv_sq_diff", "per-motion max (du^2, dv^2)"),
                       ("max_z_sq_diff", "per-motion max dz^2")]:
        s = report[key]
        print(f"  {label:<28} min {s['min']:.6g}  mean {s['mean']:.6g}  median {s['median']:.6g}  max {s['max']:.6g}")
    formula = "1/(1+D)" if result.formula == "paper" else f"sigma^2/(sigma^2+D), sigma={result.sigma:g}"
    print(f"target       D = {result.statistic} = {result.distance:.10g}; alpha_bar_N = {formula}")
    if schedule.beta0_lowered:
        print(f"NOTE         beta_0 = {schedule.beta0_requested:g} cannot reach the target; lowered to "
              f"beta_0 = {schedule.beta0:.6g}")
    print(f"alpha_bar_N  {schedule.alpha_bar_N:.12f}  (N = {schedule.steps})")
    print(f"beta_0       {schedule.beta0:.6g}   gamma {schedule.gamma:.12g}")
    print(f"beta_1       {schedule.betas[1]:.12g}")
    print(f"beta_N       {schedule.betas[-1]:.12g}")
    return 0
