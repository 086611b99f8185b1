"""The Diffusion-Policy-style baseline (Chi et al., Diffusion Policy, CNN variant), trained from scratch.

A ResNet-18 whose BatchNorms are GroupNorms (as Diffusion Policy does for its vision encoder, so that EMA
weights and small batches behave) maps the RGB-D image to a 512-d feature; that feature, with an MLP of the
diffusion step's sinusoidal embedding, FiLM-conditions a 1-D temporal U-Net (Diffusion Policy's
ConditionalUnet1D) that predicts the noise of the WHOLE motion (T x 10, normalised to [-1, 1]). The
schedule is the traditional one: squaredcos_cap_v2 over N = 100 steps, and prediction samples from pure
noise through all N DDPM steps (fixed-small variance, predicted x_0 clipped to [-1, 1] as Diffusion
Policy's DDPMScheduler does). Unlike R2-Diff there is no retrieval and no tuned schedule.

Step n runs 1..N with n = 0 the clean motion, as r2diff.schedule's arrays (diffusers' t = n - 1).
"""

from __future__ import annotations

import copy
import json
import math
import os
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from r2diff import schedule as sched
from r2diff.baselines import (RUN_INFO, BaselineOptions, Prediction)
from r2diff.baselines.fit import FitResult, depth_clip_for, fit, validation_split
from r2diff.baselines.resnet import ResNet18GN, channels_per_group
from r2diff.model import data as data_io
from r2diff.model.export import fallback_duration
from r2diff.model.scheduler import Scheduler
from r2diff.model.train import BatchOrder, atomic_save, ema_update

KIND = "dp"
CHECKPOINT = "checkpoint.pt"
# Options that do not change the trained weights; everything else must match for a resume.
_RUNTIME_OPTIONS = ("out", "iterations", "checkpoint_every", "max_minutes", "resume", "progress", "threads", "val_episodes")


@dataclass
class DiffusionPolicyOptions(BaselineOptions):
    iterations: int = 50000
    weight_decay: float = 1e-6
    ema_decay: float = 0.999
    diffusion_steps: int = 100
    # Architecture; the defaults are the CPU-sized model, smaller values are for tests.
    encoder_width: int = 64  # ResNet-18 stem width; the feature has 8x as many channels (512)
    down_dims: tuple[int, ...] = (64, 128, 256)
    kernel_size: int = 5
    n_groups: int = 8
    step_embed_dim: int = 128


# --------------------------------------------------------------------------------------------------
# ConditionalUnet1D (Diffusion Policy), FiLM scale and bias from [step embedding, image feature]
# --------------------------------------------------------------------------------------------------


class SinusoidalStepEmbedding(nn.Module):
    def __init__(self, dim: int) -> None:
        super().__init__()
        self.dim = dim

    def forward(self, steps: torch.Tensor) -> torch.Tensor:
        half = self.dim // 2
        freqs = torch.exp(torch.arange(half, device=steps.device) * (-math.log(10000.0) / (half - 1)))
        angles = steps.to(torch.float32)[:, None] * freqs[None]
        return torch.cat([angles.sin(), angles.cos()], dim=-1)


class Conv1dBlock(nn.Sequential):
    def __init__(self, cin: int, cout: int, kernel: int, groups: int) -> None:
        super().__init__(nn.Conv1d(cin, cout, kernel, padding=kernel // 2), nn.GroupNorm(groups, cout), nn.Mish())


class ConditionalResidualBlock1D(nn.Module):
    def __init__(self, cin: int, cout: int, cond_dim: int, kernel: int, groups: int) -> None:
        super().__init__()
        self.block1 = Conv1dBlock(cin, cout, kernel, groups)
        self.block2 = Conv1dBlock(cout, cout, kernel, groups)
        self.film = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, 2 * cout))
        self.residual = nn.Conv1d(cin, cout, 1) if cin != cout else nn.Identity()

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        scale, bias = self.film(cond)[..., None].chunk(2, dim=1)
        return self.block2(scale * self.block1(x) + bias) + self.residual(x)


class ConditionalUnet1D(nn.Module):
    """(B, T, D) noisy motion, (B,) steps, (B, C) global condition -> (B, T, D) predicted noise.

    Time is halved len(down_dims) - 1 times; T is padded at the end (repeating the last state) to a
    multiple of that factor and the prediction cropped back, so any motion length works.
    """

    def __init__(self, state_dim: int, cond_dim: int, down_dims: tuple[int, ...], kernel: int, groups: int,
                 step_embed_dim: int) -> None:
        super().__init__()
        self.step_encoder = nn.Sequential(SinusoidalStepEmbedding(step_embed_dim), nn.Linear(step_embed_dim, 4 * step_embed_dim),
                                          nn.Mish(), nn.Linear(4 * step_embed_dim, step_embed_dim))
        cond = step_embed_dim + cond_dim
        dims = [state_dim, *down_dims]
        pairs = list(zip(dims[:-1], dims[1:]))

        def block(cin: int, cout: int) -> ConditionalResidualBlock1D:
            return ConditionalResidualBlock1D(cin, cout, cond, kernel, groups)

        self.down = nn.ModuleList(
            nn.ModuleList([block(cin, cout), block(cout, cout),
                           nn.Conv1d(cout, cout, 3, 2, 1) if i < len(pairs) - 1 else nn.Identity()])
            for i, (cin, cout) in enumerate(pairs))
        self.mid = nn.ModuleList([block(dims[-1], dims[-1]), block(dims[-1], dims[-1])])
        self.up = nn.ModuleList(
            nn.ModuleList([block(2 * cout, cin), block(cin, cin),
                           nn.ConvTranspose1d(cin, cin, 4, 2, 1) if i < len(pairs) - 1 else nn.Identity()])
            for i, (cin, cout) in enumerate(reversed(pairs[1:])))
        self.final = nn.Sequential(Conv1dBlock(down_dims[0], down_dims[0], kernel, groups), nn.Conv1d(down_dims[0], state_dim, 1))
        self.time_factor = 2 ** (len(down_dims) - 1)

    def forward(self, x: torch.Tensor, steps: torch.Tensor, global_cond: torch.Tensor) -> torch.Tensor:
        length = x.shape[1]
        h = x.transpose(1, 2)
        pad = -length % self.time_factor
        if pad:
            h = F.pad(h, (0, pad), mode="replicate")
        cond = torch.cat([self.step_encoder(steps), global_cond], dim=-1)
        skips = []
        for res1, res2, down in self.down:
            h = res2(res1(h, cond), cond)
            skips.append(h)
            h = down(h)
        for res in self.mid:
            h = res(h, cond)
        for res1, res2, up in self.up:
            h = up(res2(res1(torch.cat([h, skips.pop()], dim=1), cond), cond))
        return self.final(h)[..., :length].transpose(1, 2)


class DiffusionPolicyNet(nn.Module):
    def __init__(self, arch: dict) -> None:
        super().__init__()
        self.encoder = ResNet18GN(4, arch["encoder_width"], channels_per_group(16), arch.get("depth_clip", 0.0))  # Diffusion Policy's replace_bn_with_gn
        self.unet = ConditionalUnet1D(sched.STATE_DIM, self.encoder.feature_dim, tuple(arch["down_dims"]), arch["kernel_size"],
                                      arch["n_groups"], arch["step_embed_dim"])

    def forward(self, image: torch.Tensor, x: torch.Tensor, steps: torch.Tensor) -> torch.Tensor:
        return self.unet(x, steps, self.encoder(image))


def _arch(opts: DiffusionPolicyOptions, depth_clip: float) -> dict:
    return {"depth_clip": depth_clip, "encoder_width": opts.encoder_width, "down_dims": list(opts.down_dims), "kernel_size": opts.kernel_size,
            "n_groups": opts.n_groups, "step_embed_dim": opts.step_embed_dim}


def noise_schedule(steps: int) -> sched.Schedule:
    """Diffusion Policy's training schedule: squaredcos_cap_v2 (betas capped at 0.999)."""
    return sched.cosine_schedule(steps)


# --------------------------------------------------------------------------------------------------
# Training
# --------------------------------------------------------------------------------------------------


def _weight_options(opts: DiffusionPolicyOptions) -> dict:
    return {k: v for k, v in asdict(opts).items() if k not in _RUNTIME_OPTIONS} | {"down_dims": list(opts.down_dims)}


def train(opts: DiffusionPolicyOptions) -> FitResult:
    """Train into opts.out. A checkpoint there of the same settings that already reached opts.iterations is
    kept and train returns at once (whether or not resume is set); otherwise resume=True continues from the
    checkpoint and resume=False starts afresh."""
    if opts.threads:
        torch.set_num_threads(opts.threads)
    out = Path(opts.out)
    ckpt_path = out / CHECKPOINT
    settings = _weight_options(opts)
    ckpt = torch.load(ckpt_path, map_location="cpu", weights_only=False) if ckpt_path.exists() else None
    if ckpt is not None and ckpt["settings"] == settings and ckpt["iteration"] >= opts.iterations:
        return FitResult(ckpt["iteration"], ckpt["last_loss"], float("nan"), float("nan"), 0.0)
    if opts.resume:
        if ckpt is None:
            raise FileNotFoundError(f"resume: no checkpoint at {ckpt_path}")
        if ckpt["settings"] != settings:
            changed = sorted(k for k in settings if ckpt["settings"].get(k) != settings[k])
            raise ValueError(f"resume: {ckpt_path} was trained with other settings ({', '.join(changed)})")

    info = data_io.read_info(opts.data)
    count = data_io.training_episodes(opts.data, opts.limit_episodes, opts.val_episodes)
    split = data_io.read_split(opts.data, "train", opts.image_size, count)
    normaliser = data_io.normaliser_for(split.motions)
    motions = torch.from_numpy(normaliser.normalise(split.motions)).to(torch.float32)
    images = split.images
    depth_clip = depth_clip_for(opts, split.motions)
    val = validation_split(opts, opts.image_size, count)
    schedule = noise_schedule(opts.diffusion_steps)
    scheduler = Scheduler(schedule)

    torch.manual_seed(opts.seed)
    model = DiffusionPolicyNet(_arch(opts, depth_clip))
    ema = copy.deepcopy(model).eval().requires_grad_(False)
    optimizer = torch.optim.AdamW(model.parameters(), lr=opts.lr, weight_decay=opts.weight_decay)
    order = BatchOrder(len(motions), opts.batch_size, opts.seed)
    noise_gen = torch.Generator().manual_seed(opts.seed * 1009 + 1)
    iteration = 0
    last_loss = float("nan")
    if opts.resume:
        model.load_state_dict(ckpt["model"])
        ema.load_state_dict(ckpt["ema"])
        optimizer.load_state_dict(ckpt["optimizer"])
        order.load(ckpt["order"])
        noise_gen.set_state(ckpt["noise_gen"])
        iteration, last_loss = ckpt["iteration"], ckpt["last_loss"]
    del ckpt  # a few hundred MB (weights, EMA and Adam moments) not needed while training

    out.mkdir(parents=True, exist_ok=True)
    run_info = {
        "kind": KIND, "options": asdict(opts), "arch": _arch(opts, depth_clip),
        "normaliser": {"minimum": normaliser.minimum.tolist(), "maximum": normaliser.maximum.tolist()},
        "image_size": opts.image_size, "motion_length": int(motions.shape[1]), "diffusion_steps": schedule.steps,
        "duration": fallback_duration(split.durations()),
        "schedule": "squaredcos_cap_v2", "sampler": "ddpm", "prediction": "epsilon",
        "dataset": {"path": info.path, "task": info.task, "train_episodes": len(motions), "val_episodes": opts.val_episodes,
                    "stored_image_size": info.stored_image_size},
        "parameters": sum(p.numel() for p in model.parameters()),
    }
    (out / RUN_INFO).write_text(json.dumps(run_info, indent=2, default=str))

    def step() -> float:
        nonlocal last_loss, iteration
        idx = order.next()
        x0 = motions[idx]
        steps = torch.randint(1, schedule.steps + 1, (len(idx),), generator=noise_gen)
        eps = torch.randn(x0.shape, generator=noise_gen)
        model.train()
        loss = F.mse_loss(model(images[idx], scheduler.add_noise(x0, eps, steps), steps), eps)
        if torch.isfinite(loss):  # fit() stops at a non-finite loss before anything of this step is kept
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            ema_update(ema, model, opts.ema_decay, iteration)
            iteration += 1
        last_loss = float(loss.detach())
        return last_loss

    validate = None
    if val is not None:
        # The EMA weights' noise error at fixed noise and steps, as R2-Diff's trainer logs it.
        val_motions = torch.from_numpy(normaliser.normalise(val.motions)).to(torch.float32)
        val_gen = torch.Generator().manual_seed(12345)
        val_steps = torch.randint(1, schedule.steps + 1, (len(val_motions),), generator=val_gen)
        val_eps = torch.randn(val_motions.shape, generator=val_gen)
        val_noisy = scheduler.add_noise(val_motions, val_eps, val_steps)

        @torch.no_grad()
        def validate() -> float:
            pred = torch.cat([ema(val.images[i : i + 64], val_noisy[i : i + 64], val_steps[i : i + 64])
                              for i in range(0, len(val_noisy), 64)])
            return float(F.mse_loss(pred, val_eps))

    def checkpoint(it: int) -> None:
        atomic_save({"iteration": it, "last_loss": last_loss, "settings": settings, "arch": _arch(opts, depth_clip),
                     "model": model.state_dict(), "ema": ema.state_dict(), "optimizer": optimizer.state_dict(),
                     "order": order.state(), "noise_gen": noise_gen.get_state()}, ckpt_path)

    return fit(opts, out, iteration, step, checkpoint, validate, KIND)


# --------------------------------------------------------------------------------------------------
# Inference
# --------------------------------------------------------------------------------------------------


class DiffusionPolicy:
    """The EMA weights of a run; predict() samples a whole normalised motion by DDPM from pure noise."""

    def __init__(self, net: DiffusionPolicyNet, normaliser: sched.Normaliser, motion_length: int, steps: int,
                 image_size: int, duration: float | None = None) -> None:
        self.net = net.eval().requires_grad_(False)
        self.duration = duration  # env steps a motion is executed over: the training split's upper median
        self.normaliser = normaliser
        self.motion_length = motion_length
        self.image_size = image_size  # side of the preprocessed image predict() takes
        self.schedule = noise_schedule(steps)
        # DDPM's posterior given the x_0 estimate, clipped to [-1, 1] as diffusers' clip_sample.
        self.scheduler = Scheduler(self.schedule, clip_sample=1.0)

    @torch.no_grad()
    def predict(self, image: torch.Tensor, generator: torch.Generator | None = None) -> Prediction:
        if image.ndim != 4 or image.shape[0] != 1 or image.shape[1] != 4:
            raise ValueError(f"image must be (1, 4, S, S), got {tuple(image.shape)}")
        feature = self.net.encoder(image.to(torch.float32))  # the condition is the same at every step
        x = torch.randn((1, self.motion_length, sched.STATE_DIM), generator=generator)
        for n in range(self.schedule.steps, 0, -1):
            eps = self.net.unet(x, torch.tensor([n]), feature)
            z = torch.randn(x.shape, generator=generator) if n > 1 else None  # step 1 adds no noise
            x = self.scheduler.step(eps, n, n - 1, x, z)
        return Prediction(x[0], duration=self.duration)


def load(run_dir: str) -> DiffusionPolicy:
    info_path, ckpt_path = os.path.join(run_dir, RUN_INFO), os.path.join(run_dir, CHECKPOINT)
    for path in (info_path, ckpt_path):
        if not os.path.isfile(path):
            raise FileNotFoundError(f"{path} does not exist (train it with `r2diff baseline dp`)")
    with open(info_path) as f:
        info = json.load(f)
    if info.get("kind") != KIND:
        raise ValueError(f"{info_path}: kind {info.get('kind')!r} is not {KIND!r}")
    ckpt = torch.load(ckpt_path, map_location="cpu", weights_only=False)
    net = DiffusionPolicyNet(ckpt["arch"])
    net.load_state_dict(ckpt["ema"])
    normaliser = sched.Normaliser(np.asarray(info["normaliser"]["minimum"]), np.asarray(info["normaliser"]["maximum"]))
    return DiffusionPolicy(net, normaliser, int(info["motion_length"]), int(info["diffusion_steps"]), int(info["image_size"]),
                           info.get("duration"))


# --------------------------------------------------------------------------------------------------
# CLI
# --------------------------------------------------------------------------------------------------
