"""The VINN baseline (Pari et al., "The Surprising Effectiveness of Representation Learning for Visual
Imitation"): a ResNet-18 image encoder learned with BYOL on the train split's images alone, then
k-nearest-neighbour regression of the motion in its feature space.

Choices, and why:

- Encoder: ResNet-18 (4 input channels RGB-D, ImageNet stem, 512-d global average pool) with GroupNorm. An
  image's feature then depends on that image alone, the same in a training batch, the index batch and a
  one-image query, and no running statistics are fitted to augmented views. The projector and predictor
  MLPs keep BYOL's BatchNorm, which BYOL relies on for stable, non-collapsing training.
- BYOL: projector 512 -> 1024 -> 256, predictor 256 -> 1024 -> 256 (BYOL's 4096 hidden units cut for CPU);
  target = EMA of encoder + projector with a fixed tau (0.99 by default) rather than BYOL's cosine ramp to
  1, so that a finished run extended with more iterations continues exactly as one uninterrupted run;
  loss = sum over both view orders of 2 - 2 cos(online prediction, target projection) (BYOL's L + L~);
  Adam at a constant lr.
- Views: random resized crop (area 0.7-1, aspect 3/4-4/3), colour jitter on RGB (p = 0.8), Gaussian noise on
  depth. No flips: mirroring an image would pair it with the wrong side of the scene's motion.
- Retrieval, VINN's released rule: Euclidean distance between raw (not L2-normalised) 512-d features, the k
  nearest training episodes (k = 5), weights softmax(-d) over those k, prediction = the weighted mean of
  their normalised motions.

The run directory holds checkpoint.pt (online and target networks, optimiser, batch order and augmentation
RNG state), train.csv, index.pt (the trained encoder, the features of all train images and their
normalised motions) and baseline.json.
"""

from __future__ import annotations

import copy
import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from r2diff.baselines import (RUN_INFO, BaselineOptions, Prediction)
from r2diff.baselines.fit import FitResult, depth_clip_for, fit, resumed_checkpoint, validation_split
from r2diff.baselines.resnet import ResNet18GN, fixed_groups
from r2diff.model import data as data_io
from r2diff.model.train import BatchOrder, atomic_save
from r2diff.schedule import Normaliser

CHECKPOINT = "checkpoint.pt"
INDEX = "index.pt"
FEATURE_DIM = 512
PROJECTION_HIDDEN, PROJECTION_DIM = 1024, 256
# Options a resumed run must share with its checkpoint: they change the weights or the indexed episodes.
RESUME_KEYS = ("batch_size", "lr", "tau", "seed", "image_size", "limit_episodes")
CROP_AREA, CROP_ASPECT = (0.7, 1.0), (3 / 4, 4 / 3)  # random resized crop: area fraction, aspect ratio ranges
JITTER = (0.4, 0.4, 0.2)  # brightness, contrast, saturation: factors drawn from 1 +- each


@dataclass
class VinnOptions(BaselineOptions):
    iterations: int = 2000
    lr: float = 3e-4
    tau: float = 0.99
    k: int = 5


# --------------------------------------------------------------------------------------------------
# Networks
# --------------------------------------------------------------------------------------------------


def _encoder(depth_clip: float) -> ResNet18GN:
    return ResNet18GN(4, FEATURE_DIM // 8, fixed_groups(32), depth_clip)  # stem width 64, the feature 8x as wide


def _mlp(cin: int, hidden: int, cout: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(cin, hidden), nn.BatchNorm1d(hidden), nn.ReLU(inplace=True), nn.Linear(hidden, cout))


def make_online(depth_clip: float = 0.0) -> nn.ModuleDict:
    return nn.ModuleDict({
        "encoder": _encoder(depth_clip),
        "projector": _mlp(FEATURE_DIM, PROJECTION_HIDDEN, PROJECTION_DIM),
        "predictor": _mlp(PROJECTION_DIM, PROJECTION_HIDDEN, PROJECTION_DIM),
    })


def make_target(online: nn.ModuleDict) -> nn.ModuleDict:
    target = nn.ModuleDict({"encoder": copy.deepcopy(online["encoder"]), "projector": copy.deepcopy(online["projector"])})
    return target.requires_grad_(False)


@torch.no_grad()
def ema_update(target: nn.ModuleDict, online: nn.ModuleDict, tau: float) -> None:
    for name in ("encoder", "projector"):
        for t, o in zip(target[name].parameters(), online[name].parameters()):
            t.mul_(tau).add_(o.detach(), alpha=1.0 - tau)
        for t, o in zip(target[name].buffers(), online[name].buffers()):
            t.copy_(o)


# --------------------------------------------------------------------------------------------------
# BYOL
# --------------------------------------------------------------------------------------------------


def _gray(rgb: torch.Tensor) -> torch.Tensor:
    return 0.299 * rgb[:, 0:1] + 0.587 * rgb[:, 1:2] + 0.114 * rgb[:, 2:3]


def augment(images: torch.Tensor, gen: torch.Generator) -> torch.Tensor:
    """One random view per image of (B, 4, S, S): resized crop, colour jitter on RGB, noise on depth."""
    b = images.shape[0]

    def uniform(lo: float, hi: float) -> torch.Tensor:
        return lo + (hi - lo) * torch.rand(b, generator=gen)

    area = uniform(*CROP_AREA)
    ratio = torch.exp(uniform(math.log(CROP_ASPECT[0]), math.log(CROP_ASPECT[1])))
    w, h = (area * ratio).sqrt().clamp(max=1.0), (area / ratio).sqrt().clamp(max=1.0)
    cx, cy = (1 - w) * uniform(-1.0, 1.0), (1 - h) * uniform(-1.0, 1.0)  # crop centres, in [-1, 1] grid units
    zero = torch.zeros(b)
    theta = torch.stack([torch.stack([w, zero, cx], 1), torch.stack([zero, h, cy], 1)], 1)
    grid = F.affine_grid(theta, list(images.shape), align_corners=False)
    view = F.grid_sample(images, grid, mode="bilinear", padding_mode="border", align_corners=False)

    rgb, depth = view[:, :3], view[:, 3:]
    jitter = (torch.rand(b, generator=gen) < 0.8).float()
    bright, contrast, sat = ((1 + jitter * uniform(-s, s))[:, None, None, None] for s in JITTER)
    rgb = (rgb * bright).clamp(0, 1)
    mean = _gray(rgb).mean(dim=(2, 3), keepdim=True)
    rgb = ((rgb - mean) * contrast + mean).clamp(0, 1)
    gray = _gray(rgb)
    rgb = (gray + (rgb - gray) * sat).clamp(0, 1)
    depth = depth + 0.01 * torch.randn(depth.shape, generator=gen)  # metres
    return torch.cat([rgb, depth], dim=1)


def byol_loss(online: nn.ModuleDict, target: nn.ModuleDict, v1: torch.Tensor, v2: torch.Tensor) -> torch.Tensor:
    """Batch mean of (2 - 2 cos(q(v1), z'(v2))) + (2 - 2 cos(q(v2), z'(v1))); both views in one pass each."""
    views = torch.cat([v1, v2])
    q = online["predictor"](online["projector"](online["encoder"](views)))
    with torch.no_grad():
        z = target["projector"](target["encoder"](views))
    q1, q2 = q.chunk(2)
    z1, z2 = z.chunk(2)
    cos = F.cosine_similarity(q1, z2, dim=-1) + F.cosine_similarity(q2, z1, dim=-1)
    return (4.0 - 2.0 * cos).mean()


# --------------------------------------------------------------------------------------------------
# Nearest neighbours
# --------------------------------------------------------------------------------------------------


def nearest(features: torch.Tensor, query: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The k rows of FEATURES (N, D) nearest to QUERY (D,) in Euclidean distance, nearest first:
    (indices (k,), distances (k,), VINN's weights softmax(-distances))."""
    if not 1 <= k <= len(features):
        raise ValueError(f"k = {k} must be between 1 and the {len(features)} indexed episodes")
    # Differences, not torch.cdist: its matrix-product form loses the exact 0 of an image against itself.
    d = (features - query).pow(2).sum(dim=-1).sqrt()
    dist, idx = torch.topk(d, k, largest=False, sorted=True)
    return idx, dist, torch.softmax(-dist, dim=0)


def knn_motion(features: torch.Tensor, motions: torch.Tensor, query: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The softmax(-distance)-weighted mean of the k nearest episodes' motions (N, T, D) -> (T, D), and the
    indices of those episodes, nearest first."""
    idx, _, weights = nearest(features, query, k)
    return (weights[:, None, None] * motions[idx]).sum(dim=0), idx


@torch.no_grad()
def embed(encoder: nn.Module, images: torch.Tensor, chunk: int = 64) -> torch.Tensor:
    encoder.eval()
    return torch.cat([encoder(images[i : i + chunk]) for i in range(0, len(images), chunk)])


class VinnPolicy:
    """The trained baseline: encoder, index of train features and normalised motions, and the normaliser."""

    def __init__(self, encoder: nn.Module, features: torch.Tensor, motions: torch.Tensor, k: int,
                 normaliser: Normaliser, image_size: int, durations: torch.Tensor) -> None:
        self.encoder = encoder.eval()
        self.features, self.motions, self.k = features, motions, k
        self.durations = durations  # (N,) env steps each indexed motion spans
        self.normaliser, self.image_size = normaliser, image_size

    def _feature(self, image: torch.Tensor) -> torch.Tensor:
        expected = (1, 4, self.image_size, self.image_size)
        if tuple(image.shape) != expected:
            raise ValueError(f"image must be {expected} (r2diff.model.data.preprocess_images), got {tuple(image.shape)}")
        return embed(self.encoder, image.to(torch.float32))[0]

    def neighbours(self, image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Indices of the k nearest train episodes and their feature distances, nearest first."""
        idx, dist, _ = nearest(self.features, self._feature(image), self.k)
        return idx, dist

    def predict(self, image: torch.Tensor, generator: torch.Generator | None = None) -> Prediction:
        """The weighted mean of the k nearest episodes' normalised motions, executed over the mean of their
        durations; GENERATOR is unused, VINN is deterministic."""
        motion, idx = knn_motion(self.features, self.motions, self._feature(image), self.k)
        return Prediction(motion, [int(i) for i in idx], float(self.durations[idx].mean()))


def load(run_dir: str, k: int | None = None) -> VinnPolicy:
    """The VINN policy of RUN_DIR, with its trained k unless K is given."""
    run = Path(run_dir)
    for name in (RUN_INFO, INDEX):
        if not (run / name).exists():
            raise FileNotFoundError(f"{run}: no {name} (train it with `r2diff baseline vinn --out {run_dir}`)")
    info = json.loads((run / RUN_INFO).read_text())
    index = torch.load(run / INDEX, map_location="cpu", weights_only=True)
    encoder = _encoder(info.get("depth_clip", 0.0))  # runs written before it: none
    encoder.load_state_dict(index["encoder"])
    normaliser = Normaliser(np.asarray(info["normaliser"]["minimum"]), np.asarray(info["normaliser"]["maximum"]))
    return VinnPolicy(encoder, index["features"], index["motions"], k if k is not None else info["k"], normaliser,
                      info["image_size"], index["durations"])


# --------------------------------------------------------------------------------------------------
# Training
# --------------------------------------------------------------------------------------------------


def _build_index(out: Path, online: nn.ModuleDict, split: data_io.Split, motions: torch.Tensor, iteration: int) -> None:
    features = embed(online["encoder"], split.images)
    if not torch.isfinite(features).all():
        raise FloatingPointError(f"the encoder at iteration {iteration} gives non-finite features")
    atomic_save({"iteration": iteration, "encoder": online["encoder"].state_dict(), "features": features,
                 "motions": motions, "durations": torch.from_numpy(split.durations())}, out / INDEX)


def _write_run_info(out: Path, opts: VinnOptions, normaliser: Normaliser, info: data_io.DatasetInfo, episodes: int,
                    depth_clip: float) -> None:
    (out / RUN_INFO).write_text(json.dumps({
        "kind": "vinn", "options": asdict(opts),
        "normaliser": {"minimum": normaliser.minimum.tolist(), "maximum": normaliser.maximum.tolist()},
        "k": opts.k, "image_size": opts.image_size, "motion_length": info.motion_length, "depth_clip": depth_clip,
        "dataset": {"path": info.path, "task": info.task, "train_episodes": episodes},
    }, indent=2))


def _index_iteration(out: Path) -> int | None:
    path = out / INDEX
    return torch.load(path, map_location="cpu", weights_only=True)["iteration"] if path.exists() else None


def train(opts: VinnOptions) -> FitResult:
    """BYOL on the train images into OPTS.out, then the kNN index of their features and motions."""
    if opts.threads:
        torch.set_num_threads(opts.threads)
    info = data_io.read_info(opts.data)
    out = Path(opts.out)
    count = data_io.training_episodes(opts.data, opts.limit_episodes, opts.val_episodes)
    split = data_io.read_split(opts.data, "train", opts.image_size, count)
    normaliser = data_io.normaliser_for(split.motions)
    motions = torch.from_numpy(normaliser.normalise(split.motions)).to(torch.float32)
    if not 1 <= opts.k <= len(motions):
        raise ValueError(f"k = {opts.k} must be between 1 and the {len(motions)} training episodes")
    val = validation_split(opts, opts.image_size, count)
    out.mkdir(parents=True, exist_ok=True)

    torch.manual_seed(opts.seed)
    online = make_online(depth_clip_for(opts, split.motions))
    target = make_target(online)
    optimizer = torch.optim.Adam(online.parameters(), lr=opts.lr)
    order = BatchOrder(len(motions), opts.batch_size, opts.seed)
    aug_gen = torch.Generator().manual_seed(opts.seed * 1009 + 1)
    iteration = 0
    ckpt_path = out / CHECKPOINT
    if opts.resume:
        ckpt = resumed_checkpoint(ckpt_path, opts, RESUME_KEYS)
        online.load_state_dict(ckpt["online"])
        target.load_state_dict(ckpt["target"])
        optimizer.load_state_dict(ckpt["optimizer"])
        order.load(ckpt["order"])
        aug_gen.set_state(ckpt["aug_gen"])
        torch.set_rng_state(ckpt["torch_rng"])
        iteration = ckpt["iteration"]
    else:
        (out / INDEX).unlink(missing_ok=True)  # a previous run's index must not outlive its weights
    _write_run_info(out, opts, normaliser, info, len(motions), online["encoder"].depth_clip)
    if iteration >= opts.iterations:  # already trained (the evaluation suite calls train again after a restart)
        if _index_iteration(out) != iteration:
            _build_index(out, online, split, motions, iteration)
        return FitResult(iteration, float("nan"), float("nan"), float("nan"), 0.0)

    def step() -> float:
        images = split.images[order.next()]
        online.train()
        target.train()
        loss = byol_loss(online, target, augment(images, aug_gen), augment(images, aug_gen))
        if torch.isfinite(loss):  # fit() stops at a non-finite loss before anything of this step is kept
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            ema_update(target, online, opts.tau)
        return float(loss.detach())

    validate = None
    if val is not None:
        # BYOL's loss on two fixed views of each validation image, the networks in eval mode.
        val_gen = torch.Generator().manual_seed(12345)
        views = (augment(val.images, val_gen), augment(val.images, val_gen))

        @torch.no_grad()
        def validate() -> float:
            online.eval()
            target.eval()
            return float(byol_loss(online, target, *views))

    def checkpoint(it: int) -> None:
        atomic_save({"iteration": it, "options": asdict(opts), "online": online.state_dict(),
                     "target": target.state_dict(), "optimizer": optimizer.state_dict(), "order": order.state(),
                     "aug_gen": aug_gen.get_state(), "torch_rng": torch.get_rng_state()}, ckpt_path)

    result = fit(opts, out, iteration, step, checkpoint, validate, "vinn byol")
    _build_index(out, online, split, motions, result.iteration)
    return result


# --------------------------------------------------------------------------------------------------
# Command line
# --------------------------------------------------------------------------------------------------
