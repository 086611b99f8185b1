"""The DMO-EBM baseline (Oba et al. 2023): an energy-based model with the STE module ranks the training motions
for the image, and the Deep Motion Optimizer (DMO) refines the best ones by regression.

Facts of the authors' code (Obat2343/DMOEBM: pycode/model/total_model.py, main/Transformer_EBM.py,
main/Train_iterative_DMO.py and their configs; Obat2343/READ: pycode/DMOEBM) and where this CPU-sized version
departs from them:

- One network family for both models: a U-Net image encoder with a full-resolution feature map, STE features
  sampled bilinearly along the motion's (u, v) (grid_sample, align_corners=True), a per-waypoint motion MLP of
  the state and its time, the two concatenated and mixed by an MLP, then a transformer over the waypoints (no
  position encoding: time is an input). The authors' sizes are R2-Diff's paper preset (ConvNeXt-T U-Net at
  256 px, 128-d features, 4 blocks of 4 heads); here R2-Diff's cpu preset (64 px centred images, dims 8..64,
  32-d features, 2 layers of 4 heads, ff 128), so the STE models compared are the same size.
- EBM: the waypoint tokens' mean -> MLP -> one energy. Trained as the authors' by cross-entropy over -energy of
  one positive and its negatives (their 63: 31 other training motions of the batch, 32 ground truths perturbed
  by a motion VAE with noise std 2). Here 31 negatives per image: the other 15 motions of a batch of 16, and 16
  ground truths perturbed by smooth noise (the first SMOOTH_TERMS DCT terms, per-state RMS drawn uniformly up to
  PERTURBATION): no VAE, which would be a third model to train.
- DMO: the same body with a per-waypoint head that adds a correction to its input motion (the grasp clamped to
  the normalised [-1, 1]). Trained as the authors' from perturbed ground truths (theirs: VAE posterior samples;
  here the smooth noise above), 5 unrolled passes, the loss the mean over passes of 10 MSE(uv) + MSE(z) +
  MSE(rotation) + MSE(grasp) against the ground truth (the rotation on its 6-D form: it is constant within a
  task). The two models train side by side, one step of each per iteration (Adam 1e-4 as the authors', with a
  cosine annealing to 0 over the run; batch 16 each).
- Inference, the authors' DMO_keep: the EBM scores every training motion; the DMO refines the 8 of lowest
  energy 5 times each; all 8 x 6 candidates are scored again and the lowest energy is executed, over the
  duration of the training motion it was refined from.

The run directory holds checkpoint.pt (both models, their optimisers, the batch order and noise state),
train.csv and baseline.json.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from r2diff.baselines import (RUN_INFO, BaselineOptions, Prediction)
from r2diff.baselines.fit import depth_clip_for, fit, resumed_checkpoint, validation_split
from r2diff.model import data as data_io
from r2diff.model.config import ModelConfig, preset
from r2diff.model.encoder import Decoder, Encoder
from r2diff.model.motion_basis import motion_basis
from r2diff.model.network import TransformerLayer
from r2diff.model.ste import grid_transform, sample_features
from r2diff.model.train import BatchOrder, atomic_save
from r2diff.schedule import STATE_DIM, Normaliser

KIND = "dmo-ebm"
CHECKPOINT = "checkpoint.pt"
SMOOTH_TERMS = 8  # DCT terms of the perturbations: smooth offsets of the whole motion, as a retrieval error is
PERTURBATION = 0.2  # largest per-state RMS of a perturbation, in normalised units (10 % of each dimension's range)
# The DMO loss weights per state group: 10 on (u, v), as the authors'.
LOSS_GROUPS = ((slice(0, 2), 10.0), (slice(2, 3), 1.0), (slice(3, 9), 1.0), (slice(9, 10), 1.0))
RESUME_KEYS = ("batch_size", "lr", "seed", "image_size", "limit_episodes", "iterations", "negatives", "refine_passes")


@dataclass
class DmoEbmOptions(BaselineOptions):
    iterations: int = 2000
    batch_size: int = 16
    lr: float = 1e-4
    negatives: int = 31  # per image: batch_size - 1 other training motions, the rest perturbed ground truths
    refine_passes: int = 5  # DMO passes unrolled in training and applied at inference
    candidates: int = 8  # lowest-energy training motions the DMO refines at inference


# --------------------------------------------------------------------------------------------------
# Networks
# --------------------------------------------------------------------------------------------------


class MotionBody(nn.Module):
    """Image (B, 4, S, S) and K motions per image (B, K, T, 10) -> waypoint tokens (B, K, T, d)."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        d = cfg.feature_dim
        self.cfg = cfg
        self.enc, self.dec = Encoder(cfg), Decoder(cfg)
        self.register_buffer("image_mean", torch.zeros(cfg.in_channels, cfg.image_size, cfg.image_size))
        self.register_buffer("grid_scale", torch.ones(2))
        self.register_buffer("grid_offset", torch.zeros(2))
        self.motion_embed = nn.Sequential(nn.Linear(STATE_DIM + 1, d), nn.GELU(), nn.Linear(d, 2 * d), nn.GELU(), nn.Linear(2 * d, d))
        self.mix = nn.Sequential(nn.Linear(2 * d, 2 * d), nn.GELU(), nn.Linear(2 * d, d))
        self.layers = nn.ModuleList(TransformerLayer(d, cfg.num_heads, cfg.ff_dim, cfg.transformer_norm_eps)
                                    for _ in range(cfg.num_layers))

    def features(self, image: torch.Tensor) -> torch.Tensor:
        """The image's full-resolution feature map (B, d, S, S), computed once for all its motions."""
        return self.dec(self.enc(data_io.clip_depth(image, self.cfg.depth_clip) - self.image_mean))

    def tokens(self, feature_map: torch.Tensor, motions: torch.Tensor) -> torch.Tensor:
        b, k, t, _ = motions.shape
        grid = (motions[..., 0:2] * self.grid_scale + self.grid_offset).reshape(b, k * t, 2)
        ste = sample_features(feature_map, grid)
        time = torch.linspace(-1, 1, t, dtype=motions.dtype).expand(b, k, t)[..., None]
        x = self.mix(torch.cat([ste.reshape(b, k, t, -1), self.motion_embed(torch.cat([motions, time], dim=-1))], dim=-1))
        x = x.reshape(b * k, t, -1)
        for layer in self.layers:
            x = layer(x)
        return x.reshape(b, k, t, -1)


class EnergyModel(nn.Module):
    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        d = cfg.feature_dim
        self.body = MotionBody(cfg)
        self.head = nn.Sequential(nn.Linear(d, d), nn.GELU(), nn.Linear(d, d // 2), nn.GELU(), nn.Linear(d // 2, 1))

    def energies(self, coarse: torch.Tensor, motions: torch.Tensor) -> torch.Tensor:
        """(B, K) energies of K motions per image; lower is more likely."""
        return self.head(self.body.tokens(coarse, motions).mean(dim=2))[..., 0]


class MotionOptimizer(nn.Module):
    """The DMO: motions (B, K, T, 10) -> the same motions corrected, by one regression pass."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        d = cfg.feature_dim
        self.body = MotionBody(cfg)
        self.head = nn.Sequential(nn.Linear(d, d), nn.GELU(), nn.Linear(d, d), nn.GELU(), nn.Linear(d, STATE_DIM))
        nn.init.zeros_(self.head[-1].weight)  # starts as the identity: a pass first leaves the motion as it is
        nn.init.zeros_(self.head[-1].bias)

    def refine(self, coarse: torch.Tensor, motions: torch.Tensor) -> torch.Tensor:
        out = motions + self.head(self.body.tokens(coarse, motions))
        return torch.cat([out[..., :9], out[..., 9:].clamp(-1, 1)], dim=-1)


def dmo_loss(passes: list[torch.Tensor], truth: torch.Tensor) -> torch.Tensor:
    """Mean over the unrolled passes of the group-weighted MSE to the ground truth (B, 1, T, 10)."""
    return sum(sum(w * F.mse_loss(p[..., g], truth.expand_as(p)[..., g]) for g, w in LOSS_GROUPS) for p in passes) / len(passes)


def perturb(motions: torch.Tensor, count: int, gen: torch.Generator) -> torch.Tensor:
    """(B, T, 10) -> (B, count, T, 10): each motion plus smooth noise of the first SMOOTH_TERMS DCT terms, its per-state
    RMS drawn uniformly in [0, PERTURBATION] per copy."""
    b, t, d = motions.shape
    basis = torch.from_numpy(motion_basis("dct", t, min(SMOOTH_TERMS, t))).to(motions.dtype)  # (T, K) orthonormal
    coeffs = torch.randn((b, count, basis.shape[1], d), generator=gen, dtype=motions.dtype)
    rms = PERTURBATION * torch.rand((b, count, 1, 1), generator=gen, dtype=motions.dtype)
    noise = torch.einsum("tk,bnkd->bntd", basis, coeffs) * rms * math.sqrt(t / basis.shape[1])
    return motions[:, None] + noise


def candidate_batch(motions: torch.Tensor, idx: torch.Tensor, negatives: int, gen: torch.Generator) -> torch.Tensor:
    """Per image of the batch: its motion first, then the batch's other motions, then perturbed copies of its motion,
    negatives in all: (B, 1 + negatives, T, 10)."""
    batch = motions[idx]
    b = len(idx)
    others = torch.stack([torch.cat([batch[:i], batch[i + 1 :]]) for i in range(b)])  # (B, B - 1, T, 10)
    perturbed = perturb(batch, negatives - (b - 1), gen)
    return torch.cat([batch[:, None], others, perturbed], dim=1)


# --------------------------------------------------------------------------------------------------
# Training
# --------------------------------------------------------------------------------------------------


def _config(motion_length: int) -> ModelConfig:
    return preset("cpu", motion_length=motion_length)


def train(opts: DmoEbmOptions):
    if opts.threads:
        torch.set_num_threads(opts.threads)
    if opts.negatives < opts.batch_size:
        raise ValueError(f"--negatives {opts.negatives} must be at least --batch-size {opts.batch_size} (the batch's "
                         "other motions and at least one perturbed ground truth)")
    info = data_io.read_info(opts.data)
    cfg = _config(info.motion_length)
    if opts.image_size != cfg.image_size:
        raise ValueError(f"--image-size must be the cpu preset's {cfg.image_size}, got {opts.image_size}")
    out = Path(opts.out)
    count = data_io.training_episodes(opts.data, opts.limit_episodes, opts.val_episodes)
    split = data_io.read_split(opts.data, "train", cfg.image_size, count)
    if count < opts.batch_size:
        raise ValueError(f"batch size {opts.batch_size} exceeds the {count} training episodes")
    cfg = cfg.replace(depth_clip=depth_clip_for(opts, split.motions))
    normaliser = data_io.normaliser_for(split.motions)
    motions = torch.from_numpy(normaliser.normalise(split.motions)).to(torch.float32)
    val = validation_split(opts, cfg.image_size, count)
    scale, offset = grid_transform(normaliser.minimum[:2], normaliser.maximum[:2], info.stored_image_size, cfg.image_size)

    torch.manual_seed(opts.seed)
    ebm, dmo = EnergyModel(cfg), MotionOptimizer(cfg)
    image_mean = data_io.clip_depth(split.images, cfg.depth_clip).to(torch.float64).mean(dim=0).to(torch.float32)
    for model in (ebm, dmo):
        model.body.image_mean.copy_(image_mean)
        model.body.grid_scale.copy_(torch.as_tensor(scale, dtype=torch.float32))
        model.body.grid_offset.copy_(torch.as_tensor(offset, dtype=torch.float32))
    optimizers = [torch.optim.Adam(m.parameters(), lr=opts.lr) for m in (ebm, dmo)]
    schedulers = [torch.optim.lr_scheduler.CosineAnnealingLR(o, T_max=opts.iterations, eta_min=0.0) for o in optimizers]
    order = BatchOrder(count, opts.batch_size, opts.seed)
    noise_gen = torch.Generator().manual_seed(opts.seed * 1009 + 1)
    iteration = 0
    ckpt_path = out / CHECKPOINT
    if opts.resume:
        ckpt = resumed_checkpoint(ckpt_path, opts, RESUME_KEYS)
        ebm.load_state_dict(ckpt["ebm"])
        dmo.load_state_dict(ckpt["dmo"])
        for o, s, state, sched_state in zip(optimizers, schedulers, ckpt["optimizers"], ckpt["lr_schedulers"]):
            o.load_state_dict(state)
            s.load_state_dict(sched_state)
        order.load(ckpt["order"])
        noise_gen.set_state(ckpt["noise_gen"])
        iteration = ckpt["iteration"]
    out.mkdir(parents=True, exist_ok=True)
    (out / RUN_INFO).write_text(json.dumps({
        "kind": KIND, "options": asdict(opts), "config": cfg.to_dict(), "image_size": cfg.image_size,
        "normaliser": {"minimum": normaliser.minimum.tolist(), "maximum": normaliser.maximum.tolist()},
        "dataset": {"path": info.path, "task": info.task, "train_episodes": count, "val_episodes": opts.val_episodes},
        "parameters": {"ebm": sum(p.numel() for p in ebm.parameters()), "dmo": sum(p.numel() for p in dmo.parameters())},
    }, indent=2))

    def losses(images: torch.Tensor, candidates: torch.Tensor, starts: torch.Tensor, truth: torch.Tensor) -> tuple:
        """EBM cross-entropy (the positive is candidate 0) and the unrolled DMO loss from `starts` (B, 1, T, 10)."""
        energies = ebm.energies(ebm.body.features(images), candidates)
        ebm_loss = F.cross_entropy(-energies, torch.zeros(len(images), dtype=torch.long))
        coarse, x, passes = dmo.body.features(images), starts, []
        for _ in range(opts.refine_passes):
            x = dmo.refine(coarse, x)
            passes.append(x)
        return ebm_loss, dmo_loss(passes, truth[:, None])

    def step() -> float:
        idx = order.next()
        candidates = candidate_batch(motions, idx, opts.negatives, noise_gen)
        starts = perturb(motions[idx], 1, noise_gen)
        ebm.train()
        dmo.train()
        parts = losses(split.images[idx], candidates, starts, motions[idx])
        for loss, optimizer, scheduler in zip(parts, optimizers, schedulers):
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            scheduler.step()
        return float(sum(p.detach() for p in parts))

    validate = None
    if val is not None:
        val_motions = torch.from_numpy(normaliser.normalise(val.motions)).to(torch.float32)
        val_gen = torch.Generator().manual_seed(12345)
        groups = [torch.arange(i, min(i + opts.batch_size, len(val_motions))) for i in range(0, len(val_motions), opts.batch_size)]
        groups = [g for g in groups if len(g) == opts.batch_size]  # whole batches: the same negatives as in training
        val_batches = [(g, candidate_batch(val_motions, g, opts.negatives, val_gen), perturb(val_motions[g], 1, val_gen)) for g in groups]

        @torch.no_grad()
        def validate() -> float:
            ebm.eval()
            dmo.eval()
            total = [sum(losses(val.images[g], c, s, val_motions[g])) for g, c, s in val_batches]
            return float(sum(total) / len(total))

    def checkpoint(it: int) -> None:
        atomic_save({"iteration": it, "options": asdict(opts), "ebm": ebm.state_dict(), "dmo": dmo.state_dict(),
                     "optimizers": [o.state_dict() for o in optimizers], "lr_schedulers": [s.state_dict() for s in schedulers],
                     "order": order.state(), "noise_gen": noise_gen.get_state(),
                     # the training motions the EBM ranks at inference, and the env steps each spans
                     "motions": motions, "durations": torch.from_numpy(split.durations())}, ckpt_path)

    return fit(opts, out, iteration, step, checkpoint, validate, KIND)


# --------------------------------------------------------------------------------------------------
# Inference
# --------------------------------------------------------------------------------------------------


class DmoEbmPolicy:
    def __init__(self, ebm: EnergyModel, dmo: MotionOptimizer, motions: torch.Tensor, durations: torch.Tensor,
                 normaliser: Normaliser, candidates: int, refine_passes: int) -> None:
        self.ebm, self.dmo = ebm.eval(), dmo.eval()
        self.motions = motions  # (J, T, 10) normalised training motions
        self.durations = durations  # (J,) env steps of each
        self.normaliser, self.image_size = normaliser, ebm.body.cfg.image_size
        self.candidates, self.refine_passes = min(candidates, len(motions)), refine_passes

    @torch.no_grad()
    def predict(self, image: torch.Tensor, generator: torch.Generator | None = None) -> Prediction:
        """The lowest-energy motion among the DMO refinements of the lowest-energy training motions (and those
        motions themselves); GENERATOR is unused, the prediction is deterministic."""
        expected = (1, 4, self.image_size, self.image_size)
        if tuple(image.shape) != expected:
            raise ValueError(f"image must be {expected} (r2diff.model.data.preprocess_images), got {tuple(image.shape)}")
        image = image.to(torch.float32)
        coarse = self.ebm.body.features(image)
        energies = torch.cat([self.ebm.energies(coarse, self.motions[None, i : i + 100]) for i in range(0, len(self.motions), 100)], 1)[0]
        best = torch.topk(energies, self.candidates, largest=False).indices
        x = self.motions[best][None]  # (1, K, T, 10)
        dmo_coarse, versions = self.dmo.body.features(image), [x]
        for _ in range(self.refine_passes):
            x = self.dmo.refine(dmo_coarse, x)
            versions.append(x)
        pool = torch.cat(versions, dim=1)  # (1, K (passes + 1), T, 10), pass-major
        winner = int(torch.argmin(self.ebm.energies(coarse, pool)[0]))
        source = int(best[winner % self.candidates])
        return Prediction(pool[0, winner], [source], float(self.durations[source]))


def load(run_dir: str) -> DmoEbmPolicy:
    run = Path(run_dir)
    for name in (RUN_INFO, CHECKPOINT):
        if not (run / name).exists():
            raise FileNotFoundError(f"{run}: no {name} (train it with `r2diff baseline dmo-ebm --out {run_dir}`)")
    info = json.loads((run / RUN_INFO).read_text())
    if info.get("kind") != KIND:
        raise ValueError(f"{run / RUN_INFO}: kind {info.get('kind')!r} is not {KIND!r}")
    cfg = ModelConfig.from_dict(info["config"])
    ckpt = torch.load(run / CHECKPOINT, map_location="cpu", weights_only=False)
    ebm, dmo = EnergyModel(cfg), MotionOptimizer(cfg)
    ebm.load_state_dict(ckpt["ebm"])
    dmo.load_state_dict(ckpt["dmo"])
    normaliser = Normaliser(np.asarray(info["normaliser"]["minimum"]), np.asarray(info["normaliser"]["maximum"]))
    opts = info["options"]
    return DmoEbmPolicy(ebm, dmo, ckpt["motions"], ckpt["durations"], normaliser, opts["candidates"], opts["refine_passes"])


# --------------------------------------------------------------------------------------------------
# Command line
# --------------------------------------------------------------------------------------------------
