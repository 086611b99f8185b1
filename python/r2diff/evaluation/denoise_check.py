"""`r2diff denoise-check`: how well a model file's denoiser removes noise, without the simulator.

Two measurements on a dataset's test motions, each from the PyTorch reference with seeded noise:
- the noise-prediction error per band of steps n (mean |eps_theta - eps|, and the error of the clean motion
  it implies, x0_hat = (m_n - sqrt(1 - alpha_bar_n) eps_theta) / sqrt(alpha_bar_n), in normalised units);
- the round trip: the ground-truth motion noised to n and refined back to 0 by DDPM, i.e. R2-Diff with a
  perfect retrieval. Its hand-position error and roughness (metres, as `r2diff eval` records them) against
  the ground truth's own roughness show whether refining can only degrade a good motion at this training
  budget: a denoiser that has not learnt the small-noise steps leaves white per-state residuals.
"""

from __future__ import annotations

import argparse
import json

import numpy as np


def noise_bands(steps: int) -> list[tuple[int, int]]:
    """Contiguous bands (first, last) covering 1..N: up to N/10, N/4, N/2, 3N/4, N (the small-noise end first)."""
    edges = sorted({0, steps // 10, steps // 4, steps // 2, 3 * steps // 4, steps})
    return [(lo + 1, hi) for lo, hi in zip(edges[:-1], edges[1:])]


def check(model_path: str, data: str, episodes: int, start_steps: list[int] | None, seed: int) -> dict:
    import torch

    from r2diff.data import storage
    from r2diff.evaluation.harness import motion_errors
    from r2diff.model.data import read_split
    from r2diff.model.export import load_model_file
    from r2diff.model.predict import Coefficients, ddpm_refine, feature_maps, noise_to

    mf = load_model_file(model_path)
    model, coef = mf.model, Coefficients.from_schedule(mf.schedule)
    steps = coef.steps
    test = read_split(data, "test", model.cfg.image_size, episodes)
    if len(test.motions) == 0:
        raise ValueError(f"{data}: the test split is empty")
    if test.motions.shape[1:] != (model.cfg.motion_length, model.cfg.state_dim):
        raise ValueError(f"{data}: motions {test.motions.shape[1:]} do not match the model's "
                         f"({model.cfg.motion_length}, {model.cfg.state_dim})")
    camera = storage.read_camera(data)
    x0 = torch.from_numpy(mf.normaliser.normalise(test.motions)).to(torch.float32)
    count = len(x0)
    gen = torch.Generator().manual_seed(seed)
    result = {"model": model_path, "data": data, "episodes": count, "steps": steps,
              "alpha_bar_N": float(coef.alpha_bar[-1]), "bands": [], "round_trips": []}
    with torch.no_grad():
        maps = feature_maps(model, test.images, batch=8)
        for lo, hi in noise_bands(steps):
            n = torch.randint(lo, hi + 1, (count,), generator=gen)
            eps = torch.randn(x0.shape, generator=gen)
            a, b = coef.a[n][:, None, None], coef.b[n][:, None, None]
            xn = a * x0 + b * eps
            pred = model.predict_noise(maps, xn, n)
            x0_hat = (xn - b * pred) / a
            result["bands"].append({"steps": [lo, hi], "eps_abs_error": float((pred - eps).abs().mean()),
                                    "x0_abs_error": float((x0_hat - x0).abs().mean())})
        truth = [motion_errors(m, m, camera)["roughness"] for m in test.motions]
        result["truth_roughness_m"] = float(np.mean(truth))
        for n in start_steps if start_steps is not None else [steps // 4, steps // 2]:
            if not 0 < n <= steps:
                raise ValueError(f"start step {n} outside 1..N = {steps}")
            xn = noise_to(x0, n, coef, torch.randn(x0.shape, generator=gen))
            refined = ddpm_refine(model, maps, xn, n, coef, torch.randn((n, *x0.shape), generator=gen))
            motions = mf.normaliser.denormalise(refined.numpy().astype(np.float64))
            errors = [motion_errors(m, t, camera) for m, t in zip(motions, test.motions)]
            result["round_trips"].append({"start_step": n,
                                          "position_error_m": float(np.mean([e["position_error"] for e in errors])),
                                          "roughness_m": float(np.mean([e["roughness"] for e in errors]))})
    return result


def format_result(r: dict) -> str:
    lines = [f"{r['model']} on {r['episodes']} test motions of {r['data']} (N = {r['steps']}, alpha_bar_N = {r['alpha_bar_N']:.4g})",
             "noise prediction per band of steps (normalised units):"]
    for band in r["bands"]:
        lo, hi = band["steps"]
        lines.append(f"  n {lo:>5}..{hi:<5}  mean |eps error| {band['eps_abs_error']:.3f}   mean |x0_hat error| {band['x0_abs_error']:.4f}")
    lines.append(f"ground truth noised to n and refined by DDPM (ground-truth roughness {1000 * r['truth_roughness_m']:.2f} mm):")
    for trip in r["round_trips"]:
        lines.append(f"  n = {trip['start_step']:>5}: position error {1000 * trip['position_error_m']:.1f} mm, "
                     f"roughness {1000 * trip['roughness_m']:.2f} mm")
    return "\n".join(lines)


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "denoise-check",
        help="measure a model's noise-prediction error per step band and its refinement of ground-truth motions",
        description=__doc__.split("\n\n", 1)[1],
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("model", help="model file (r2diff export)")
    p.add_argument("--data", required=True, help="dataset HDF5 (r2diff collect); its first test motions are used")
    p.add_argument("--episodes", type=int, default=16, help="test motions to use")
    p.add_argument("--start-steps", default=None, help="comma-separated n of the round trips (default: N/4,N/2)")
    p.add_argument("--seed", type=int, default=0, help="seed of the noise")
    p.add_argument("--threads", type=int, default=1, help="torch threads")
    p.add_argument("--out", default=None, help="also write the figures as JSON here")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import torch

    torch.set_num_threads(args.threads)
    if args.episodes < 1:
        raise SystemExit("denoise-check: --episodes must be at least 1")
    try:
        starts = [int(s) for s in args.start_steps.split(",")] if args.start_steps else None
    except ValueError:
        raise SystemExit(f"denoise-check: --start-steps must be comma-separated integers, got {args.start_steps!r}")
    try:
        result = check(args.model, args.data, args.episodes, starts, args.seed)
    except (OSError, ValueError) as err:
        raise SystemExit(f"denoise-check: {err}")
    print(format_result(result))
    if args.out:
        with open(args.out, "w") as f:
            json.dump(result, f, indent=1)
    return 0
