"""Prediction with the PyTorch denoiser: the reference the C++ engine must equal.

Retrieval (STE, MSE, Cheat), noising a motion to step n, DDPM ancestral refinement n -> 0, rand mode
(from pure noise at N) and a DDIM sampler with S steps. Every random draw can be passed in (`noise`), so a
prediction is reproduced exactly elsewhere; docs/model-format.md fixes the order of operations.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from r2diff.model.denoiser import Denoiser
from r2diff.schedule import Schedule, dimension_weights


@dataclass(frozen=True)
class Coefficients:
    """Per-step factors (index n = 0..N), derived in float64 from the schedule and rounded once to the dtype."""

    a: torch.Tensor  # sqrt(alpha_bar_n)
    b: torch.Tensor  # sqrt(1 - alpha_bar_n)
    c: torch.Tensor  # 1 / sqrt(alpha_n)
    e: torch.Tensor  # beta_n / sqrt(1 - alpha_bar_n)
    s: torch.Tensor  # posterior std sqrt(beta_tilde_n)
    alpha_bar: np.ndarray  # float64, for DDIM's derived factors

    @classmethod
    def from_schedule(cls, schedule: Schedule, dtype: torch.dtype = torch.float32) -> "Coefficients":
        def cast(x):
            return torch.from_numpy(np.asarray(x, dtype=np.float64)).to(dtype)

        return cls(
            a=cast(schedule.sqrt_alpha_bars),
            b=cast(schedule.sqrt_one_minus_alpha_bars),
            c=cast(schedule.sqrt_recip_alphas),
            e=cast(schedule.eps_coefs),
            s=cast(np.sqrt(schedule.posterior_variances)),
            alpha_bar=np.asarray(schedule.alpha_bars, dtype=np.float64),
        )

    @property
    def steps(self) -> int:
        return len(self.a) - 1


def _check_step(n: int, coef: Coefficients) -> None:
    if not 0 <= n <= coef.steps:
        raise ValueError(f"noise step n = {n} outside 0..N = {coef.steps}")


def _noise(noise: torch.Tensor | None, shape: tuple, generator: torch.Generator | None, dtype: torch.dtype) -> torch.Tensor:
    if noise is None:
        return torch.randn(shape, generator=generator).to(dtype)
    if tuple(noise.shape) != tuple(shape):
        raise ValueError(f"injected noise must have shape {tuple(shape)}, got {tuple(noise.shape)}")
    return noise.to(dtype)


def noise_to(motion: torch.Tensor, n: int, coef: Coefficients, eps: torch.Tensor) -> torch.Tensor:
    """m_n = sqrt(alpha_bar_n) m_0 + sqrt(1 - alpha_bar_n) eps (the forward process in one jump)."""
    _check_step(n, coef)
    return coef.a[n] * motion + coef.b[n] * eps


@torch.no_grad()
def ddpm_refine(model: Denoiser, feature_map: torch.Tensor, x: torch.Tensor, n: int, coef: Coefficients,
                noise: torch.Tensor) -> torch.Tensor:
    """Ancestral steps k = n..1: x <- c_k (x - e_k eps_theta(x, k)) + s_k noise[n - k]; noise (n, B, T, 10)."""
    _check_step(n, coef)
    for j, k in enumerate(range(n, 0, -1)):
        steps = torch.full((x.shape[0],), k, dtype=torch.long)
        eps = model.predict_noise(feature_map, x, steps)
        x = coef.c[k] * (x - coef.e[k] * eps) + coef.s[k] * noise[j]
    return x


def ddim_timesteps(n: int, sampling_steps: int) -> list[int]:
    """S + 1 strictly decreasing steps from n to 0, evenly spaced (rounded): n = tau_S > ... > tau_0 = 0."""
    if sampling_steps < 1 or sampling_steps > n:
        raise ValueError(f"DDIM needs 1 <= S <= n, got S = {sampling_steps}, n = {n}")
    taus = np.round(np.linspace(n, 0, sampling_steps + 1)).astype(int)
    return [int(t) for t in taus]


@torch.no_grad()
def ddim_refine(model: Denoiser, feature_map: torch.Tensor, x: torch.Tensor, n: int, sampling_steps: int,
                coef: Coefficients, eta: float = 0.0, noise: torch.Tensor | None = None) -> torch.Tensor:
    """DDIM (Song et al.) from step n to 0 in S steps; with eta > 0, `noise` is (S, B, T, 10)."""
    _check_step(n, coef)
    taus = ddim_timesteps(n, sampling_steps)
    if eta > 0 and noise is None:
        raise ValueError("DDIM with eta > 0 needs noise (S, B, T, 10)")
    for j, (t, prev) in enumerate(zip(taus[:-1], taus[1:])):
        ab_t, ab_prev = coef.alpha_bar[t], coef.alpha_bar[prev]
        sigma = eta * np.sqrt((1 - ab_prev) / (1 - ab_t) * (1 - ab_t / ab_prev))
        steps = torch.full((x.shape[0],), t, dtype=torch.long)
        eps = model.predict_noise(feature_map, x, steps)
        x0 = (x - float(np.sqrt(1 - ab_t)) * eps) / float(np.sqrt(ab_t))
        x = float(np.sqrt(ab_prev)) * x0 + float(np.sqrt(max(1 - ab_prev - sigma**2, 0.0))) * eps
        if eta > 0:
            x = x + float(sigma) * noise[j]
    return x


@torch.no_grad()
def ste_distances(model: Denoiser, feature_map: torch.Tensor, motions: torch.Tensor, features: torch.Tensor,
                  chunk: int = 256) -> torch.Tensor:
    """d_i = || features[i] - STE(F, motions[i]) || over (T, C) for every index entry; F is (1, C, S, S)."""
    if feature_map.shape[0] != 1:
        raise ValueError("ste_distances takes the feature map of one query image")
    out = []
    for start in range(0, motions.shape[0], chunk):
        sampled = model.ste(feature_map, motions[start : start + chunk])
        out.append(torch.linalg.vector_norm(features[start : start + chunk] - sampled, dim=(1, 2)))
    return torch.cat(out)


def top_k(distances: torch.Tensor, k: int) -> torch.Tensor:
    """The k smallest distances' indices in increasing order, ties to the lower index."""
    if not 1 <= k <= distances.numel():
        raise ValueError(f"top-k needs 1 <= k <= {distances.numel()}, got {k}")
    return torch.sort(distances, stable=True).indices[:k]


@torch.no_grad()
def feature_maps(model: Denoiser, images: torch.Tensor, batch: int = 32) -> torch.Tensor:
    """Feature maps (B, C, S, S) of an image stack, encoded `batch` images at a time."""
    return torch.cat([model.encode(images[i : i + batch]) for i in range(0, len(images), batch)])


@torch.no_grad()
def index_features(model: Denoiser, images: torch.Tensor, motions: torch.Tensor, batch: int = 32) -> torch.Tensor:
    """STE features (J, T, C) of each training image along its own motion."""
    return torch.cat([model.ste(model.encode(images[i : i + batch]), motions[i : i + batch]) for i in range(0, len(images), batch)])


def feature_map_mse(maps: torch.Tensor, feature_map: torch.Tensor) -> torch.Tensor:
    """Mean squared difference of the query's whole feature map F to each of `maps` (B, C, S, S): the paper's MSE."""
    return ((maps - feature_map) ** 2).mean(dim=(1, 2, 3))


@torch.no_grad()
def mse_distances(model: Denoiser, feature_map: torch.Tensor, images: torch.Tensor, batch: int = 32) -> torch.Tensor:
    """MSE retrieval distances to each training image, encoded in batches."""
    return torch.cat([feature_map_mse(model.encode(images[i : i + batch]), feature_map) for i in range(0, len(images), batch)])


def cheat_distances(truth: torch.Tensor, motions: torch.Tensor, w_rot: float = 0.01, w_grasp: float = 0.0) -> torch.Tensor:
    """Weighted squared motion distance to the ground truth (evaluation only: needs the true motion)."""
    w = torch.from_numpy(dimension_weights(w_rot, w_grasp)).to(motions.dtype)
    return (((motions - truth) ** 2) * w).sum(dim=(1, 2))


@dataclass
class Prediction:
    motion: torch.Tensor  # (B, T, 10) normalised refined motions
    retrieved: torch.Tensor | None  # (B, T, 10) normalised start motions (None in rand mode)
    indices: torch.Tensor | None  # (k,) retrieval indices, best first
    distances: torch.Tensor | None  # (J,) retrieval distances


@torch.no_grad()
def predict(model: Denoiser, image: torch.Tensor, coef: Coefficients, *, mode: str = "ste", n: int | None = None,
            index_motions: torch.Tensor | None = None, index_feats: torch.Tensor | None = None,
            index_images: torch.Tensor | None = None, truth: torch.Tensor | None = None, k: int = 1,
            sampler: str = "ddpm", ddim_steps: int = 10, eta: float = 0.0, noise: torch.Tensor | None = None,
            generator: torch.Generator | None = None) -> Prediction:
    """One query image (1, 4, S, S) -> k refined motions, one per retrieved motion (best retrieval first).

    mode: "ste" | "mse" | "cheat" retrieve and refine from n (default N/2); "rand" starts from N(0, I) at
    step N. noise: (n + 1, k, T, 10) for DDPM (noise[0] noises the start, noise[j] the j-th step), or
    (1 + S, k, T, 10) for DDIM (noise[0], then one per step when eta > 0).
    """
    model.eval()
    feature_map = model.encode(image)
    t, d = model.cfg.motion_length, model.cfg.state_dim
    distances = indices = start = None
    if mode == "rand":
        n = coef.steps
        if k != 1:
            raise ValueError("rand mode draws one motion per call (k = 1)")
    else:
        n = coef.steps // 2 if n is None else n
        if index_motions is None:
            raise ValueError(f"{mode} retrieval needs the index motions")
        if mode == "ste":
            if index_feats is None:
                raise ValueError("STE retrieval needs the index features")
            distances = ste_distances(model, feature_map, index_motions, index_feats)
        elif mode == "mse":
            if index_images is None:
                raise ValueError("MSE retrieval needs the training images")
            distances = mse_distances(model, feature_map, index_images)
        elif mode == "cheat":
            if truth is None:
                raise ValueError("Cheat retrieval needs the ground-truth motion")
            distances = cheat_distances(truth.reshape(1, t, d), index_motions)
        else:
            raise ValueError(f"unknown prediction mode {mode!r}; use ste, mse, cheat or rand")
        indices = top_k(distances, k)
        start = index_motions[indices]
    count = 1 if start is None else start.shape[0]
    if sampler == "ddpm":
        noise = _noise(noise, (n + 1, count, t, d), generator, coef.a.dtype)
    elif sampler == "ddim":
        noise = _noise(noise, (1 + ddim_steps, count, t, d), generator, coef.a.dtype)
    else:
        raise ValueError(f"unknown sampler {sampler!r}; use ddpm or ddim")
    x = noise[0] if start is None else noise_to(start, n, coef, noise[0])
    if sampler == "ddpm":
        out = ddpm_refine(model, feature_map, x, n, coef, noise[1:])
    else:
        out = ddim_refine(model, feature_map, x, n, ddim_steps, coef, eta, noise[1:])
    return Prediction(out, start, indices, distances)
