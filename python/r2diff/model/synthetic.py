"""A small synthetic dataset that follows the dataset contract, for tests and smoke runs.

Each episode shows a bright square (the goal) at a random place on a dark floor; its motion moves the hand
in a straight image-space line from a fixed start to the goal, with depth, a fixed rotation and the gripper
opening halfway. The motion is a function of the image, so a denoiser can learn it.
"""

from __future__ import annotations

import json

import h5py
import numpy as np


def _episode(rng: np.random.Generator, size: int, length: int):
    goal = rng.uniform(0.2 * size, 0.8 * size, size=2)
    rgb = np.full((size, size, 3), 30, dtype=np.uint8)
    half = max(1, size // 16)
    r, c = int(goal[1]), int(goal[0])
    rgb[max(0, r - half) : r + half + 1, max(0, c - half) : c + half + 1] = (230, 60, 40)
    depth = np.full((size, size), 1.5, dtype=np.float32)
    depth[max(0, r - half) : r + half + 1, max(0, c - half) : c + half + 1] = 1.3
    s = np.linspace(0.0, 1.0, length)[:, None]
    start = np.array([0.5 * size, 0.9 * size])
    uv = start + s * (goal - start)
    z = 1.0 + 0.3 * s
    r6d = np.tile([1.0, 0.0, 0.0, 0.0, 1.0, 0.0], (length, 1)) + 0.01 * rng.standard_normal((length, 6))
    g = (s > 0.5).astype(np.float64)
    motion = np.concatenate([uv, z, r6d, g], axis=1).astype(np.float32)
    return rgb, depth, motion


def write_synthetic_dataset(path: str, train: int = 32, test: int = 8, image_size: int = 64, motion_length: int = 16,
                            seed: int = 0, task: str = "synthetic-v0") -> str:
    rng = np.random.default_rng(seed)
    focal = image_size * 1.2
    intrinsics = np.array([[focal, 0, (image_size - 1) / 2], [0, focal, (image_size - 1) / 2], [0, 0, 1]])
    with h5py.File(path, "w") as f:
        f.attrs.update(
            schema_version=2, task=task, camera_name="synthetic", image_size=image_size, motion_length=motion_length,
            seed_base=seed, collection=json.dumps({"synthetic": True, "train": train, "test": test, "motion_point": "mocap"}),
            versions=json.dumps({"r2diff": "synthetic"}),
        )
        f["camera/intrinsics"] = intrinsics
        f["camera/extrinsics"] = np.eye(4)
        for split, count, base in (("train", train, 0), ("test", test, 100000)):
            episodes = [_episode(rng, image_size, motion_length) for _ in range(count)]
            g = f.create_group(split)
            g["rgb"] = np.stack([e[0] for e in episodes])
            g["depth"] = np.stack([e[1] for e in episodes])
            g["motion"] = np.stack([e[2] for e in episodes])
            g["seed"] = np.arange(base + seed, base + seed + count, dtype=np.int64)
            g["length"] = rng.integers(40, 150, size=count).astype(np.int32)
    return path
