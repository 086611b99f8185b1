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


def _expert(task, point, motion_length=100):
    env = sim.make_env(task, "corner", SIZE)
    cam = C.camera_model(env.model, env.data, "corner", SIZE, SIZE)
    try:
        episode = next(e for e in (run_expert(env, task, s, "corner", cam, motion_length, 10, point) for s in range(10))
                       if e["success"])
    finally:
        env.close()
    return episode, cam


@pytest.mark.parametrize("task, mode, point", [("push-v3", "hand", "hand"), ("drawer-open-v3", "hand", "hand"),
                                               ("push-v3", "mocap", "hand"), ("push-v3", "auto", "mocap"),
                                               ("sweep-into-v3", "commanded", "mocap")])
def test_replaying_expert_motion_succeeds_and_a_still_one_fails(task, mode, point):
    episode, cam = _expert(task, point)
    executor = Executor(task, Controller(mode=mode), camera_name="corner", image_size=SIZE, motion_point=point)
    try:
        result = executor.run(episode["motion"], episode["rand_vec"], cam, frames=4, duration=episode["length"])
        # Commanded: the mocap lags the plan only where the 1 cm a step limit binds, which an expert never exceeds.
        assert (0 < result.tracking_error < 0.05) if point == "hand" else result.tracking_error < 1e-3
        assert result.success and result.success_step <= result.steps
        # Pushed and pulled objects stay where the task wants them; sweep-into-v3's expert ends without success
        # at its last step (that task's success is transient), so the last step is not a measure for every task.
        assert result.final_success == (task != "sweep-into-v3")
        assert len(result.frames) == 4 and result.frames[0].shape == (SIZE, SIZE, 3)
        assert frame_strip(result.frames).shape == (SIZE, 4 * SIZE + 6, 3)
        # Standing still at the start never solves the task.
        still = np.repeat(episode["motion"][:1], len(episode["motion"]), axis=0)
        assert not executor.run(still, episode["rand_vec"], cam).success
    finally:
        executor.close()


def test_a_motion_that_leaves_the_goal_succeeds_only_at_some_step():
    episode, cam = _expert("reach-v3", "hand")
    executor = Executor("reach-v3", Controller(mode="hand"), camera_name="corner", image_size=SIZE, motion_point="hand")
    try:
        there_and_back = np.concatenate([episode["motion"], episode["motion"][::-1]])
        result = executor.run(there_and_back, episode["rand_vec"], cam, duration=2 * episode["length"])
        assert result.success and not result.final_success
    finally:
        executor.close()


def test_commanded_replay_of_the_unresampled_path_is_the_experts_run():
    """With one state per demo step and the demo's length as duration, mode commanded sends the expert's own
    mocap moves (up to float32 rounding of the stored motion): Meta-World succeeds at the expert's success step
    (give or take the one step such rounding can shift a contact by) and the hand retraces its path."""
    env = sim.make_env("push-v3", "corner", SIZE)
    cam = C.camera_model(env.model, env.data, "corner", SIZE, SIZE)
    try:
        episode = next(e for e in (run_expert(env, "push-v3", s, "corner", cam, 100, 10) for s in range(10)) if e["success"])
    finally:
        env.close()
    states = episode["length"] + 1
    motion = M.encode(cam, episode["mocap_pos"], np.repeat(M.decode(cam, episode["motion"])[1][:1], states, axis=0),
                      episode["gripper_command"], states)
    executor = Executor("push-v3", Controller(hold_steps=0), motion_point="mocap")
    try:
        result = executor.run(motion, episode["rand_vec"], cam, duration=episode["length"])
        assert abs(result.success_step - episode["success_step"]) <= 1 and result.steps == episode["length"]
        assert result.tracking_error < 1e-6
        np.testing.assert_allclose(sim.hand_pos(executor.env), episode["hand_pos"][-1], atol=1e-3)
    finally:
        executor.close()


def test_executor_refuses_a_mode_that_does_not_suit_the_motion():
    with pytest.raises(ValueError, match="cannot execute motions that follow the mocap"):
        Executor("reach-v3", Controller(mode="hand"), motion_point="mocap")
    with pytest.raises(ValueError, match="follow the hand; use hand or mocap"):
        Executor("reach-v3", Controller(mode="commanded"), motion_point="hand")
    executor = Executor("reach-v3", motion_point="mocap")
    try:
        assert executor.controller.mode == "commanded"
        with pytest.raises(ValueError, match="duration must be a positive"):
            executor.run(np.ones((5, 10)), np.zeros(6), None, duration=0)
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


def test_replay_table_records_resumes_and_replays_again_under_other_settings(tmp_path, capsys):
    """Each task leaves a record; a rerun with the same settings takes it (no simulator), other executor
    settings replay the same dataset again. Tracking error is the executor's own measure."""
    import json

    from r2diff.cli import main

    args = ["replay-table", "--tasks", "reach-v3", "--train", "1", "--test", "2", "--image-size", "32", "--jobs", "1",
            "--data-dir", str(tmp_path / "data"), "--records", str(tmp_path / "records"), "--out", str(tmp_path / "table.md")]
    assert main(args) == 0
    record = json.loads((tmp_path / "records" / "reach-v3.json").read_text())
    assert record["expert_kept"] == 3 and record["replay"]["episodes"] == 2
    assert record["replay"]["success_rate"] == 1.0 and record["replay"]["mean_tracking_error"] < 1e-3
    assert record["replay"]["mode"] == "commanded" and record["settings"]["motion_point"] == "mocap"
    table = (tmp_path / "table.md").read_text()
    assert "| reach-v3 | 3 / 3 | 100% of 2 |" in table and "1 of 1 tasks replay at >= 95 %" in table
    assert "mode commanded" in table
    stamp = (tmp_path / "records" / "reach-v3.json").stat().st_mtime_ns
    assert main(args) == 0
    assert (tmp_path / "records" / "reach-v3.json").stat().st_mtime_ns == stamp  # restored, not rerun
    assert main(args + ["--kp", "5"]) == 0
    again = json.loads((tmp_path / "records" / "reach-v3.json").read_text())
    assert again["settings"]["controller"]["kp"] == 5.0
    assert json.loads((tmp_path / "table.json").read_text())["settings"]["controller"]["kp"] == 5.0
    assert main(args[:2] + ["nope-v3"] + args[3:]) == 2
    assert "not among the" in capsys.readouterr().err
