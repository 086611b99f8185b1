"""The open-loop executor: replaying an expert's motion succeeds; a wrong motion does not; the motion codec."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import pytest

from r2diff.data import camera as C
from r2diff.data import motion as M
from r2diff.data import sim
from r2diff.data.episode import run_expert
from r2diff.data.executor import Controller, Executor, frame_strip

SIZE = 48


@pytest.mark.parametrize("task", ["push-v3", "drawer-open-v3"])
def test_replaying_expert_motion_succeeds_and_a_still_one_fails(task):
    env = sim.make_env(task, "corner", SIZE)
    cam = C.camera_model(env.model, env.data, "corner", SIZE, SIZE)
    try:
        episode = next(e for e in (run_expert(env, task, s, "corner", cam, 100, 10) for s in range(10)) if e["success"])
    finally:
        env.close()
    executor = Executor(task, camera_name="corner", image_size=SIZE)
    try:
        result = executor.run(episode["motion"], episode["rand_vec"], cam, frames=4)
        assert result.success and result.success_step <= result.steps
        assert len(result.frames) == 4 and result.frames[0].shape == (SIZE, SIZE, 3)
        assert frame_strip(result.frames).shape == (SIZE, 4 * SIZE + 6, 3)
        # Standing still at the start never solves the task.
        still = np.repeat(episode["motion"][:1], len(episode["motion"]), axis=0)
        assert not executor.run(still, episode["rand_vec"], cam).success
    finally:
        executor.close()


def test_motion_encode_decode_round_trip():
    env = sim.make_env("reach-v3")
    cam = C.camera_model(env.model, env.data, "corner", 64, 64)
    env.close()
    rng = np.random.default_rng(1)
    hand = np.array([0.0, 0.6, 0.2]) + rng.uniform(-0.1, 0.1, size=(31, 3))
    rot = np.repeat(np.array([[1.0, 0, 0], [0, -1, 0], [0, 0, -1]])[None], 31, axis=0)
    command = np.sign(rng.normal(size=31))
    motion = M.encode(cam, hand, rot, command, 31)  # as many states as steps + 1: no resampling
    positions, rotations, g = M.decode(cam, motion)
    np.testing.assert_allclose(positions, hand, atol=1e-5)
    np.testing.assert_allclose(rotations, rot, atol=1e-5)
    np.testing.assert_allclose(g, (1 - command) / 2)


def test_resample_is_linear_in_time():
    values = np.arange(11, dtype=float) ** 2  # steps 0..10
    out = M.resample(values, 6)  # instants 0, 2, 4, ..., 10 land on steps
    np.testing.assert_allclose(out, [0, 4, 16, 36, 64, 100])
    np.testing.assert_allclose(M.resample(values, 21)[1], 0.5)  # halfway between steps 0 and 1


def test_bad_motion_and_controller_are_refused():
    env = sim.make_env("reach-v3")
    cam = C.camera_model(env.model, env.data, "corner", 64, 64)
    env.close()
    with pytest.raises(ValueError, match=r"\(T, 10\)"):
        M.decode(cam, np.zeros((5, 9)))
    bad = np.ones((5, 10))
    bad[2, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        M.decode(cam, bad)
    with pytest.raises(ValueError, match="kp > 0"):
        Controller(kp=0)
