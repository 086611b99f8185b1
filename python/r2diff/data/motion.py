"""Motions: T states [u, v, z, r6d(6), g] resampled from a full-rate demonstration, and back to the world.

The motion follows the hand body (`hand`, the point the mocap drives and the executor tracks); the
fingertip centre (`tcp_center`) is stored at full rate beside it. The demonstration's L + 1 states (before
the first step and after each of the L steps) are resampled at T instants evenly spaced in time,
t_i = i * L / (T - 1), by linear interpolation between neighbouring steps, of the hand's world position
(then projected, so every waypoint lies on the demonstrated 3-D path), of the camera-frame rotation's two
columns and of g. g is the expert's gripper command mapped to [0, 1] (1 = open): g = (1 - a) / 2 for the
command a in [-1, 1] applied from that state on (the last state keeps the last command).
"""

from __future__ import annotations

import numpy as np

from r2diff.data.camera import Camera
from r2diff.motion_state import GRIP, ROT, STATE_DIM, UV, Z, rot6d, rot6d_to_matrix  # noqa: F401 (the layout, re-exported)


def resample(values: np.ndarray, length: int) -> np.ndarray:
    """(L + 1, ...) values at steps 0..L -> (length, ...) at `length` instants evenly spaced over [0, L]."""
    values = np.asarray(values, dtype=np.float64)
    if values.shape[0] < 2:
        raise ValueError("a demonstration needs at least one step to be resampled")
    if length < 2:
        raise ValueError(f"motion length must be at least 2, got {length}")
    times = np.linspace(0.0, values.shape[0] - 1, length)
    low = np.minimum(np.floor(times).astype(int), values.shape[0] - 2)
    frac = (times - low).reshape((-1,) + (1,) * (values.ndim - 1))
    return values[low] * (1.0 - frac) + values[low + 1] * frac


def gripper_command_to_g(command: np.ndarray) -> np.ndarray:
    return np.clip((1.0 - np.asarray(command, dtype=np.float64)) / 2.0, 0.0, 1.0)


def g_to_gripper_command(g: np.ndarray) -> np.ndarray:
    return 1.0 - 2.0 * np.clip(np.asarray(g, dtype=np.float64), 0.0, 1.0)


def encode(camera: Camera, hand_pos: np.ndarray, hand_rot: np.ndarray, gripper_command: np.ndarray,
           length: int) -> np.ndarray:
    """Full-rate hand positions (L+1, 3), rotations (L+1, 3, 3), commands (L+1,) -> motion (length, 10)."""
    positions = resample(hand_pos, length)
    rotations = resample(rot6d(camera.rotation_to_camera(hand_rot)), length)
    g = resample(gripper_command_to_g(gripper_command), length)
    return np.concatenate([camera.project(positions), rotations, g[:, None]], axis=1).astype(np.float32)


def decode(camera: Camera, motion: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Motion (T, 10) -> world hand positions (T, 3), world rotations (T, 3, 3), g (T,)."""
    motion = np.asarray(motion, dtype=np.float64)
    if motion.ndim != 2 or motion.shape[1] != STATE_DIM:
        raise ValueError(f"a motion is (T, {STATE_DIM}) [u, v, z, r6d, g]; got shape {motion.shape}")
    if not np.all(np.isfinite(motion)):
        raise ValueError("the motion contains NaN or infinite values")
    if np.any(motion[:, Z] <= 0):
        raise ValueError("the motion has a state with camera depth z <= 0")
    positions = camera.backproject(motion[:, :3])
    rotations = camera.rotation_to_world(rot6d_to_matrix(motion[:, ROT]))
    return positions, rotations, np.clip(motion[:, GRIP], 0.0, 1.0)
