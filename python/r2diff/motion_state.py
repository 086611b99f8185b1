"""The state of one motion waypoint, the dataset contract shared by every stage and the engine
(include/r2diff/motion_state.hpp): [u, v, z, r6d (6), g] — pixel position and camera depth of the hand,
its camera-frame rotation as the first two columns of the rotation matrix, and the grasp (1 = open)."""

import numpy as np

STATE_DIM = 10
U, V, Z, GRIP = 0, 1, 2, 9
UV, ROT = slice(U, V + 1), slice(3, 9)

# How a network's 6-D rotation reads: our datasets store the first two columns of the matrix; the authors'
# R2-Diff stores the first two rows (pytorch3d's matrix_to_rotation_6d). A model's config names its own.
ROTATION_COLUMNS, ROTATION_ROWS = "columns", "rows"
ROTATION_CONVENTIONS = (ROTATION_COLUMNS, ROTATION_ROWS)


def rot6d(rotations: np.ndarray) -> np.ndarray:
    """(..., 3, 3) -> (..., 6): the first two columns, [R00, R10, R20, R01, R11, R21]."""
    rotations = np.asarray(rotations)
    return np.concatenate([rotations[..., :, 0], rotations[..., :, 1]], axis=-1)


def rot6d_to_matrix(r6: np.ndarray) -> np.ndarray:
    """(..., 6) -> (..., 3, 3) by Gram-Schmidt on the two stored columns."""
    r6 = np.asarray(r6, dtype=np.float64)
    a, b = r6[..., :3], r6[..., 3:]
    x = a / np.linalg.norm(a, axis=-1, keepdims=True)
    b = b - np.sum(x * b, axis=-1, keepdims=True) * x
    y = b / np.linalg.norm(b, axis=-1, keepdims=True)
    z = np.cross(x, y)
    return np.stack([x, y, z], axis=-1)


def rot6d_transposed(r6: np.ndarray) -> np.ndarray:
    """(..., 6) -> (..., 6): the 6-D form of the transposed rotation, i.e. rows <-> columns.

    Gram-Schmidt on the two stored vectors, then the first two columns of the transpose (= the first two
    rows of the matrix). Its own inverse on rotations; a non-orthonormal input is orthonormalised first, as
    both conventions' readers do."""
    return rot6d(np.swapaxes(rot6d_to_matrix(r6), -1, -2))
