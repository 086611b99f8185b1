import numpy as np
import pytest

from r2diff.motion_state import rot6d, rot6d_to_matrix, rot6d_transposed
from r2diff.schedule import Normaliser


def random_rotations(count: int, seed: int = 0) -> np.ndarray:
    q, _ = np.linalg.qr(np.random.default_rng(seed).normal(size=(count, 3, 3)))
    return q * np.sign(np.linalg.det(q))[:, None, None]


def test_rot6d_round_trip():
    q = random_rotations(5)
    np.testing.assert_allclose(rot6d_to_matrix(rot6d(q)), q, atol=1e-12)
    assert rot6d(q)[0].tolist() == [q[0, 0, 0], q[0, 1, 0], q[0, 2, 0], q[0, 0, 1], q[0, 1, 1], q[0, 2, 1]]


def test_transposed_6d_is_the_first_two_rows():
    q = random_rotations(7, seed=1)
    rows = np.concatenate([q[:, 0, :], q[:, 1, :]], axis=-1)  # pytorch3d's matrix_to_rotation_6d
    np.testing.assert_allclose(rot6d_transposed(rot6d(q)), rows, atol=1e-12)
    np.testing.assert_allclose(rot6d_transposed(rows), rot6d(q), atol=1e-12)


def test_normaliser_in_rows_converts_at_both_ends():
    q = random_rotations(4, seed=2)
    motion = np.zeros((4, 10))
    motion[:, :3] = [[10, 20, 0.5]]
    motion[:, 3:9] = rot6d(q)
    motion[:, 9] = 1.0
    lo, hi = np.array([0, 0, -1, *[-1] * 6, -1.0]), np.array([255, 255, 1, *[1] * 6, 1.0])
    rows = Normaliser(lo, hi, rotation_6d="rows")
    x = rows.normalise(motion)
    np.testing.assert_allclose(x[:, 3:9], np.concatenate([q[:, 0, :], q[:, 1, :]], axis=-1), atol=1e-12)
    np.testing.assert_allclose(x[:, 0], 2 * 10 / 255 - 1)
    np.testing.assert_allclose(rows.denormalise(x), motion, atol=1e-12)
    np.testing.assert_allclose(Normaliser(lo, hi).normalise(motion)[:, 3:9], motion[:, 3:9])
    with pytest.raises(ValueError, match="rotation_6d"):
        Normaliser(lo, hi, rotation_6d="quaternion")
