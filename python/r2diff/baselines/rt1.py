"""The RT1 baseline as the R2-Diff paper runs it: RT-1 (Brohan et al.) from scratch on one task, the whole motion
discretised into k bins per dimension and waypoint and predicted at once by classification from the image.

Facts of the authors' RT1 run (Obat2343/READ, main/else/Train_RT1.py, built on the robotic-transformer-pytorch
package) and where this CPU-sized version departs from them:

- Image -> tokens: the authors' MaxViT (widths 96..768, 256 px RGB-D, FiLM from a T5 embedding of the task
  name) then a TokenLearner of 8 tokens. Here a ResNet-18 with GroupNorm (the other baselines' encoder, stem
  width 32) on the 128 px RGB-D image gives a 4 x 4 map of 256-d cells, and a TokenLearner (Ryoo et al.: a
  spatial attention map per token from a small MLP over the cells) reduces them to 8 tokens. No language: one
  task per model, as the paper states.
- Transformer: the authors' 6 layers of 8 heads at width 768; here 4 pre-norm layers of 4 heads at 256
  (ff 1024, GELU), a learned embedding per token, the tokens mean-pooled as in the authors' code.
- Output: the authors' head maps the pooled token to (T x D) x 256 logits directly; at T = 100, D = 10 that is
  200 M weights. Here the pooled token maps to one 64-d code per waypoint, and each code to its D x k logits:
  the same logits tensor, predicted at once, with 4 M weights.
- Bins: k = 256 per dimension (the authors' and RT-1's count), uniform over the normalised range [-1, 1] (the
  dataset's min/max per dimension: the authors used fixed grids over their normalised ranges). A motion is
  decoded at the centres of the argmax bins (the authors' code returns the upper bin edge).
- Loss: cross-entropy over the bins, mean over waypoints and dimensions (as the authors', no label smoothing).
  Adam (lr 3e-4, the authors' 1e-4 fits their 100k iterations, not this budget) annealed to 0 by a cosine over
  the run, batch 64.

The run directory holds checkpoint.pt (weights, optimiser, batch order), train.csv and baseline.json.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from r2diff.baselines import (RUN_INFO, BaselineOptions, Prediction)
from r2diff.baselines.fit import depth_clip_for, fit, resumed_checkpoint, validation_split
from r2diff.baselines.resnet import ResNet18GN, fixed_groups
from r2diff.model import data as data_io
from r2diff.model.export import fallback_duration
from r2diff.model.train import BatchOrder, atomic_save
from r2diff.schedule import STATE_DIM, Normaliser

KIND = "rt1"
CHECKPOINT = "checkpoint.pt"
# Options that decide the weights: a resumed run must share them with its checkpoint.
RESUME_KEYS = ("batch_size", "lr", "seed", "image_size", "limit_episodes", "bins", "width", "tokens", "layers",
               "heads", "model_dim", "waypoint_dim", "iterations")


@dataclass
class Rt1Options(BaselineOptions):
    iterations: int = 3000
    lr: float = 3e-4
    image_size: int = 128
    bins: int = 256
    width: int = 16  # ResNet-18 stem channels; the cells have 8x as many
    tokens: int = 8  # TokenLearner's output tokens
    layers: int = 4
    heads: int = 4
    model_dim: int = 256
    waypoint_dim: int = 64  # the per-waypoint code the logits are read from


# --------------------------------------------------------------------------------------------------
# Network
# --------------------------------------------------------------------------------------------------


class TokenLearner(nn.Module):
    """(B, N, C) cells -> (B, S, C) tokens: each token a softmax-weighted sum of the cells, its weights from an MLP."""

    def __init__(self, dim: int, tokens: int) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(dim)
        self.attention = nn.Sequential(nn.Linear(dim, dim), nn.GELU(), nn.Linear(dim, tokens))

    def forward(self, cells: torch.Tensor) -> torch.Tensor:
        weights = self.attention(self.norm(cells)).softmax(dim=1)  # (B, N, S), over the cells
        return torch.einsum("bns,bnc->bsc", weights, cells)


class Rt1Net(nn.Module):
    """(B, 4, S, S) image -> (B, T, D, bins) logits of the discretised motion."""

    def __init__(self, arch: dict) -> None:
        super().__init__()
        self.motion_length, self.bins = arch["motion_length"], arch["bins"]
        self.encoder = ResNet18GN(4, arch["width"], fixed_groups(8), arch.get("depth_clip", 0.0))  # runs before it: none
        cell_dim = self.encoder.feature_dim
        self.tokens = TokenLearner(cell_dim, arch["tokens"])
        self.project = nn.Linear(cell_dim, arch["model_dim"])
        self.position = nn.Parameter(torch.zeros(1, arch["tokens"], arch["model_dim"]))
        layer = nn.TransformerEncoderLayer(arch["model_dim"], arch["heads"], 4 * arch["model_dim"], dropout=0.0,
                                           activation="gelu", batch_first=True, norm_first=True)
        self.transformer = nn.TransformerEncoder(layer, arch["layers"], enable_nested_tensor=False)
        self.norm = nn.LayerNorm(arch["model_dim"])
        self.to_waypoints = nn.Linear(arch["model_dim"], self.motion_length * arch["waypoint_dim"])
        self.to_logits = nn.Linear(arch["waypoint_dim"], STATE_DIM * self.bins)
        self.waypoint_dim = arch["waypoint_dim"]

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        cells = self.encoder.feature_map(image).flatten(2).transpose(1, 2)  # (B, N, C)
        tokens = self.project(self.tokens(cells)) + self.position
        pooled = self.norm(self.transformer(tokens)).mean(dim=1)
        codes = F.gelu(self.to_waypoints(pooled)).view(-1, self.motion_length, self.waypoint_dim)
        return self.to_logits(codes).view(-1, self.motion_length, STATE_DIM, self.bins)


def _arch(opts: Rt1Options, motion_length: int) -> dict:
    return {"motion_length": motion_length, "bins": opts.bins, "width": opts.width, "tokens": opts.tokens,
            "layers": opts.layers, "heads": opts.heads, "model_dim": opts.model_dim, "waypoint_dim": opts.waypoint_dim}


def discretise(motions: torch.Tensor, bins: int) -> torch.Tensor:
    """Normalised values in [-1, 1] -> the index of their bin among `bins` equal bins (long)."""
    return ((motions.clamp(-1, 1) + 1) / 2 * bins).long().clamp(0, bins - 1)


def bin_centres(indices: torch.Tensor, bins: int) -> torch.Tensor:
    return (indices.to(torch.float32) + 0.5) * (2.0 / bins) - 1.0


def classification_loss(logits: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
    return F.cross_entropy(logits.reshape(-1, logits.shape[-1]), targets.reshape(-1))


# --------------------------------------------------------------------------------------------------
# Training
# --------------------------------------------------------------------------------------------------


def train(opts: Rt1Options):
    if opts.threads:
        torch.set_num_threads(opts.threads)
    if opts.bins < 2:
        raise ValueError(f"--bins must be at least 2, got {opts.bins}")
    info = data_io.read_info(opts.data)
    out = Path(opts.out)
    count = data_io.training_episodes(opts.data, opts.limit_episodes, opts.val_episodes)
    split = data_io.read_split(opts.data, "train", opts.image_size, count)
    normaliser = data_io.normaliser_for(split.motions)
    targets = discretise(torch.from_numpy(normaliser.normalise(split.motions)), opts.bins)
    val = validation_split(opts, opts.image_size, count)
    arch = {**_arch(opts, split.motions.shape[1]), "depth_clip": depth_clip_for(opts, split.motions)}

    torch.manual_seed(opts.seed)
    net = Rt1Net(arch)
    optimizer = torch.optim.Adam(net.parameters(), lr=opts.lr)
    lr_sched = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, T_max=opts.iterations, eta_min=0.0)
    order = BatchOrder(len(targets), min(opts.batch_size, len(targets)), opts.seed)
    iteration = 0
    ckpt_path = out / CHECKPOINT
    if opts.resume:
        ckpt = resumed_checkpoint(ckpt_path, opts, RESUME_KEYS)
        net.load_state_dict(ckpt["model"])
        optimizer.load_state_dict(ckpt["optimizer"])
        lr_sched.load_state_dict(ckpt["lr_scheduler"])
        order.load(ckpt["order"])
        iteration = ckpt["iteration"]
    out.mkdir(parents=True, exist_ok=True)
    (out / RUN_INFO).write_text(json.dumps({
        "kind": KIND, "options": asdict(opts), "arch": arch, "image_size": opts.image_size,
        "duration": fallback_duration(split.durations()),
        "normaliser": {"minimum": normaliser.minimum.tolist(), "maximum": normaliser.maximum.tolist()},
        "dataset": {"path": info.path, "task": info.task, "train_episodes": count, "val_episodes": opts.val_episodes},
        "parameters": sum(p.numel() for p in net.parameters()),
    }, indent=2))

    def step() -> float:
        idx = order.next()
        net.train()
        loss = classification_loss(net(split.images[idx]), targets[idx])
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        lr_sched.step()
        return float(loss.detach())

    validate = None
    if val is not None:
        val_targets = discretise(torch.from_numpy(normaliser.normalise(val.motions)), opts.bins)

        @torch.no_grad()
        def validate() -> float:
            net.eval()
            losses = [classification_loss(net(val.images[i : i + 64]), val_targets[i : i + 64]) * len(val_targets[i : i + 64])
                      for i in range(0, len(val_targets), 64)]
            return float(sum(losses) / len(val_targets))

    def checkpoint(it: int) -> None:
        atomic_save({"iteration": it, "options": asdict(opts), "model": net.state_dict(), "optimizer": optimizer.state_dict(),
                     "lr_scheduler": lr_sched.state_dict(), "order": order.state()}, ckpt_path)

    return fit(opts, out, iteration, step, checkpoint, validate, KIND)


# --------------------------------------------------------------------------------------------------
# Inference
# --------------------------------------------------------------------------------------------------


class Rt1Policy:
    def __init__(self, net: Rt1Net, normaliser: Normaliser, image_size: int, duration: float | None = None) -> None:
        self.net, self.normaliser, self.image_size = net.eval(), normaliser, image_size
        self.duration = duration  # env steps a motion is executed over: the training split's upper median

    @torch.no_grad()
    def predict(self, image: torch.Tensor, generator: torch.Generator | None = None) -> Prediction:
        """The centres of the most likely bins; GENERATOR is unused, the prediction is deterministic."""
        expected = (1, 4, self.image_size, self.image_size)
        if tuple(image.shape) != expected:
            raise ValueError(f"image must be {expected} (r2diff.model.data.preprocess_images), got {tuple(image.shape)}")
        logits = self.net(image.to(torch.float32))[0]
        return Prediction(bin_centres(logits.argmax(dim=-1), self.net.bins), duration=self.duration)


def load(run_dir: str) -> Rt1Policy:
    run = Path(run_dir)
    for name in (RUN_INFO, CHECKPOINT):
        if not (run / name).exists():
            raise FileNotFoundError(f"{run}: no {name} (train it with `r2diff baseline rt1 --out {run_dir}`)")
    info = json.loads((run / RUN_INFO).read_text())
    if info.get("kind") != KIND:
        raise ValueError(f"{run / RUN_INFO}: kind {info.get('kind')!r} is not {KIND!r}")
    net = Rt1Net(info["arch"])
    net.load_state_dict(torch.load(run / CHECKPOINT, map_location="cpu", weights_only=False)["model"])
    normaliser = Normaliser(np.asarray(info["normaliser"]["minimum"]), np.asarray(info["normaliser"]["maximum"]))
    return Rt1Policy(net, normaliser, int(info["image_size"]), info.get("duration"))


# --------------------------------------------------------------------------------------------------
# Command line
# --------------------------------------------------------------------------------------------------
