"""`r2diff train`: train the R2-Diff denoiser on a dataset (single process, or under torchrun with DDP)."""

from __future__ import annotations

import argparse
import json
import math
import os
from dataclasses import fields

from r2diff.commands import HelpFormatter, add_threads, positive_number, summary
from r2diff.data.storage import open_dataset
from r2diff.errors import InputError, check_run_dir


def register(subparsers: argparse._SubParsersAction) -> None:
    from r2diff.model.config import PRESETS
    from r2diff.model.train import TrainOptions

    d = TrainOptions(data="", out="")
    p = subparsers.add_parser(
        "train",
        help=summary("train"),
        description="Trains the R2-Diff denoiser on the train split of DATASET and writes RUN_DIR/checkpoint.pt "
        "(weights, EMA weights, optimiser, RNG state, schedule, normaliser), train.csv, TensorBoard logs, "
        "run.json and loss.png. Multi-GPU / multi-node: launch under torchrun "
        "(`torchrun --nproc_per_node G -m r2diff.cli train ...`); each process takes batch/G samples.",
        formatter_class=HelpFormatter,
    )
    p.add_argument("--data", required=True, help="dataset HDF5 file (r2diff collect)")
    p.add_argument("--out", required=True, help="run directory for checkpoints and logs")
    p.add_argument("--preset", default=d.preset, choices=sorted(PRESETS),
                   help="architecture preset (docs/architecture.md): paper (the authors'), cpu (this machine's default), "
                   "mid (cpu's encoder, a d 64 x 4-layer transformer)")
    p.add_argument("--schedule", default=d.schedule, choices=["tuned", "linear", "cosine"],
                   help="DDPM schedule: R2-Diff's tuned one, or linear 1e-4..0.02 / squaredcos_cap_v2 for the baselines")
    p.add_argument("--iterations", type=int, default=d.iterations, help="total optimiser steps (the authors' MAX_ITER)")
    p.add_argument("--max-minutes", type=positive_number, default=d.max_minutes,
                   help="stop (with a checkpoint) once the run has trained this many minutes of wall clock, the earlier "
                   "segments of a resumed run included")
    p.add_argument("--batch-size", type=int, default=d.batch_size, help="global batch size (split over processes)")
    p.add_argument("--lr", type=float, default=d.lr, help="Adam learning rate")
    p.add_argument("--lr-schedule", default=d.lr_schedule, choices=["step", "cosine"],
                   help="step: the authors' StepLR (--lr-step, --lr-gamma); cosine: annealed from --lr to 0 over --iterations")
    p.add_argument("--lr-step", type=int, default=d.lr_step, help="StepLR period in iterations")
    p.add_argument("--lr-gamma", type=float, default=d.lr_gamma, help="StepLR factor per period")
    p.add_argument("--loss", default=d.loss, choices=["l1", "l2"], help="l1: sum of per-group mean |error| (authors' code); l2: MSE (paper)")
    p.add_argument("--snr-gamma", type=float, default=d.snr_gamma,
                   help="weigh each step's loss by min-SNR-gamma (e.g. 5); default: every step weighs 1 (the paper)")
    p.add_argument("--prediction-type", default=None, choices=["epsilon", "sample", "v_prediction"],
                   help="what the network outputs: the noise (the paper, the presets' default), the clean motion or v")
    p.add_argument("--motion-basis", type=int, default=None,
                   help="K > 0: diffuse within K smooth functions over the T states (--motion-basis-kind), so refinement "
                   "cannot leave per-state noise (docs/architecture.md); 0: the T raw states (the paper); default: the "
                   "preset's (24 for cpu, 0 for paper)")
    p.add_argument("--motion-basis-kind", default=None, choices=["dct", "bspline"],
                   help="the functions of --motion-basis: dct, the first K DCT-II vectors; bspline, K clamped uniform "
                   "cubic B-splines, orthonormalised, which follow a demonstration without the cut cosine series' "
                   "ringing (docs/architecture.md); default: the preset's (dct)")
    p.add_argument("--motion-conv", dest="motion_conv_kernel", type=int, default=None, metavar="K",
                   help="K > 0 (odd): add a 1-D convolution of kernel K over neighbouring states of the noisy motion to "
                   "the per-state motion MLP, so per-state noise stands out against its neighbours "
                   "(docs/architecture.md); 0: the per-state MLP alone (the paper, the presets' default)")
    p.add_argument("--center-image", action=argparse.BooleanOptionalAction, default=None,
                   help="subtract the training images' per-pixel mean before the encoder, so that it sees what differs "
                   "between scenes (docs/architecture.md; default: the preset's, on for cpu)")
    p.add_argument("--rgb-only", dest="in_channels", action="store_const", const=3, default=None,
                   help="an RGB-only model: the encoder reads no depth (a dataset without depth trains one anyway)")
    p.add_argument("--depth-clip", type=float, default=None, metavar="METRES",
                   help="an RGB-D model reads depth clipped at METRES, so a far background (a simulator's far plane) "
                   "does not drown the workspace; 0: depth as rendered; default: 1.25 x the farthest camera depth the "
                   "training motions reach")
    p.add_argument("--ema-decay", type=float, default=d.ema_decay, help="EMA decay of the exported weights")
    p.add_argument("--seed", type=int, default=d.seed, help="seed of initial weights, batch order and noise")
    p.add_argument("--diffusion-steps", type=int, default=d.diffusion_steps, help="N, the number of diffusion steps")
    p.add_argument("--rank", type=int, default=d.rank, help="tuned schedule: k-th nearest neighbour")
    p.add_argument("--noise-spectrum", default=d.noise_spectrum, choices=["flat", "neighbours"],
                   help="noise per term of the motion basis: flat, the same in every term (the default); neighbours, "
                   "each term's scaled as the nearest-neighbour differences the schedule is tuned on spread over the "
                   "terms, so slow terms get the noise and fast ones little (docs/architecture.md)")
    p.add_argument("--spectrum-floor", type=float, default=d.spectrum_floor,
                   help="with --noise-spectrum neighbours: the smallest scale of a term, in (0, 1]; higher keeps more "
                   "noise (and so more refinement) in the fast terms")
    p.add_argument("--formula", default=d.formula, choices=["paper", "code"], help="tuned schedule: target formula")
    p.add_argument("--statistic", default=d.statistic, choices=["max", "mean", "median", "mean+2std"], help="tuned schedule: statistic over motions")
    p.add_argument("--sigma", type=float, default=d.sigma, help="tuned schedule: sigma of the code formula")
    p.add_argument("--w-rot", type=float, default=d.w_rot, help="tuned schedule: rotation weight w_r")
    p.add_argument("--w-grasp", type=float, default=d.w_grasp, help="tuned schedule: grasp weight w_g")
    p.add_argument("--beta0", type=float, default=d.beta0, help="tuned schedule: beta_0 of beta_n = beta_0 + gamma n")
    p.add_argument("--lower-beta0", action="store_true", help="tuned schedule: lower beta_0 (reported) when no schedule reaches the target")
    p.add_argument("--checkpoint-every", type=int, default=d.checkpoint_every, help="iterations between checkpoints (and test losses)")
    p.add_argument("--log-every", type=int, default=d.log_every, help="iterations between CSV / TensorBoard rows")
    p.add_argument("--limit-episodes", type=int, default=d.limit_episodes, help="use only the first E training episodes")
    p.add_argument("--val-episodes", type=int, default=d.val_episodes,
                   help="hold out the V train episodes after the first E as validation (logged loss, denoise-check); "
                   "0: log the loss on the first 64 test motions")
    p.add_argument("--model-config", default="{}", help='JSON object of ModelConfig overrides, e.g. \'{"num_layers": 2}\'')
    add_threads(p)
    p.add_argument("--resume", action="store_true", help="continue from RUN_DIR/checkpoint.pt")
    p.add_argument("--compile", action="store_true",
                   help="run the network under torch.compile (faster iterations after minutes of compilation at the start; "
                   "needs a C++ compiler; a resumed run may switch it on or off)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def options_from_args(args: argparse.Namespace, model_overrides: dict):
    """TrainOptions of parsed arguments: every field is the option of its name (defaults come from the
    dataclass in register), so a new field needs only its add_argument line."""
    from r2diff.model.train import TrainOptions

    named = {f.name for f in fields(TrainOptions)} - {"progress", "model_overrides"}
    return TrainOptions(**{name: getattr(args, name) for name in named}, progress=not args.no_progress,
                        model_overrides=model_overrides)


# Options that set a ModelConfig field of their name (None: the preset's; depth_clip's: model/train.py's rule).
MODEL_OPTIONS = ("prediction_type", "motion_basis", "motion_basis_kind", "motion_conv_kernel", "center_image", "in_channels",
                 "depth_clip")


def model_overrides_from_args(args: argparse.Namespace) -> dict:
    """ModelConfig overrides: --model-config's JSON object, then each of MODEL_OPTIONS that is given."""
    try:
        overrides = json.loads(args.model_config)
    except json.JSONDecodeError as err:
        raise InputError(f"--model-config is not a JSON object: {err}") from None
    if not isinstance(overrides, dict):
        raise InputError("--model-config must be a JSON object")
    for key in MODEL_OPTIONS:
        if getattr(args, key) is not None:
            overrides[key] = getattr(args, key)
    from r2diff.model.config import ModelConfig, preset

    unknown = sorted(set(overrides) - {f.name for f in fields(ModelConfig)})
    if unknown:
        raise InputError(f"--model-config: unknown ModelConfig fields {unknown} (docs/architecture.md lists them)")
    try:  # a bad value is named before the run directory is made (the dataset's T is checked again in train)
        preset(args.preset, **overrides)
    except (ValueError, TypeError) as err:
        raise InputError(str(err)) from None
    return overrides


def run(args: argparse.Namespace) -> int:
    import torch
    import torch.distributed as dist

    from r2diff.model.train import plot_losses, train
    from r2diff.model.train_log import LOG_CSV

    if args.threads:
        torch.set_num_threads(args.threads)
    overrides = model_overrides_from_args(args)
    open_dataset(args.data).close()  # a bad dataset is named before the run directory is made
    check_run_dir(args.out)
    opts = options_from_args(args, overrides)
    distributed = int(os.environ.get("WORLD_SIZE", "1")) > 1
    if distributed:
        dist.init_process_group("nccl" if torch.cuda.is_available() else "gloo")
        if torch.cuda.is_available():
            torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", 0)))
    try:
        result = train(opts)
    except (ValueError, FileNotFoundError) as err:
        raise InputError(str(err)) from None
    finally:
        if distributed:
            dist.destroy_process_group()
    if not distributed or int(os.environ.get("RANK", "0")) == 0:
        csv_path = os.path.join(args.out, LOG_CSV)
        if os.path.exists(csv_path):
            plot_losses(csv_path, os.path.join(args.out, "loss.png"), f"{os.path.basename(args.data)}, preset {args.preset}, {args.schedule} schedule")
        checkpoint = os.path.join(args.out, "checkpoint.pt")
        if math.isnan(result.samples_per_s):  # a resumed run that had already reached --iterations
            print(f"already trained to iteration {result.iteration}, nothing to do; checkpoint {checkpoint}")
        else:
            print(f"trained to iteration {result.iteration}: loss {result.last_loss:.5g}, {result.samples_per_s:.1f} "
                  f"samples/s, {result.wall_s:.0f} s; checkpoint {checkpoint}")
    return 0
