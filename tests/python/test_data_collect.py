"""Collection and storage: what a small dataset holds, its checks, atomic writes and --resume."""

import hashlib
import json
import os
import signal
import subprocess
import sys
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import h5py
import numpy as np
import pytest

from r2diff.data import camera as C
from r2diff.data import collect, sim, storage

SIZE = 48


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    path = str(tmp_path_factory.mktemp("data") / "reach.h5")
    result = collect.collect("reach-v3", path, train=4, test=2, image_size=SIZE, motion_length=20, seed_base=100,
                             progress=False)
    return path, result


def test_collected_file_follows_the_contract(dataset):
    path, result = dataset
    assert storage.check(path) == []
    with h5py.File(path, "r") as f:
        assert f.attrs["schema_version"] == 2 and f.attrs["task"] == "reach-v3"
        assert json.loads(f.attrs["collection"])["motion_point"] == "mocap"
        assert f.attrs["image_size"] == SIZE and f.attrs["motion_length"] == 20 and f.attrs["seed_base"] == 100
        assert json.loads(f.attrs["collection"])["train"] == 4
        assert set(json.loads(f.attrs["versions"])) >= {"r2diff", "metaworld", "mujoco", "gymnasium", "numpy"}
        assert f["train/rgb"].shape == (4, SIZE, SIZE, 3) and f["train/rgb"].dtype == np.uint8
        assert f["test/depth"].shape == (2, SIZE, SIZE) and f["test/depth"].dtype == np.float32
        assert f["train/motion"].shape == (4, 20, 10) and f["train/seed"].dtype == np.int64
        train, test = set(f["train/seed"][()].tolist()), set(f["test/seed"][()].tolist())
    assert not train & test
    assert result["train"]["episodes"] == 4 and result["test"]["episodes"] == 2


def test_stored_episode_rebuilds_and_matches_its_motion(dataset):
    path, _ = dataset
    cam = storage.read_camera(path)
    with h5py.File(path, "r") as f:
        g = f["train"]
        rand_vec, qpos, motion = g["rand_vec"][1], g["start_qpos"][1], g["motion"][1]
        start, length = int(g["traj_start"][1]), int(g["length"][1])
        hand = g["traj/hand_pos"][start:start + length + 1]
        mocap = g["traj/mocap_pos"][start:start + length + 1]
        command = g["traj/gripper_command"][start:start + length + 1]
        rgb, depth, goal = g["rgb"][1], g["depth"][1], g["goal_pos"][1]
    env = sim.make_env("reach-v3", "corner", SIZE)
    try:
        sim.reset_to(env, rand_vec)
        np.testing.assert_array_equal(env.data.qpos, qpos)
        np.testing.assert_array_equal(sim.goal_pos(env), goal)
        again_rgb, again_depth = C.render_rgbd(env, "corner")
        np.testing.assert_array_equal(again_rgb, rgb)
        np.testing.assert_allclose(again_depth, depth, atol=1e-6)
        np.testing.assert_allclose(cam.extrinsics, C.camera_model(env.model, env.data, "corner", SIZE, SIZE).extrinsics)
    finally:
        env.close()
    # The motion follows the commanded (mocap) position: its first and last states are the demo's first and
    # last mocap positions, which the hand trails while it moves.
    np.testing.assert_allclose(cam.backproject(motion[[0, -1], :3].astype(np.float64)), mocap[[0, -1]], atol=1e-5)
    lag = np.linalg.norm(mocap - hand, axis=1)
    assert lag.max() > 0.01 and np.abs(np.diff(mocap, axis=0)).max() <= 0.01 + 1e-9  # 1 cm a step per axis
    # g is the expert's gripper command mapped to [0, 1] with 1 = open (command -1).
    assert motion[0, 9] == pytest.approx((1 - command[0]) / 2)
    assert motion[-1, 9] == pytest.approx((1 - command[-1]) / 2)


def _copy(path, to):
    with open(path, "rb") as src, open(to, "wb") as dst:
        dst.write(src.read())
    return str(to)


def test_check_names_each_problem(dataset, tmp_path):
    path, _ = dataset
    broken = _copy(path, tmp_path / "broken.h5")
    with h5py.File(broken, "a") as f:
        f["train/motion"][0, 3, 0] = np.nan
        f["test/seed"][0] = f["train/seed"][2]
        f["train/depth"][1, 0, 0] = -1.0
    problems = storage.check(broken)
    assert any("train/motion has 1 NaN" in p for p in problems)
    assert any("train and test share 1 seeds" in p for p in problems)
    assert any("train/depth has non-positive" in p for p in problems)
    assert len(problems) == 3


def test_schema_1_files_still_read_as_hand_motions(dataset, tmp_path):
    """A dataset written before the commanded position was stored: no traj/mocap_pos, motions of the hand."""
    path, _ = dataset
    old = _copy(path, tmp_path / "old.h5")
    with h5py.File(old, "a") as f:
        f.attrs["schema_version"] = 1
        collection = json.loads(f.attrs["collection"])
        f.attrs["collection"] = json.dumps(dict(collection, motion_point="hand"))
        for split in storage.SPLITS:
            del f[split]["traj/mocap_pos"]
    assert storage.check(old) == []
    assert storage.read_stored_split(old, "test").motion_point == "hand"
    assert "motion follows hand" in storage.info(old)
    with h5py.File(old, "a") as f:
        f.attrs["collection"] = json.dumps(dict(collection, motion_point="mocap"))
    assert any("schema 1 allows hand" in p for p in storage.check(old))


def test_collect_refuses_to_overwrite_without_asking(dataset):
    path, _ = dataset
    with pytest.raises(FileExistsError, match="--overwrite"):
        collect.collect("reach-v3", path, train=1, test=1, image_size=SIZE, progress=False)
    with pytest.raises(ValueError, match="unknown Meta-World v3 task 'reach-v9'"):
        collect.collect("reach-v9", path + ".x", train=1, test=1, progress=False)


def _digest(path):
    with open(path, "rb") as f:
        return hashlib.sha256(f.read()).hexdigest()


def test_killed_collection_keeps_old_file_and_resumes(dataset, tmp_path, monkeypatch):
    reference, _ = dataset
    out = _copy(reference, tmp_path / "reach.h5")
    before = _digest(out)
    # Commit after every episode so that the kill lands between commits.
    command = [sys.executable, "-c",
               "import sys; from r2diff.data import collect; collect.COMMIT_EVERY = 1; "
               "from r2diff.cli import main; sys.exit(main(sys.argv[1:]))",
               "collect", "--task", "reach-v3", "--out", out, "--train", "40", "--test", "2", "--image-size",
               str(SIZE), "-T", "20", "--seed-base", "100", "--overwrite", "--no-progress"]
    proc = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    partial = storage.partial_path(out)
    deadline = time.time() + 120
    committed = 0
    while time.time() < deadline and committed < 3:
        time.sleep(0.5)
        try:
            with h5py.File(partial, "r", locking=False) as f:
                committed = int(f["train"].attrs["episodes"])
        except (OSError, KeyError):
            pass
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert committed >= 3, "the collection never committed an episode"
    assert _digest(out) == before, "a killed collection changed the existing file"
    assert os.path.exists(partial)

    with pytest.raises(ValueError, match=r"other parameters.*'seed_base': \(100, 7\)"):
        collect.collect("reach-v3", out, train=40, test=2, image_size=SIZE, motion_length=20, seed_base=7,
                        resume=True, overwrite=True, progress=False)
    result = collect.collect("reach-v3", out, train=40, test=2, image_size=SIZE, motion_length=20,
                             seed_base=100, resume=True, overwrite=True, progress=False)
    assert not os.path.exists(partial)
    assert result["train"]["episodes"] == 40
    assert storage.check(out) == []
    with h5py.File(out, "r") as f, h5py.File(reference, "r") as ref:
        # The resumed file starts with the same episodes an uninterrupted run stores.
        np.testing.assert_array_equal(f["train/seed"][:4], ref["train/seed"][()])
        np.testing.assert_array_equal(f["train/motion"][:4], ref["train/motion"][()])
        np.testing.assert_array_equal(f["test/seed"][()], ref["test/seed"][()])
        assert len(np.unique(f["train/seed"][()])) == 40


def test_parallel_collection_matches_serial(dataset, tmp_path):
    reference, _ = dataset
    out = str(tmp_path / "parallel.h5")
    collect.collect("reach-v3", out, train=4, test=2, image_size=SIZE, motion_length=20, seed_base=100, workers=2,
                    progress=False)
    with h5py.File(out, "r") as f, h5py.File(reference, "r") as ref:
        for name in ("seed", "motion", "rgb", "rand_vec"):
            np.testing.assert_array_equal(f[f"train/{name}"][()], ref[f"train/{name}"][()])


def test_every_task_has_a_policy():
    assert len(sim.policy_table()) == len(sim.task_classes()) == 50
    assert sim.policy_table()["peg-insert-side-v3"].__name__ == "SawyerPegInsertionSideV3Policy"
    assert sim.policy_table()["door-open-v3"].__name__ == "SawyerDoorOpenV3Policy"


def test_dataset_and_replay_commands(dataset, tmp_path, capsys):
    from r2diff import cli

    path, _ = dataset
    assert cli.main(["dataset", "info", path]) == 0
    assert "train 4 episodes, 0 expert failures" in capsys.readouterr().out
    assert cli.main(["dataset", "check", path]) == 0
    png = tmp_path / "show.png"
    assert cli.main(["dataset", "show", path, "--split", "test", "--index", "1", "--out", str(png)]) == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert cli.main(["dataset", "show", path, "--index", "9", "--out", str(png)]) == 2
    assert "index 9 is outside train (0..3)" in capsys.readouterr().err
    # T = 20 is coarse for the default pace; reach still succeeds at one step per waypoint.
    assert cli.main(["replay", path, "--split", "test", "--no-progress", "--strips", "1",
                     "--strip-dir", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "reach-v3 test (motion follows the mocap, mode commanded): replay success 100.0% of 2 episodes" in out
    assert (tmp_path / "reach-v3-test-0.png").exists()


def test_bad_files_are_one_line_and_exit_2(dataset, tmp_path, capsys):
    """Every command that reads a dataset or writes a file, given what a new user might give it."""
    path, _ = dataset
    not_hdf5 = tmp_path / "notes.h5"
    not_hdf5.write_text("not a dataset")
    old = tmp_path / "old.h5"
    with h5py.File(old, "w") as f:
        f.attrs["schema_version"] = 0
    foreign = tmp_path / "foreign.h5"
    with h5py.File(foreign, "w") as f:
        f["x"] = np.zeros(3)
    a_file = tmp_path / "a-file"
    a_file.write_text("")
    readers = [["dataset", "info"], ["dataset", "show", "--out", str(tmp_path / "x.png")], ["replay", "--no-progress"],
               ["schedule"], ["train", "--out", str(tmp_path / "run"), "--iterations", "1", "--data"],
               ["baseline", "dp", "--out", str(tmp_path / "dp"), "--iterations", "1", "--data"],
               ["baseline", "vinn", "--out", str(tmp_path / "vinn"), "--iterations", "1", "--data"]]
    bad = [(str(tmp_path), "is a directory"), (str(tmp_path / "missing.h5"), "no such dataset"),
           (str(not_hdf5), "not an HDF5 file"), (str(old), "dataset schema 0"), (str(foreign), "not an r2diff dataset")]
    cases = [(command + [bad_path], message) for command in readers for bad_path, message in bad]
    cases += [
        (["dataset", "check", str(tmp_path)], "is a directory"),
        (["dataset", "show", path, "--out", str(tmp_path / "no" / "x.png")], "does not exist"),
        (["dataset", "show", path, "--out", str(a_file / "x.png")], "is a file, not a folder"),
        (["dataset", "show", path, "--out", str(tmp_path)], "is a directory"),
        (["collect", "--task", "reach-v3", "--out", str(a_file / "x.h5"), "--train", "1", "--test", "1"], "is a file, not a folder"),
        (["collect", "--task", "reach-v3", "--out", path, "--train", "1", "--test", "1"], "exists"),
        (["eval", "--data", str(not_hdf5), "--methods", "replay", "--out", str(tmp_path / "e.json")], "not an HDF5 file"),
    ]
    from r2diff import cli

    for args, message in cases:
        code = cli.main(args)  # an uncaught exception (a traceback for the user) fails the test here
        err = capsys.readouterr().err
        assert code == 2 and len(err.strip().splitlines()) == 1 and message in err, (args, err[-1500:])
    assert not any((tmp_path / name).exists() for name in ("x.png", "run", "e.json", "dp", "vinn"))
