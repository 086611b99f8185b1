"""Reading a dataset file (docs of the contract: the data package) into network inputs.

Images become (E, 4, S, S) float32: RGB / 255 and depth in metres, box-averaged by the integer factor
stored_size / S (docs/model-format.md, Preprocessing). Motions stay raw (E, T, 10) float64; the train
split's min/max make the normaliser.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import h5py
import numpy as np
import torch
import torch.nn.functional as F

from r2diff.schedule import STATE_DIM, Normaliser


def preprocess_images(rgb: np.ndarray, depth: np.ndarray, size: int, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """(E, H, W, 3) uint8 and (E, H, W) metres -> (E, 4, size, size): RGB / 255, depth, then f x f box means."""
    rgb = np.asarray(rgb)
    depth = np.asarray(depth, dtype=np.float32)
    if rgb.ndim != 4 or rgb.shape[-1] != 3 or rgb.dtype != np.uint8:
        raise ValueError(f"rgb must be (E, H, W, 3) uint8, got {rgb.shape} {rgb.dtype}")
    if depth.shape != rgb.shape[:3]:
        raise ValueError(f"depth must be (E, H, W) = {rgb.shape[:3]}, got {depth.shape}")
    stored = rgb.shape[1]
    if rgb.shape[2] != stored or stored % size:
        raise ValueError(f"images must be square with a side ({rgb.shape[1]}x{rgb.shape[2]}) that is a multiple of {size}")
    image = torch.cat([torch.from_numpy(rgb).permute(0, 3, 1, 2).to(dtype) / 255.0, torch.from_numpy(depth)[:, None].to(dtype)], dim=1)
    factor = stored // size
    return F.avg_pool2d(image, factor) if factor > 1 else image.contiguous()


@dataclass
class Split:
    images: torch.Tensor  # (E, 4, S, S) float32
    motions: np.ndarray  # (E, T, 10) float64, raw
    seeds: np.ndarray  # (E,) int64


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
    if not os.path.isfile(path):
        raise FileNotFoundError(f"dataset {path} does not exist (write it with `r2diff collect`)")
    with h5py.File(path, "r") as f:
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


def read_split(path: str, split: str, image_size: int, limit: int | None = None) -> Split:
    with h5py.File(path, "r") as f:
        if split not in f:
            raise ValueError(f"{path}: no /{split} group")
        group = f[split]
        for key in ("rgb", "depth", "motion", "seed"):
            if key not in group:
                raise ValueError(f"{path}: /{split}/{key} missing")
        stop = limit if limit is not None else group["motion"].shape[0]
        motions = np.asarray(group["motion"][:stop], dtype=np.float64)
        if motions.ndim != 3 or motions.shape[2] != STATE_DIM:
            raise ValueError(f"{path}: /{split}/motion must be (E, T, {STATE_DIM}), got {motions.shape}")
        # In chunks: the full-resolution float copy of a whole split would not fit in memory.
        images = torch.cat([preprocess_images(group["rgb"][i : min(i + 64, stop)], group["depth"][i : min(i + 64, stop)], image_size)
                            for i in range(0, stop, 64)])
        seeds = np.asarray(group["seed"][:stop], dtype=np.int64)
    return Split(images, motions, seeds)


def normaliser_for(motions: np.ndarray) -> Normaliser:
    return Normaliser.from_motions(motions)
