"""Prediction with the PyTorch denoiser: the reference the C++ engine must equal.

Retrieval (STE, MSE, the mean of the nearest pooled feature maps, Cheat), noising a motion to step n and refining it to 0 by DDPM or DDIM with S steps
(the steps are the Scheduler's), and rand mode (from pure noise at N). Every random draw can be passed in (`noise`), so a
prediction is reproduced exactly elsewhere; docs/model-format.md fixes the order of operations.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from r2diff.model.network import R2DiffNetwork
from r2diff.model.scheduler import SAMPLERS, Scheduler, timesteps
from r2diff.schedule import dimension_weights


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


@torch.no_grad()
def ste_distances(model: R2DiffNetwork, feature_map: torch.Tensor, motions: torch.Tensor, features: torch.Tensor,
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
def feature_maps(model: R2DiffNetwork, images: torch.Tensor, batch: int = 32) -> torch.Tensor:
    """Feature maps (B, C, S, S) of an image stack, encoded `batch` images at a time."""
    return torch.cat([model.encode(images[i : i + batch]) for i in range(0, len(images), batch)])


@torch.no_grad()
def index_features(model: R2DiffNetwork, images: torch.Tensor, motions: torch.Tensor, batch: int = 32) -> torch.Tensor:
    """STE features (J, T, C) of each training image along its own motion."""
    return torch.cat([model.ste(model.encode(images[i : i + batch]), motions[i : i + batch]) for i in range(0, len(images), batch)])


def feature_map_mse(maps: torch.Tensor, feature_map: torch.Tensor) -> torch.Tensor:
    """Mean squared difference of the query's whole feature map F to each of `maps` (B, C, S, S): the paper's MSE."""
    return ((maps - feature_map) ** 2).mean(dim=(1, 2, 3))


@torch.no_grad()
def mse_distances(model: R2DiffNetwork, feature_map: torch.Tensor, images: torch.Tensor, batch: int = 32) -> torch.Tensor:
    """MSE retrieval distances to each training image, encoded in batches."""
    return torch.cat([feature_map_mse(model.encode(images[i : i + batch]), feature_map) for i in range(0, len(images), batch)])


def cheat_distances(truth: torch.Tensor, motions: torch.Tensor, w_rot: float = 0.01, w_grasp: float = 0.0) -> torch.Tensor:
    """Weighted squared motion distance to the ground truth (evaluation only: needs the true motion)."""
    w = torch.from_numpy(dimension_weights(w_rot, w_grasp)).to(motions.dtype)
    return (((motions - truth) ** 2) * w).sum(dim=(1, 2))


RETRIEVAL_RULES = ("ste", "feature-map-mean")


@dataclass(frozen=True)
class RetrievalRule:
    """How a model file picks the motion it refines (docs/model-format.md, "retrieval"): "ste", the paper's
    nearest entry by STE distance, or "feature-map-mean", the mean motion of the `neighbours` entries whose
    feature maps, average-pooled over pool x pool windows, have the least mean squared difference to the
    query's."""

    name: str = "ste"
    neighbours: int = 1
    pool: int = 1

    def __post_init__(self):
        if self.name not in RETRIEVAL_RULES:
            raise ValueError(f"unknown retrieval rule {self.name!r}; use {' or '.join(RETRIEVAL_RULES)}")
        if self.neighbours < 1 or self.pool < 1:
            raise ValueError(f"retrieval needs neighbours >= 1 and pool >= 1, got {self.neighbours} and {self.pool}")
        if self.name == "ste" and (self.neighbours, self.pool) != (1, 1):
            raise ValueError("the STE rule refines one retrieved motion: neighbours and pool are 1")

    def metadata(self) -> dict:
        """The model file's retrieval fields of this rule."""
        if self.name == "ste":
            return {"rule": "ste"}
        return {"rule": self.name, "neighbours": self.neighbours, "pool": self.pool, "pooled_maps": "retrieval.pooled_maps"}


def pooled_maps(maps: torch.Tensor, pool: int) -> torch.Tensor:
    """Feature maps (B, C, S, S) averaged over pool x pool windows, channels-last (B, S/pool, S/pool, C) as the
    engine stores them."""
    if maps.shape[-1] % pool:
        raise ValueError(f"pool {pool} does not divide the feature map size {maps.shape[-1]}")
    return F.avg_pool2d(maps, pool).permute(0, 2, 3, 1).contiguous()


@torch.no_grad()
def index_pooled_maps(model: R2DiffNetwork, images: torch.Tensor, pool: int, batch: int = 32) -> torch.Tensor:
    """Pooled feature maps (J, P, P, C) of the training images: the feature-map-mean rule's index."""
    return torch.cat([pooled_maps(model.encode(images[i : i + batch]), pool) for i in range(0, len(images), batch)])


def mean_start(index_motions: torch.Tensor, pooled_index: torch.Tensor, feature_map: torch.Tensor,
               rule: RetrievalRule) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The feature-map-mean rule on one query's feature map (1, C, S, S): (start (1, T, 10), the neighbours
    best first, every entry's distance)."""
    distances = feature_map_mse(pooled_index, pooled_maps(feature_map, rule.pool))
    neighbours = top_k(distances, rule.neighbours)
    return index_motions[neighbours].mean(0, keepdim=True), neighbours, distances


@dataclass
class Prediction:
    motion: torch.Tensor  # (B, T, 10) normalised refined motions
    retrieved: torch.Tensor | None  # (B, T, 10) normalised start motions (None in rand mode)
    indices: torch.Tensor | None  # (k,) retrieval indices, best first (feature-map-mean: the neighbours)
    distances: torch.Tensor | None  # (J,) retrieval distances


@torch.no_grad()
def predict(model: R2DiffNetwork, image: torch.Tensor, scheduler: Scheduler, *, mode: str = "ste", n: int | None = None,
            index_motions: torch.Tensor | None = None, index_feats: torch.Tensor | None = None,
            index_images: torch.Tensor | None = None, index_pooled: torch.Tensor | None = None,
            rule: RetrievalRule | None = None, truth: torch.Tensor | None = None, k: int = 1,
            sampler: str = "ddpm", ddim_steps: int = 10, eta: float = 0.0, noise: torch.Tensor | None = None,
            generator: torch.Generator | None = None) -> Prediction:
    """One query image (1, 4, S, S) -> k refined motions, one per retrieved motion (best retrieval first).

    mode: "ste" | "mse" | "cheat" retrieve and refine from n (default N/2); "feature-map-mean" refines the
    mean of `rule`'s neighbours by pooled feature map (index_pooled, k = 1); "rand" starts from N(0, I) at
    step N. noise: (n + 1, k, T, 10) for DDPM (noise[0] noises the start, noise[j] the j-th step), or
    (1 + S, k, T, 10) for DDIM (noise[0], then one per step when eta > 0).
    """
    model.eval()
    feature_map = model.encode(image)
    t, d = model.cfg.motion_length, model.cfg.state_dim
    distances = indices = start = None
    if mode == "rand":
        n = scheduler.steps
        if k != 1:
            raise ValueError("rand mode draws one motion per call (k = 1)")
    else:
        n = scheduler.steps // 2 if n is None else n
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
        elif mode == "feature-map-mean":
            if index_pooled is None or rule is None or rule.name != mode:
                raise ValueError("feature-map-mean retrieval needs the pooled index maps and its rule")
            if k != 1:
                raise ValueError("feature-map-mean refines one start, the mean of its neighbours (k = 1)")
            start, indices, distances = mean_start(index_motions, index_pooled, feature_map, rule)
        elif mode == "cheat":
            if truth is None:
                raise ValueError("Cheat retrieval needs the ground-truth motion")
            distances = cheat_distances(truth.reshape(1, t, d), index_motions)
        else:
            raise ValueError(f"unknown prediction mode {mode!r}; use ste, mse, feature-map-mean, cheat or rand")
        if start is None:
            indices = top_k(distances, k)
            start = index_motions[indices]
    count = 1 if start is None else start.shape[0]
    if sampler not in SAMPLERS:
        raise ValueError(f"unknown sampler {sampler!r}; use ddpm or ddim")
    draws = n if sampler == "ddpm" else ddim_steps
    noise = _noise(noise, (1 + draws, count, t, d), generator, scheduler.dtype)
    out = noise_and_refine(model, feature_map, start, scheduler, n, noise, sampler, ddim_steps, eta)
    return Prediction(out, start, indices, distances)
