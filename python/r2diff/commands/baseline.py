"""`r2diff baseline KIND`: train a learned baseline of the evaluation on a dataset (r2diff.baselines)."""

from __future__ import annotations

import argparse
import importlib
import math
from dataclasses import fields
from pathlib import Path

from r2diff.commands import HelpFormatter, add_threads, positive_number, summary
from r2diff.errors import InputError


def add_common_arguments(parser: argparse.ArgumentParser, defaults) -> None:
    """The options every kind takes (r2diff.baselines.BaselineOptions); `defaults` is the kind's options dataclass."""
    parser.add_argument("--data", required=True, help="dataset HDF5 file (r2diff collect)")
    parser.add_argument("--out", required=True, help="run directory: checkpoint.pt, train.csv, baseline.json")
    parser.add_argument("--iterations", type=int, default=defaults.iterations, help="total optimiser steps")
    parser.add_argument("--batch-size", type=int, default=defaults.batch_size, help="training episodes per batch")
    parser.add_argument("--lr", type=float, default=defaults.lr, help="learning rate")
    parser.add_argument("--seed", type=int, default=defaults.seed, help="seed of initial weights, batch order and random draws")
    parser.add_argument("--image-size", type=int, default=defaults.image_size, help="network image side (divides the stored one)")
    parser.add_argument("--checkpoint-every", type=int, default=defaults.checkpoint_every, help="iterations between checkpoints")
    parser.add_argument("--max-minutes", type=positive_number, default=None,
                        help="stop (with a checkpoint) once the run has trained this many minutes of one core: the "
                        "process's CPU time (a paused or crowded run is not charged; N threads count N minutes a "
                        "minute), the earlier segments of a resumed run included")
    parser.add_argument("--limit-episodes", type=int, default=None, help="use only the first E training episodes")
    parser.add_argument("--val-episodes", type=int, default=0,
                        help="train episodes after the first E held out: their loss is logged at every checkpoint (train.csv)")
    add_threads(parser)
    parser.add_argument("--depth-clip", type=float, default=None, metavar="METRES",
                        help="the encoder reads depth clipped at METRES, as R2-Diff's does (r2diff train --depth-clip); "
                        "0: depth as rendered; default: 1.25 x the farthest camera depth the training motions reach")
    parser.add_argument("--resume", action="store_true", help="continue from RUN_DIR/checkpoint.pt")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def common_options(args: argparse.Namespace) -> dict:
    """The shared options of parsed arguments, as keyword arguments of an options dataclass."""
    from r2diff.baselines import BaselineOptions

    shared = {f.name for f in fields(BaselineOptions)} - {"progress"}
    return {name: getattr(args, name) for name in shared} | {"progress": not args.no_progress}


def add_rt1(p: argparse.ArgumentParser, d) -> None:
    p.add_argument("--bins", type=int, default=d.bins, help="bins per dimension over the normalised range [-1, 1]")
    p.add_argument("--width", type=int, default=d.width, help="ResNet-18 stem channels (the cells have 8x as many)")
    p.add_argument("--tokens", type=int, default=d.tokens, help="TokenLearner's tokens")
    p.add_argument("--layers", type=int, default=d.layers, help="transformer layers")
    p.add_argument("--heads", type=int, default=d.heads, help="attention heads")
    p.add_argument("--model-dim", type=int, default=d.model_dim, help="transformer width")
    p.add_argument("--waypoint-dim", type=int, default=d.waypoint_dim, help="per-waypoint code the logits are read from")


def check_rt1(opts) -> None:
    if opts.model_dim % opts.heads:
        raise InputError(f"--model-dim {opts.model_dim} must be divisible by --heads {opts.heads}")


def add_vinn(p: argparse.ArgumentParser, d) -> None:
    p.add_argument("--tau", type=float, default=d.tau, help="EMA decay of the target network")
    p.add_argument("--k", type=int, default=d.k, help="neighbours averaged per prediction (load can override it)")


def add_dmo_ebm(p: argparse.ArgumentParser, d) -> None:
    p.add_argument("--negatives", type=int, default=d.negatives,
                   help="negatives per image: the batch's other motions, the rest perturbed ground truths")
    p.add_argument("--refine-passes", type=int, default=d.refine_passes, help="DMO passes (unrolled in training)")
    p.add_argument("--candidates", type=int, default=d.candidates, help="lowest-energy training motions refined at inference")


def check_dmo_ebm(opts) -> None:
    for flag, value in (("--refine-passes", opts.refine_passes), ("--candidates", opts.candidates)):
        if value < 1:
            raise InputError(f"{flag} must be at least 1, got {value}")


def add_dp(p: argparse.ArgumentParser, d) -> None:
    p.add_argument("--weight-decay", type=float, default=d.weight_decay, help="AdamW weight decay")
    p.add_argument("--ema-decay", type=float, default=d.ema_decay, help="EMA decay of the weights that prediction uses")
    p.add_argument("--diffusion-steps", type=int, default=d.diffusion_steps, help="N, the diffusion steps of training and sampling")
    p.add_argument("--encoder-width", type=int, default=d.encoder_width, help="ResNet-18 stem channels (feature = 8x)")
    p.add_argument("--down-dims", type=int, nargs="+", default=list(d.down_dims), help="U-Net channels per level")
    p.add_argument("--kernel-size", type=int, default=d.kernel_size, help="U-Net temporal convolution kernel")
    p.add_argument("--n-groups", type=int, default=d.n_groups, help="U-Net GroupNorm groups")
    p.add_argument("--step-embed-dim", type=int, default=d.step_embed_dim, help="diffusion-step embedding size")


# kind -> (its options dataclass in r2diff.baselines.MODULES[kind], one-line help, description, its own options,
# the check of its options beyond their types).
KIND_COMMANDS = {
    "rt1": ("Rt1Options", add_rt1, check_rt1,
            "RT1 from scratch: the whole motion as k bins per dimension and waypoint, classified from the image",
            "Trains the paper's RT1 variant on the train split of DATASET: a ResNet-18-GN map of the RGB-D image, "
            "TokenLearner tokens, a transformer, and logits over k bins for every dimension of every waypoint, trained by "
            "cross-entropy; a prediction is the centre of each most likely bin. Writes RUN_DIR/checkpoint.pt, train.csv "
            "and baseline.json."),
    "vinn": ("VinnOptions", add_vinn, None,
             "VINN: BYOL-trained ResNet-18 features, k-nearest-neighbour motion regression",
             "Trains a ResNet-18 RGB-D encoder with BYOL on the train images of DATASET, then indexes the features of "
             "all train images with their normalised motions. A prediction is the softmax(-distance)-weighted mean of "
             "the motions of the k nearest train episodes. Writes RUN_DIR/checkpoint.pt, train.csv, index.pt and "
             "baseline.json."),
    "dmo-ebm": ("DmoEbmOptions", add_dmo_ebm, check_dmo_ebm,
                "DMO-EBM: an STE energy model ranks the training motions, a Deep Motion Optimizer refines the best",
                "Trains the DMO-EBM baseline on the train split of DATASET: an energy-based model over (image, motion) "
                "with STE features (cross-entropy against other training motions and perturbed ground truths) and a "
                "Deep Motion Optimizer that regresses a perturbed motion back to the ground truth in unrolled passes. A "
                "prediction refines the lowest-energy training motions and executes the lowest-energy result. Writes "
                "RUN_DIR/checkpoint.pt, train.csv and baseline.json."),
    "dp": ("DiffusionPolicyOptions", add_dp, None,
           "train the Diffusion-Policy-style baseline (ResNet-18-GN + conditional 1-D U-Net, cosine schedule)",
           "Trains the Diffusion-Policy-style baseline end to end on the train split of DATASET: a ResNet-18 with "
           "GroupNorm encodes the RGB-D image, a FiLM-conditioned 1-D temporal U-Net predicts the noise of the whole "
           "normalised motion under the squaredcos_cap_v2 schedule (MSE, AdamW, EMA weights). Writes "
           "RUN_DIR/checkpoint.pt, train.csv and baseline.json."),
}


def options_class(kind: str):
    from r2diff.baselines import MODULES

    return getattr(importlib.import_module(MODULES[kind]), KIND_COMMANDS[kind][0])


def options_from_args(args: argparse.Namespace):
    """The kind's options dataclass from parsed arguments: the common options and each of its own by name."""
    cls = options_class(args.kind)
    own = {f.name for f in fields(cls)} - set(common_options(args)) - {"data", "out"}
    values = {name: getattr(args, name) for name in own if hasattr(args, name)}
    return cls(**common_options(args), **{k: tuple(v) if isinstance(v, list) else v for k, v in values.items()})


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "baseline",
        help=summary("baseline"), formatter_class=HelpFormatter,
        description="Trains one of the learned baselines that `r2diff eval` compares R2-Diff with, on the train "
        "split of a dataset, into a run directory that `r2diff eval --<kind>-run` reads (e.g. --rt1-run).",
    )
    kinds = parser.add_subparsers(dest="kind", metavar="KIND", required=True)
    for kind, (_, add_own, _, text, description) in KIND_COMMANDS.items():
        d = options_class(kind)(data="", out="")
        p = kinds.add_parser(kind, help=text, description=description, formatter_class=HelpFormatter)
        add_common_arguments(p, d)
        add_own(p, d)
        p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from r2diff.baselines import MODULES
    from r2diff.data.storage import open_dataset
    from r2diff.errors import check_run_dir

    open_dataset(args.data).close()
    check_run_dir(args.out)
    opts = options_from_args(args)
    check = KIND_COMMANDS[args.kind][2]
    if check:
        check(opts)
    try:
        result = importlib.import_module(MODULES[args.kind]).train(opts)
    except (ValueError, FileNotFoundError, FloatingPointError) as err:
        raise InputError(f"{err}")
    val = "" if math.isnan(result.val_loss) else f", validation loss {result.val_loss:.5g}"
    pace = "" if math.isnan(result.seconds_per_iteration) else f", {result.seconds_per_iteration:.2f} s/iteration"
    print(f"{args.kind}: trained to iteration {result.iteration}, loss {result.last_loss:.5g}{val}{pace}; "
          f"run {Path(args.out)}")
    return 0
