"""`r2diff eval`: predict a motion for every test start with each method, execute it, record success."""

from __future__ import annotations

import argparse
import os
import shlex
import sys

from r2diff.commands import HelpFormatter, add_threads, summary
from r2diff.baselines import KINDS
from r2diff.errors import InputError, check_output_path, engine_message
from r2diff.evaluation.methods import METHODS, TRAINING_IMAGE_RETRIEVALS, run_key

DEFAULT_METHODS = "replay,r2diff-ret,r2diff-rand,ste,mse,cheat,cheat-refine"


def register(subparsers: argparse._SubParsersAction) -> None:
    listing = "; ".join(f"{name}: {method.description}" for name, method in METHODS.items())
    p = subparsers.add_parser(
        "eval",
        help=summary("eval"),
        description="For every test start of DATASET: predict a motion from the stored first frame with each "
        "method, execute it open-loop with the data toolchain's executor, and record success, the task's final "
        "distance and the prediction latency. Results are written after each episode and resumed on restart. "
        f"Methods: {listing}.",
        formatter_class=HelpFormatter,
    )
    p.add_argument("--model", help="R2-Diff model file (r2diff export), for r2diff-*, ste, mse, cheat*")
    p.add_argument("--basic-model", help="Basic-diffusion model file (trained with --schedule linear), for basic-*")
    for kind in KINDS:
        p.add_argument(f"--{kind}-run", help=f"run directory of `r2diff baseline {kind}`, for the method {kind}")
    p.add_argument("--data", required=True, help="dataset HDF5 (r2diff collect); its test split is evaluated")
    p.add_argument("--methods", default=DEFAULT_METHODS, help="comma-separated methods")
    p.add_argument("--out", required=True, help="results JSON (resumed if it exists with the same settings)")
    p.add_argument("--engine", choices=["cpp", "torch"], default="cpp",
                   help="run R2-Diff / Basic diffusion through the C++ engine (bindings) or the PyTorch reference")
    p.add_argument("--episodes", type=int, default=None, help="evaluate the first E starts of the split (default: all)")
    p.add_argument("--split", choices=["test", "validation"], default="test",
                   help="test: the test starts (what is reported); validation: the train episodes after those the model "
                   "(--model, else --basic-model) trained on (train --val-episodes), for choosing recipes and settings "
                   "such as --start-step without the test starts")
    p.add_argument("--start-step", type=int, default=None,
                   help="noising step n of r2diff-ret and cheat-refine (default: the model file's N/2)")
    p.add_argument("--seed", type=int, default=0, help="seed of the injected noise (per episode and method)")
    p.add_argument("--sampler", choices=["ddpm", "ddim"], default="ddpm",
                   help="sampler of every R2-Diff / Basic-diffusion method: DDPM over every step, or DDIM (eta 0)")
    p.add_argument("--ddim-steps", type=int, default=10,
                   help="DDIM steps S (capped at the start step n of a refining method)")
    p.add_argument("--neighbours", type=int, default=5,
                   help="k of mse-mean, pixels-mean and their -refine methods: the retrieved training motions their start "
                        "averages")
    add_threads(p)
    p.add_argument("--overlays", default=None, help="directory for overlay PNGs of the first test episodes")
    p.add_argument("--overlay-count", type=int, default=3, help="test episodes with an overlay PNG")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import torch

    from r2diff.evaluation.harness import EvalSettings, evaluate
    from r2diff.evaluation.methods import MethodRunner, open_diffusion_model

    torch.set_num_threads(args.threads)
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    unknown = [m for m in methods if m not in METHODS]
    if unknown or not methods:
        raise InputError(f"unknown method(s) {', '.join(unknown) or '(none given)'}; known: {', '.join(METHODS)}")
    paths = {"model": args.model, "basic_model": args.basic_model,
             **{run_key(kind): getattr(args, run_key(kind)) for kind in KINDS}}
    needed = {key for m in methods for key in METHODS[m].model_keys}
    for key in sorted(needed):
        if not paths[key]:
            raise InputError(f"methods {', '.join(m for m in methods if key in METHODS[m].model_keys)} need --{key.replace('_', '-')}")
        if not os.path.exists(paths[key]):
            raise InputError(f"--{key.replace('_', '-')} {paths[key]} does not exist")
    if args.ddim_steps < 1:
        raise InputError(f"--ddim-steps must be at least 1, got {args.ddim_steps}")
    from r2diff.data.storage import open_dataset

    open_dataset(args.data).close()
    check_output_path(args.out, "results JSON", create_parents=True)
    if args.threads < 1:
        raise InputError(f"--threads must be at least 1, got {args.threads}")
    if args.neighbours < 1:
        raise InputError(f"--neighbours must be at least 1, got {args.neighbours}")
    models = {}
    for key in needed:
        if key in ("model", "basic_model"):
            try:
                models[key] = open_diffusion_model(paths[key], args.engine, args.threads)
            except (RuntimeError, ValueError) as err:  # the engine's EngineError is a RuntimeError
                raise InputError(f"--{key.replace('_', '-')} {engine_message(paths[key], err)}") from None
        else:
            from r2diff import baselines

            models[key] = baselines.load(paths[key])
    if args.start_step is not None and "model" in models and not 0 <= args.start_step <= models["model"].steps:
        raise InputError(f"--start-step {args.start_step} outside 0..N = {models['model'].steps} of {args.model}")
    for m in methods:
        refiner, source = METHODS[m].needs, METHODS[m].start_model
        if source and tuple(models[refiner].index_motions.shape[1:]) != tuple(models[source].index_motions.shape[1:]):
            raise InputError(f"method {m} refines the start of --{source.replace('_', '-')} with --{refiner.replace('_', '-')}, "
                             f"but their motions differ: {tuple(models[source].index_motions.shape[1:])} against "
                             f"{tuple(models[refiner].index_motions.shape[1:])} (waypoints, dimensions)")
    first_episode = 0
    if args.split == "validation":
        trained = models.get("model") or models.get("basic_model")
        try:
            if trained is not None:
                from r2diff.evaluation.methods import is_training_dataset

                if not is_training_dataset(trained.file, args.data):
                    raise ValueError(f"--split validation: {args.data} is not the model's training dataset (its first "
                                     f"train motions are not the index of {trained.path}): its validation episodes are "
                                     "those after the training episodes of the dataset the model trained on")
                first_episode = trained.file.validation_offset(trained.path)
            else:  # a learned baseline's run: baseline.json names the episodes it trained on
                from r2diff import baselines

                first_episode = baselines.trained_episodes(paths[sorted(needed)[0]])
        except ValueError as err:
            raise InputError(str(err)) from None
    settings = EvalSettings(data=os.path.abspath(args.data), methods=methods, engine=args.engine, episodes=args.episodes,
                            split=args.split, first_episode=first_episode, start_step=args.start_step, seed=args.seed,
                            sampler=args.sampler, ddim_steps=args.ddim_steps, neighbours=args.neighbours,
                            models={k: os.path.abspath(v) for k, v in paths.items() if k in needed})
    runner = MethodRunner(models, args.data, args.start_step, args.seed, args.sampler, args.ddim_steps, args.neighbours)
    if any(METHODS[m].start in TRAINING_IMAGE_RETRIEVALS for m in methods):
        try:  # the training images MSE and pixels-mean retrieval compare with: named before any episode runs
            runner.training_images(models["model"])
        except ValueError as err:
            raise InputError(f"{err}") from None
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    command = "r2diff " + " ".join(shlex.quote(a) for a in sys.argv[1:])
    try:
        results = evaluate(settings, runner, args.out, args.overlays, args.overlay_count, not args.no_progress, command)
    except (ValueError, FileNotFoundError) as err:
        raise InputError(f"{err}")
    print(f"{results['task']}: {results['methods'][methods[0]]['episodes']} {args.split} starts"
          f"{f' (train episodes from {first_episode})' if args.split == 'validation' else ''}, engine {args.engine}")
    for m in methods:
        r = results["methods"][m]
        print(f"  {m:13s} success {r['successes']:3d}/{r['episodes']} = {100 * r['success_rate']:5.1f}%  "
              f"at the last step {100 * r.get('final_success_rate', float('nan')):5.1f}%  "
              f"final distance {r['mean_final_distance']:.4f}  latency {r['latency_ms_median']:.1f} ms")
    return 0
