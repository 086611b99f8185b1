"""`r2diff demo`: fresh Meta-World scenes, motions predicted by the C++ engine, executed open-loop."""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

from r2diff.commands import HelpFormatter, add_threads, summary
from r2diff.errors import InputError
from r2diff.model.model_file import read_metadata
from r2diff.commands.predict import open_predictor

# Seeds of the demo's scenes start here: far above the seeds `r2diff collect` gives its train and test
# splits (seed_base + 2k and + 2k + 1), so the scenes are new to the model.
FRESH_SEED_BASE = 10_000_000


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "demo",
        help=summary("demo"), formatter_class=HelpFormatter,
        description="Builds fresh seeded scenes of the model's task, renders each first frame, predicts a "
        "motion with the C++ engine (retrieve, noise to n, refine) and executes it open-loop in the simulator "
        "with the data toolchain's executor; prints the success rate and the engine's latency.",
    )
    parser.add_argument("--model", default="models/push-v3.safetensors", help="model file (default: %(default)s)")
    parser.add_argument("--episodes", type=int, default=20, help="scenes to run (default: %(default)s)")
    parser.add_argument("--seed", type=int, default=FRESH_SEED_BASE,
                        help="seed of the first scene; scene i uses seed + i (default: %(default)s)")
    parser.add_argument("--sampler", choices=["ddpm", "ddim"], default="ddpm",
                        help="reverse process: DDPM ancestral steps (the paper) or DDIM (default: %(default)s)")
    parser.add_argument("--ddim-steps", type=int, default=10, help="DDIM steps S (default: %(default)s)")
    parser.add_argument("--start-step", type=int, default=-1,
                        help="noising step n of the retrieved motion; -1 takes the file's (N/2) (default: %(default)s)")
    add_threads(parser)
    parser.add_argument("--noise-seed", type=int, default=0, help="seed of the engine's noise (default: %(default)s)")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    os.environ.setdefault("MUJOCO_GL", "egl")
    from tqdm import tqdm

    from r2diff.data import sim
    from r2diff.data.camera import Camera, render_rgbd
    from r2diff.data.executor import Executor

    if args.episodes < 1:
        raise InputError("--episodes must be at least 1")
    predictor = open_predictor(args.model, threads=args.threads, seed=args.noise_seed, start_step=args.start_step,
                               sampler=args.sampler, ddim_steps=args.ddim_steps)
    meta = read_metadata(args.model)
    task, camera_meta = meta["training"]["task"], meta["camera"]
    camera = Camera(predictor.camera_intrinsics, predictor.camera_extrinsics, predictor.stored_image_size,
                    predictor.stored_image_size)
    executor = Executor(task, camera_name=camera_meta["name"], image_size=predictor.stored_image_size,
                        motion_point=predictor.motion_point)
    print(f"r2diff demo: {task}, model {args.model} ({meta['config']['preset']} preset, J = {predictor.index_size}), "
          f"{args.sampler}{'' if args.sampler == 'ddpm' else f' {args.ddim_steps} steps'} from n = {predictor.start_step}, "
          f"{args.threads} threads")
    successes, latencies = 0, []
    bar = tqdm(range(args.episodes), unit="scene")
    for i in bar:
        rand_vec = sim.sample_rand_vec(executor.env, args.seed + i)
        sim.reset_to(executor.env, rand_vec)
        rgb, depth = render_rgbd(executor.env, camera_meta["name"])
        start = time.perf_counter()
        prediction = predictor.predict(rgb, depth)
        latencies.append((time.perf_counter() - start) * 1e3)
        result = executor.run(prediction["motion"][0], rand_vec, camera, duration=float(prediction["duration"][0]))
        successes += int(result.success)
        bar.set_postfix(success=f"{successes}/{i + 1}", latency_ms=f"{np.median(latencies):.0f}")
    executor.close()
    print(f"success {successes}/{args.episodes} = {100.0 * successes / args.episodes:.0f}%; engine latency median "
          f"{np.median(latencies):.1f} ms, p90 {np.percentile(latencies, 90):.1f} ms per prediction")
    return 0
