"""Pinhole model of a fixed MuJoCo camera, in the OpenCV convention, for the image as stored.

Conventions (docs/data.md, "Camera"):
- Pixel (u, v): u to the right, v down, the centre of the top-left pixel at (0, 0); so for a W x H image the
  principal point is ((W - 1) / 2, (H - 1) / 2) and f = (H / 2) / tan(fovy / 2).
- Extrinsics: world -> camera 4x4, camera axes x right, y down, z forward (depth). MuJoCo cameras look
  along their -z with +y up, so R = diag(1, -1, -1) @ cam_xmat.T.
- Meta-World's corner cameras are mounted with their up axis pointing at the floor, so their raw image is
  upside down. Such an image is turned 180 degrees (both axes reversed) once, when it is rendered, and the
  camera model is turned with it (x and y negated): the stored image and the stored extrinsics then
  describe the same proper, upright camera. A camera needs the turn exactly when its up axis has a
  negative world-z component.
- Depth: Gymnasium returns the OpenGL depth buffer (non-linear, in [0, 1]); it is converted to metres of
  camera z with MuJoCo's near and far clipping planes.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # MuJoCo is needed only to model a simulator camera; the pinhole model works without it
    import mujoco

# OpenCV axes from MuJoCo camera axes (x right, y up, z backward).
_CV_FROM_MJ = np.diag([1.0, -1.0, -1.0])
# The 180-degree turn about the optical axis applied to upside-down cameras.
_TURN = np.diag([-1.0, -1.0, 1.0])


@dataclass(frozen=True)
class Camera:
    """Intrinsics K (3x3, pixels of the stored image) and world->camera extrinsics (4x4) of one camera."""

    intrinsics: np.ndarray
    extrinsics: np.ndarray
    width: int
    height: int

    @property
    def rotation(self) -> np.ndarray:
        return self.extrinsics[:3, :3]

    @property
    def translation(self) -> np.ndarray:
        return self.extrinsics[:3, 3]

    def world_to_camera(self, points: np.ndarray) -> np.ndarray:
        """(..., 3) world points -> (..., 3) camera-frame points."""
        points = np.asarray(points, dtype=np.float64)
        return points @ self.rotation.T + self.translation

    def project(self, points: np.ndarray) -> np.ndarray:
        """(..., 3) world points -> (..., 3) [u, v, z]: pixel coordinates and camera depth in metres."""
        cam = self.world_to_camera(points)
        z = cam[..., 2]
        if np.any(z <= 0):
            raise ValueError("a point lies behind the camera (z <= 0); it has no image position")
        uv = cam[..., :2] / z[..., None] * np.diag(self.intrinsics)[:2] + self.intrinsics[:2, 2]
        return np.concatenate([uv, z[..., None]], axis=-1)

    def backproject(self, uvz: np.ndarray) -> np.ndarray:
        """(..., 3) [u, v, z] -> (..., 3) world points; the inverse of `project`."""
        uvz = np.asarray(uvz, dtype=np.float64)
        z = uvz[..., 2:3]
        xy = (uvz[..., :2] - self.intrinsics[:2, 2]) / np.diag(self.intrinsics)[:2] * z
        cam = np.concatenate([xy, z], axis=-1)
        return (cam - self.translation) @ self.rotation

    def rotation_to_camera(self, world_rotations: np.ndarray) -> np.ndarray:
        """(..., 3, 3) rotation matrices in the world frame -> the same rotations in the camera frame."""
        return self.rotation @ np.asarray(world_rotations, dtype=np.float64)

    def rotation_to_world(self, camera_rotations: np.ndarray) -> np.ndarray:
        return self.rotation.T @ np.asarray(camera_rotations, dtype=np.float64)


def camera_id(model: mujoco.MjModel, name: str) -> int:
    import mujoco

    cam = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, name)
    if cam < 0:
        names = [model.camera(i).name for i in range(model.ncam)]
        raise ValueError(f"no camera named {name!r} in this scene; the cameras are: {', '.join(names)}")
    return cam


def is_upside_down(data: mujoco.MjData, cam: int) -> bool:
    """True when the camera's up axis (MuJoCo +y) points below the horizon, so its raw image is upside down."""
    return bool(data.cam_xmat[cam].reshape(3, 3)[2, 1] < 0)


def camera_model(model: mujoco.MjModel, data: mujoco.MjData, name: str, width: int, height: int) -> Camera:
    """The stored (upright) camera for a fixed MuJoCo camera rendered at width x height."""
    import mujoco

    cam = camera_id(model, name)
    if model.cam_mode[cam] != mujoco.mjtCamLight.mjCAMLIGHT_FIXED:
        raise ValueError(f"camera {name!r} moves with a body; the dataset needs a fixed camera")
    mujoco.mj_kinematics(model, data)
    mujoco.mj_camlight(model, data)
    rotation = _CV_FROM_MJ @ data.cam_xmat[cam].reshape(3, 3).T
    if is_upside_down(data, cam):
        rotation = _TURN @ rotation
    extrinsics = np.eye(4)
    extrinsics[:3, :3] = rotation
    extrinsics[:3, 3] = -rotation @ data.cam_xpos[cam]
    focal = 0.5 * height / np.tan(np.deg2rad(model.cam_fovy[cam]) / 2)
    intrinsics = np.array([[focal, 0.0, (width - 1) / 2], [0.0, focal, (height - 1) / 2], [0.0, 0.0, 1.0]])
    return Camera(intrinsics, extrinsics, width, height)


def depth_buffer_to_metres(buffer: np.ndarray, model: mujoco.MjModel) -> np.ndarray:
    """OpenGL depth buffer values in [0, 1] -> camera z in metres (MuJoCo's near/far planes scale with extent)."""
    extent = model.stat.extent
    near = model.vis.map.znear * extent
    far = model.vis.map.zfar * extent
    buffer = np.asarray(buffer, dtype=np.float64)
    return (near / (1.0 - buffer * (1.0 - near / far))).astype(np.float32)


def render_rgbd(env, name: str) -> tuple[np.ndarray, np.ndarray]:
    """Render the env's current state from its camera: upright RGB uint8 (H, W, 3) and depth metres (H, W).

    The env must have been created with render_mode="rgb_array" and camera_name=name.
    """
    rgb, buffer = env.mujoco_renderer.render("rgbd_tuple")
    depth = depth_buffer_to_metres(buffer, env.model)
    if is_upside_down(env.data, camera_id(env.model, name)):
        rgb, depth = rgb[::-1, ::-1], depth[::-1, ::-1]
    return np.ascontiguousarray(rgb, dtype=np.uint8), np.ascontiguousarray(depth, dtype=np.float32)
