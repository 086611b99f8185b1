"""Prediction with the PyTorch denoiser: the reference the C++ engine must equal.

A retrieved start (model/retrieval.py) noised to step n and refined to 0 by DDPM or DDIM with S steps (the steps
are the Scheduler's), or rand mode (from pure noise at N). Every random draw can be passed in (`noise`), so a
prediction is reproduced exactly elsewhere; docs/model-format.md fixes the order of operations.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from r2diff.model.network import R2DiffNetwork
from r2diff.model.retrieval import Query, Retriever
from r2diff.model.scheduler import SAMPLERS, Scheduler, timesteps


def _noise(noise: torch.Tensor | None, shape: tuple, generator: torch.Generator | None, dtype: torch.dtype) -> torch.Tensor:
    if noise is None:
        return torch.randn(shape, generator=generator).to(dtype)
    if tuple(noise.shape) != tuple(shape):
        raise ValueError(f"injected noise must have shape {tuple(shape)}, got {tuple(noise.shape)}")
    return noise.to(dtype)


@torch.no_grad()
def refine(model: R2DiffNetwork, feature_map: torch.Tensor, x: torch.Tensor, scheduler: Scheduler, n: int,
           sampler: str = "ddpm", ddim_steps: int = 10, eta: float = 0.0, noise: torch.Tensor | None = None) -> torch.Tensor:
    """The reverse process from x at step n to 0 over timesteps(n, sampler, S), each result projected onto the
    model's motion basis. noise: one standard normal (B, T, 10) draw per step (shaped by the model's noise spectrum), (n, ...) for DDPM or (S, ...) for DDIM with eta > 0."""
    scheduler.check_step(n)
    taus = timesteps(n, sampler, ddim_steps if sampler == "ddim" else None)
    stochastic = sampler == "ddpm" or eta > 0
    if stochastic and (noise is None or noise.shape[0] < len(taus) - 1):
        raise ValueError(f"{sampler} from n = {n} needs noise with {len(taus) - 1} draws")
    for j, (t, prev) in enumerate(zip(taus[:-1], taus[1:])):
        out = model.model_output(feature_map, x, torch.full((x.shape[0],), t, dtype=torch.long))
        z = model.shape_noise(noise[j]) if stochastic else None
        x = model.project(scheduler.step(out, t, prev, x, z, sampler, eta))
    return x


@torch.no_grad()
def noise_and_refine(model: R2DiffNetwork, feature_map: torch.Tensor, start: torch.Tensor | None, scheduler: Scheduler, n: int,
                     noise: torch.Tensor, sampler: str = "ddpm", ddim_steps: int = 10, eta: float = 0.0,
                     correction_terms: int | None = None) -> torch.Tensor:
    """R2-Diff's refinement as the engine's Model::refine runs it: `start` (B, T, 10) noised to n with noise[0],
    then refined to 0 with noise[1:], and of the refined motion's correction to the start the first
    correction_terms DCT terms are kept (None: the config's, ModelConfig.correction_terms); start None (rand
    mode) begins at x = noise[0]. From a start with n = 0 the result is the start itself (retrieval only, not
    projected onto the motion basis)."""
    if start is not None and n == 0:
        return start.clone()
    z = model.shape_noise(noise[0])
    x = model.project(z if start is None else scheduler.add_noise(start, z, n))
    refined = refine(model, feature_map, x, scheduler, n, sampler, ddim_steps, eta, noise[1:])
    return refined if start is None else model.keep_correction(start, refined, correction_terms)


@dataclass
class Prediction:
    motion: torch.Tensor  # (B, T, 10) normalised refined motions
    retrieved: torch.Tensor | None  # (B, T, 10) normalised start motions (None in rand mode)
    indices: torch.Tensor | None  # (k,) retrieval indices, best first (feature-map-mean: the neighbours)
    distances: torch.Tensor | None  # (J,) retrieval distances


@torch.no_grad()
def predict(model: R2DiffNetwork, image: torch.Tensor, scheduler: Scheduler, retriever: Retriever | None, *,
            n: int | None = None, truth: torch.Tensor | None = None, sampler: str = "ddpm", ddim_steps: int = 10,
            eta: float = 0.0, noise: torch.Tensor | None = None, generator: torch.Generator | None = None) -> Prediction:
    """One query image (1, 4, S, S) -> its refined motions: one per start the retriever gives (best first), each
    noised to n (default N/2) and refined; retriever None: one motion from N(0, I) at step N (rand mode). truth
    (T, 10), normalised: the query's true motion, for Cheat retrieval. noise: (n + 1, starts, T, 10) for DDPM
    (noise[0] noises the start, noise[j] the j-th step), or (1 + S, starts, T, 10) for DDIM (noise[0], then one
    per step when eta > 0).
    """
    if sampler not in SAMPLERS:
        raise ValueError(f"unknown sampler {sampler!r}; use ddpm or ddim")
    model.eval()
    feature_map = model.encode(image)
    t, d = model.cfg.motion_length, model.cfg.state_dim
    retrieval = start = None
    if retriever is None:
        n = scheduler.steps
    else:
        n = scheduler.steps // 2 if n is None else n
        retrieval = retriever.retrieve(Query(feature_map, truth, image))
        start = retrieval.starts
    count = 1 if start is None else start.shape[0]
    draws = n if sampler == "ddpm" else ddim_steps
    noise = _noise(noise, (1 + draws, count, t, d), generator, scheduler.dtype)
    out = noise_and_refine(model, feature_map, start, scheduler, n, noise, sampler, ddim_steps, eta)
    return Prediction(out, start, None if retrieval is None else retrieval.indices,
                      None if retrieval is None else retrieval.distances)
