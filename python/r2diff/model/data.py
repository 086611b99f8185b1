"""Reading a dataset file (docs of the contract: the data package) into network inputs.

Images become (E, 4, S, S) float32: RGB / 255 and depth in metres, box-averaged by the integer factor
stored_size / S (docs/model-format.md, Preprocessing); the networks clip that depth at the workspace's
(clip_depth, workspace_depth). Motions stay raw (E, T, 10) float64; the train
split's min/max make the normaliser.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from r2diff.data.storage import open_dataset
from r2diff.model.config import RGB_CHANNELS, RGBD_CHANNELS
from r2diff.motion_state import Z
from r2diff.schedule import STATE_DIM, Normaliser


def preprocess_images(rgb: np.ndarray, depth: np.ndarray | None, size: int, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """(E, H, W, 3) uint8 and (E, H, W) metres -> (E, 4, size, size): RGB / 255, depth, then f x f box means.
    Without depth (a dataset of an RGB camera), (E, 3, size, size)."""
    rgb = np.asarray(rgb)
    if rgb.ndim != 4 or rgb.shape[-1] != 3 or rgb.dtype != np.uint8:
        raise ValueError(f"rgb must be (E, H, W, 3) uint8, got {rgb.shape} {rgb.dtype}")
    if depth is not None:
        depth = np.asarray(depth, dtype=np.float32)
        if depth.shape != rgb.shape[:3]:
            raise ValueError(f"depth must be (E, H, W) = {rgb.shape[:3]}, got {depth.shape}")
    stored = rgb.shape[1]
    if rgb.shape[2] != stored or stored % size:
        raise ValueError(f"images must be square with a side ({rgb.shape[1]}x{rgb.shape[2]}) that is a multiple of {size}")
    channels = [torch.from_numpy(rgb).permute(0, 3, 1, 2).to(dtype) / 255.0]
    if depth is not None:
        channels.append(torch.from_numpy(depth)[:, None].to(dtype))
    image = torch.cat(channels, dim=1)
    factor = stored // size
    return F.avg_pool2d(image, factor) if factor > 1 else image.contiguous()


def preprocess_image(rgb: np.ndarray, depth: np.ndarray | None, size: int, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """One (H, W, 3) uint8 image and its (H, W) depth in metres (or None) -> (1, C, size, size), as preprocess_images."""
    return preprocess_images(np.asarray(rgb)[None], None if depth is None else np.asarray(depth)[None], size, dtype)


# The depth an RGB-D model reads is clipped this many times beyond the farthest camera depth a training motion
# reaches: what the hand works on lies within its reach, anything farther is background (ModelConfig.depth_clip;
# the baselines clip alike).
WORKSPACE_DEPTH_MARGIN = 1.25


def workspace_depth(motions: np.ndarray) -> float:
    """The depth_clip of motions (E, T, 10) raw: WORKSPACE_DEPTH_MARGIN times their largest camera depth, metres,
    rounded up to a millimetre."""
    farthest = float(np.max(motions[..., Z]))
    if not (np.isfinite(farthest) and farthest > 0):
        raise ValueError(f"the training motions' largest camera depth is {farthest}: no workspace to clip depth to "
                         "(give --depth-clip, or 0 for none)")
    return float(np.ceil(WORKSPACE_DEPTH_MARGIN * farthest * 1000.0) / 1000.0)


def clip_depth(images: torch.Tensor, depth_clip: float) -> torch.Tensor:
    """Network images (B, 4, S, S) with their depth clipped at depth_clip metres; unchanged for depth_clip 0 or
    RGB images (B, 3, S, S)."""
    if not depth_clip or images.shape[1] != RGBD_CHANNELS:
        return images
    return torch.cat([images[:, :RGB_CHANNELS], images[:, RGB_CHANNELS:].clamp(max=depth_clip)], dim=1)


@dataclass
class Split:
    images: torch.Tensor  # (E, 4, S, S) float32
    motions: np.ndarray  # (E, T, 10) float64, raw
    seeds: np.ndarray  # (E,) int64
    lengths: np.ndarray | None = None  # (E,) demonstration lengths, env steps (None: the file holds none)

    def durations(self) -> np.ndarray:
        """The env steps each motion spans: its demonstration's length, or T - 1 (a waypoint a step) without one."""
        if self.lengths is None:
            return np.full(len(self.motions), float(self.motions.shape[1] - 1))
        return self.lengths.astype(np.float64)


@dataclass
class DatasetInfo:
    path: str
    task: str
    camera_name: str
    stored_image_size: int
    motion_length: int
    intrinsics: np.ndarray
    extrinsics: np.ndarray


def read_info(path: str) -> DatasetInfo:
    with open_dataset(path) as f:
        for key in ("task", "image_size", "motion_length", "camera_name"):
            if key not in f.attrs:
                raise ValueError(f"{path}: root attribute {key!r} missing (is this an r2diff dataset file?)")
        if "camera" not in f or "intrinsics" not in f["camera"] or "extrinsics" not in f["camera"]:
            raise ValueError(f"{path}: /camera/intrinsics and /camera/extrinsics are required")
        return DatasetInfo(
            path=str(path),
            task=str(f.attrs["task"]),
            camera_name=str(f.attrs["camera_name"]),
            stored_image_size=int(f.attrs["image_size"]),
            motion_length=int(f.attrs["motion_length"]),
            intrinsics=np.asarray(f["camera/intrinsics"][...], dtype=np.float64),
            extrinsics=np.asarray(f["camera/extrinsics"][...], dtype=np.float64),
        )


def read_split(path: str, split: str, image_size: int, limit: int | None = None, offset: int = 0) -> Split:
    """Episodes offset .. offset + limit of /split (fewer where the split ends sooner; to its end when limit is None)."""
    with open_dataset(path) as f:
        if split not in f:
            raise ValueError(f"{path}: no /{split} group")
        group = f[split]
        for key in ("rgb", "motion", "seed"):
            if key not in group:
                raise ValueError(f"{path}: /{split}/{key} missing")
        depth = group["depth"] if "depth" in group else None  # none in a dataset of an RGB camera
        total = group["motion"].shape[0]
        if not 0 <= offset <= total:
            raise ValueError(f"{path}: /{split} holds {total} episodes, offset {offset} is past its end")
        stop = total if limit is None else min(total, offset + limit)
        motions = np.asarray(group["motion"][offset:stop], dtype=np.float64)
        if motions.ndim != 3 or motions.shape[2] != STATE_DIM:
            raise ValueError(f"{path}: /{split}/motion must be (E, T, {STATE_DIM}), got {motions.shape}")
        # In chunks: the full-resolution float copy of a whole split would not fit in memory.
        images = torch.cat([preprocess_images(group["rgb"][i : min(i + 64, stop)],
                                              None if depth is None else depth[i : min(i + 64, stop)], image_size)
                            for i in range(offset, stop, 64)]) if stop > offset else \
            torch.zeros((0, 3 if depth is None else 4, image_size, image_size))
        seeds = np.asarray(group["seed"][offset:stop], dtype=np.int64)
        lengths = np.asarray(group["length"][offset:stop], dtype=np.int64) if "length" in group else None
    return Split(images, motions, seeds, lengths)


def _train_size(path: str) -> int:
    with open_dataset(path) as f:
        return f["train/motion"].shape[0] if "train/motion" in f else 0


def training_episodes(path: str, limit: int | None, val_episodes: int = 0) -> int:
    """How many leading train episodes a run trains on: `limit`, or all but the validation ones."""
    total = _train_size(path)
    count = min(total, limit) if limit is not None else total - val_episodes
    if count < 1:
        raise ValueError(f"{path}: the train split holds {total} episodes, none left for training "
                         f"(--limit-episodes {limit}, --val-episodes {val_episodes})")
    return count


def read_validation(path: str, image_size: int, train_episodes: int, episodes: int | None = None) -> Split:
    """The validation part of the train split: up to `episodes` (all when None) of those after the first
    `train_episodes`, which a run trained on. Recipes are chosen on it; the test split stays for the
    reported success."""
    total = _train_size(path)
    if total <= train_episodes:
        raise ValueError(f"{path}: the train split holds {total} episodes, all of them trained on ({train_episodes}): "
                         "no validation episodes (collect with a larger --train and train with --val-episodes)")
    return read_split(path, "train", image_size, episodes, offset=train_episodes)


def normaliser_for(motions: np.ndarray) -> Normaliser:
    return Normaliser.from_motions(motions)
