"""LeRobot v3.0 in and out: a collected Meta-World dataset survives export -> import; a LeRobot dataset written here by
an independent writer (pyarrow and PyAV, not the exporter) of a synthetic scene with a known camera imports to the
motions its camera gives, trains, exports and predicts in the C++ engine; every bad input is one line, exit 2,
nothing written."""

import io
import json
import math
import os

import av
import h5py
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from r2diff import cli
from r2diff.data import collect, storage

TINY = {"image_size": 32, "dims": [8, 16, 32, 64], "feature_dim": 16, "num_layers": 1, "num_heads": 2, "ff_dim": 32}


def psnr(a, b):
    return 10 * np.log10(255.0**2 / np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2))


def train_export_predict(data, root):
    """A few iterations on `data`, the model file, and one prediction by the C++ engine of a test image."""
    from r2diff import _engine
    from r2diff.model.train import TrainOptions, train

    train(TrainOptions(data=data, out=str(root / "run"), iterations=3, batch_size=4, checkpoint_every=3, diffusion_steps=20,
                       progress=False, model_overrides=TINY))
    model = str(root / "model.safetensors")
    assert cli.main(["export", str(root / "run"), "--data", data, "--out", model]) == 0
    with h5py.File(data, "r") as f:
        rgb, T = f["test/rgb"][0], int(f.attrs["motion_length"])
        depth = f["test/depth"][0] if "depth" in f["test"] else None
    predictor = _engine.Predictor(model)
    assert predictor.reads_depth == (depth is not None)
    prediction = predictor.predict(rgb, depth)
    assert prediction["motion"].shape == (1, T, 10) and np.all(np.isfinite(prediction["motion"]))
    return prediction


@pytest.fixture(scope="module")
def metaworld(tmp_path_factory):
    root = tmp_path_factory.mktemp("lerobot-metaworld")
    data = str(root / "push.h5")
    collect.collect("push-v3", data, train=4, test=2, image_size=128, motion_length=20, progress=False)
    exported = str(root / "push-lerobot")
    assert cli.main(["dataset", "export-lerobot", data, exported, "--no-progress"]) == 0
    return root, data, exported


def lapack_is_sound():
    """numpy's QR of a 100 x 24 matrix is finite and exact: it is NaN in a thread whose x87 registers an MMX routine
    left full (PyAV's x265 does, on the thread that calls its encoder)."""
    a = np.random.default_rng(0).standard_normal((100, 24))
    q, r = np.linalg.qr(a)
    return bool(np.all(np.isfinite(r))) and float(np.abs(q @ r - a).max()) < 1e-12


def test_export_writes_lerobot_v3(metaworld):
    _, data, exported = metaworld
    assert lapack_is_sound()  # the export's depth video was encoded on the writer's own thread
    info = json.load(open(os.path.join(exported, "meta/info.json")))
    assert info["codebase_version"] == "v3.0" and info["fps"] == 80 and info["splits"] == {"train": "0:4", "test": "4:6"}
    features = info["features"]
    assert features["observation.state"]["names"] == ["x", "y", "z", "qx", "qy", "qz", "qw", "gripper_opening"]
    assert features["observation.images.corner_depth"]["info"]["is_depth_map"] is True
    rows = pq.read_table(os.path.join(exported, "data/chunk-000/file-000.parquet"))
    episodes = pq.read_table(os.path.join(exported, "meta/episodes/chunk-000/file-000.parquet")).to_pylist()
    with h5py.File(data, "r") as f:
        lengths = np.concatenate([f["train/length"][()], f["test/length"][()]]) + 1
        mocap = np.concatenate([f["train/traj/mocap_pos"][()], f["test/traj/mocap_pos"][()]])
        command = np.concatenate([f["train/traj/gripper_command"][()], f["test/traj/gripper_command"][()]])
        first = f["train/rgb"][1]
    assert [e["length"] for e in episodes] == lengths.tolist() == np.bincount(rows.column("episode_index").to_numpy()).tolist()
    state, action = np.stack(rows.column("observation.state").to_numpy(zero_copy_only=False)), \
        np.stack(rows.column("action").to_numpy(zero_copy_only=False))
    np.testing.assert_array_equal(state[:, :3], mocap)
    np.testing.assert_array_equal(action[:, 3], command)
    np.testing.assert_allclose(np.linalg.norm(state[:, 3:7], axis=1), 1.0, atol=1e-12)
    # Every state has a frame, and an episode's first frame in the video is the stored first frame.
    video = os.path.join(exported, "videos/observation.images.corner/chunk-000/file-000.mp4")
    with av.open(video) as container:
        frames = [frame.to_ndarray(format="rgb24") for frame in container.decode(video=0)]
    assert len(frames) == lengths.sum()
    assert psnr(frames[int(episodes[1]["videos/observation.images.corner/from_timestamp"] * 80 + 0.5)], first) >= 40
    stats = json.load(open(os.path.join(exported, "meta/stats.json")))
    assert np.array(stats["observation.images.corner"]["mean"]).shape == (3, 1, 1)
    np.testing.assert_allclose(stats["observation.state"]["mean"], state.mean(0))


def test_round_trip_gives_the_same_motions_and_images_and_trains(metaworld, capsys):
    root, data, exported = metaworld
    back = str(root / "back.h5")
    assert cli.main(["dataset", "import-lerobot", exported, back, "-T", "20"]) == 0
    assert storage.check(back) == []
    with h5py.File(data, "r") as a, h5py.File(back, "r") as b:
        np.testing.assert_array_equal(a["camera/intrinsics"][()], b["camera/intrinsics"][()])
        np.testing.assert_array_equal(a["camera/extrinsics"][()], b["camera/extrinsics"][()])
        for split in storage.SPLITS:
            np.testing.assert_allclose(b[split]["motion"][()], a[split]["motion"][()], rtol=1e-6, atol=1e-6)
            np.testing.assert_array_equal(b[split]["length"][()], a[split]["length"][()])
            for x, y in zip(a[split]["rgb"][()], b[split]["rgb"][()]):
                assert psnr(x, y) >= 40
            # 12-bit codes of log(depth + 3.5 m) from 0.01 m to the deepest stored value (rounded up, + 1 m): the error is
            # half a code, (depth + 3.5) * log((max + 3.5) / 3.51) / 8190.
            depth = a[split]["depth"][()]
            deepest = math.ceil(max(a[s]["depth"][()].max() for s in storage.SPLITS)) + 1
            bound = (depth + 3.5) * math.log((deepest + 3.5) / 3.51) / 8190 * 1.001 + 1e-6
            assert np.all(np.abs(b[split]["depth"][()] - depth) <= bound)
    assert lapack_is_sound()  # decoding the depth video (FFmpeg's HEVC decoder) leaves this thread sound too
    capsys.readouterr()
    assert cli.main(["replay", back]) == 2
    assert "imported from a LeRobot dataset, it holds no Meta-World start states" in capsys.readouterr().err

    train_export_predict(back, root)


# An independent writer: a camera 1 m above a floor, looking down, 96 x 80 pixels; the hand moves from a start to a
# red disc at the goal and closes its gripper halfway. Poses: position in mm, orientation as w, x, y, z quaternions, the
# gripper in [0, 1] with 1 closed: conventions the importer is told by its options.
WIDTH, HEIGHT, FPS = 96, 80, 10
K = np.array([[70.0, 0, (WIDTH - 1) / 2], [0, 70.0, (HEIGHT - 1) / 2], [0, 0, 1]])
EXTRINSICS = np.array([[1.0, 0, 0, 0], [0, -1, 0, 0], [0, 0, -1, 1.0], [0, 0, 0, 1]])  # world z up, camera at z = 1


def _project(points):
    cam = points @ EXTRINSICS[:3, :3].T + EXTRINSICS[:3, 3]
    return np.concatenate([cam[:, :2] / cam[:, 2:] * np.diag(K)[:2] + K[:2, 2], cam[:, 2:]], axis=1)


def _write_independent_lerobot(root, episodes=12, seed=0):
    """On a thread of its own: PyAV's x265 leaves the encoding thread's x87 state unusable (lerobot_format.VideoFileWriter)."""
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(max_workers=1) as thread:
        return thread.submit(_write_independent_lerobot_here, root, episodes, seed).result()


def _write_independent_lerobot_here(root, episodes, seed):
    rng = np.random.default_rng(seed)
    os.makedirs(root / "meta/episodes/chunk-000")
    os.makedirs(root / "data/chunk-000")
    rgb_path, depth_path = (root / f"videos/{key}/chunk-000/file-000.mp4" for key in ("observation.images.top", "observation.images.top_depth"))
    rows, records, truth, t = [], [], [], 0
    containers = {}
    for key, path, codec, pix in (("rgb", rgb_path, "libx264", "yuv420p"), ("depth", depth_path, "libx265", "gray12le")):
        os.makedirs(path.parent)
        container = av.open(str(path), "w")
        stream = container.add_stream(codec, rate=FPS)
        stream.width, stream.height, stream.pix_fmt = WIDTH, HEIGHT, pix
        stream.options = {"crf": "18"} if key == "rgb" else {"x265-params": "lossless=1:log-level=error"}
        containers[key] = (container, stream)
    log_lo, log_hi = math.log(0.01 + 3.5), math.log(10.0 + 3.5)
    for e in range(episodes):
        goal = np.array([rng.uniform(-0.25, 0.25), rng.uniform(-0.2, 0.2), 0.0])
        start = np.array([0.0, -0.3, 0.4])
        steps = int(rng.integers(12, 20))
        s = np.linspace(0, 1, steps + 1)[:, None]
        positions = start + s * (goal + [0, 0, 0.05] - start)
        truth.append(positions)
        u, v = _project(goal[None])[0, :2]
        yy, xx = np.mgrid[:HEIGHT, :WIDTH]
        image = np.full((HEIGHT, WIDTH, 3), 40, np.uint8)
        image[(xx - u) ** 2 + (yy - v) ** 2 <= 16] = (220, 40, 40)
        codes = np.full((HEIGHT, WIDTH), round((math.log(1.0 + 3.5) - log_lo) / (log_hi - log_lo) * 4095), np.uint16)
        from_timestamp = t / FPS
        for i in range(steps + 1):
            for key, frame in (("rgb", av.VideoFrame.from_ndarray(image, format="rgb24")),
                               ("depth", av.VideoFrame.from_ndarray(codes, format="gray12le"))):
                container, stream = containers[key]
                frame.pts = t
                for packet in stream.encode(frame):
                    container.mux(packet)
            rows.append({"observation.state": [*(positions[i] * 1000.0), 1.0, 0.0, 0.0, 0.0, float(s[i, 0] > 0.5)],
                         "timestamp": np.float32(i / FPS), "frame_index": i, "episode_index": e, "index": len(rows), "task_index": 0})
            t += 1
        records.append({"episode_index": e, "tasks": ["reach the red disc"], "length": steps + 1,
                        "dataset_from_index": len(rows) - steps - 1, "dataset_to_index": len(rows),
                        **{f"videos/{key}/{name}": value for key in ("observation.images.top", "observation.images.top_depth")
                           for name, value in (("chunk_index", 0), ("file_index", 0), ("from_timestamp", from_timestamp),
                                               ("to_timestamp", t / FPS))}})
    for container, stream in containers.values():
        for packet in stream.encode():
            container.mux(packet)
        container.close()
    table = pa.table({"observation.state": pa.array(np.array([r["observation.state"] for r in rows], np.float32).tolist(),
                                                    pa.list_(pa.float32(), 8)),
                      "timestamp": pa.array([r["timestamp"] for r in rows], pa.float32()),
                      **{k: pa.array([r[k] for r in rows], pa.int64()) for k in ("frame_index", "episode_index", "index", "task_index")}})
    pq.write_table(table, root / "data/chunk-000/file-000.parquet")
    pq.write_table(pa.Table.from_pylist(records), root / "meta/episodes/chunk-000/file-000.parquet")
    pq.write_table(pa.table({"task_index": [0], "task": ["reach the red disc"]}), root / "meta/tasks.parquet")
    video = lambda channels, pix, depth: {"dtype": "video", "shape": [HEIGHT, WIDTH, channels], "names": ["height", "width", "channels"],
                                          "info": {"video.fps": FPS, "video.pix_fmt": pix, "is_depth_map": depth,
                                                   **({"depth_unit": "m"} if depth else {})}}
    info = {"codebase_version": "v3.0", "fps": FPS, "robot_type": "synthetic", "total_episodes": episodes,
            "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
            "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4",
            "features": {"observation.state": {"dtype": "float32", "shape": [8], "names": ["x_mm", "y_mm", "z_mm", "qw", "qx", "qy", "qz", "closed"]},
                         "observation.images.top": video(3, "yuv420p", False),
                         "observation.images.top_depth": video(1, "gray12le", True),
                         **{k: {"dtype": "int64", "shape": [1], "names": None} for k in ("frame_index", "episode_index", "index", "task_index")},
                         "timestamp": {"dtype": "float32", "shape": [1], "names": None}}}
    json.dump(info, open(root / "meta/info.json", "w"))
    json.dump({"width": WIDTH, "height": HEIGHT, "intrinsics": K.tolist(), "extrinsics": EXTRINSICS.tolist()},
              open(root / "calibration.json", "w"))
    return truth


IMPORT_OPTIONS = ["--position", "observation.state:x_mm,y_mm,z_mm", "--position-unit", "mm", "--rotation", "observation.state:qw,qx,qy,qz",
                  "--rotation-format", "quat-wxyz", "--gripper", "observation.state:closed", "--gripper-open", "0",
                  "--gripper-closed", "1", "--train", "0:9", "--test", "9:12", "--image-size", "64", "-T", "16"]


def test_an_independently_written_lerobot_dataset_imports_trains_and_predicts(tmp_path):
    truth = _write_independent_lerobot(tmp_path)
    out = str(tmp_path / "own.h5")
    assert cli.main(["dataset", "import-lerobot", str(tmp_path), out, "--calibration", str(tmp_path / "calibration.json"),
                     *IMPORT_OPTIONS]) == 0
    assert storage.check(out) == []
    with h5py.File(out, "r") as f:
        motion, length, rgb = f["train/motion"][()], f["train/length"][()], f["train/rgb"][()]
        intrinsics = f["camera/intrinsics"][()]
        assert f.attrs["task"] == "reach the red disc" and f.attrs["image_size"] == 64
    # The stored camera is the centred 80 x 80 crop resized to 64: the known projection, shifted and scaled.
    scale = 64 / 80
    np.testing.assert_allclose(intrinsics[0], [70 * scale, 0, ((WIDTH - 1) / 2 - 8 + 0.5) * scale - 0.5])
    for e, positions in enumerate(truth[:9]):
        assert length[e] == len(positions) - 1
        expected = _project(positions[[0, -1]])
        uv = (expected[:, :2] - [8, 0] + 0.5) * scale - 0.5
        np.testing.assert_allclose(motion[e][[0, -1], :2], uv, atol=2e-3)  # float32 millimetres in the rows
        np.testing.assert_allclose(motion[e][[0, -1], 2], expected[:, 2], atol=1e-5)
        assert motion[e][0, 9] == 1.0 and motion[e][-1, 9] == 0.0  # open at the start, closed at the end
        # The red disc is where the motion ends, in the stored image.
        red = np.argwhere((rgb[e][..., 0] > 150) & (rgb[e][..., 1] < 100))
        np.testing.assert_allclose(red.mean(0)[::-1], motion[e][-1, :2], atol=1.5)
    train_export_predict(out, tmp_path)


@pytest.mark.parametrize("extra, message", [
    (["--position", "observation.state:x_mm,y_mm"], "selects 2 values, 3 are needed"),
    (["--position", "observation.joints:0,1,2"], "no feature 'observation.joints'"),
    (["--gripper", "observation.state:grip"], "'grip' is not a dimension"),
    (["--rotation-format", "quat-xyzw", "--rotation", "observation.state:qw,qx,qy"], "selects 3 values, 4 are needed"),
    (["--train", "0:9", "--test", "8:12"], "share episodes"),
    (["--train", "0:13"], "not a range of episodes within 0:12"),
    (["--image-key", "observation.images.side"], "no feature 'observation.images.side'"),
    (["--gripper-open", "1"], "two different numbers"),
])
def test_bad_import_options_are_one_line_and_write_nothing(tmp_path, capsys, extra, message):
    _write_independent_lerobot(tmp_path, episodes=12)
    out = tmp_path / "own.h5"
    assert cli.main(["dataset", "import-lerobot", str(tmp_path), str(out), "--calibration", str(tmp_path / "calibration.json"),
                     *IMPORT_OPTIONS, *extra]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1 and "Traceback" not in err
    assert not out.exists() and not (tmp_path / "own.h5.partial").exists()


def test_import_needs_a_calibration_and_a_v3_dataset(tmp_path, capsys):
    _write_independent_lerobot(tmp_path, episodes=3)
    for args, message in (([], "--calibration is needed"),
                          (["--calibration", str(tmp_path / "nothing.json")], "no such calibration file")):
        assert cli.main(["dataset", "import-lerobot", str(tmp_path), str(tmp_path / "own.h5"), *IMPORT_OPTIONS[:-8], *args]) == 2
        assert message in capsys.readouterr().err
    info = json.load(open(tmp_path / "meta/info.json"))
    json.dump(info | {"codebase_version": "v2.1"}, open(tmp_path / "meta/info.json", "w"))
    assert cli.main(["dataset", "import-lerobot", str(tmp_path), str(tmp_path / "own.h5")]) == 2
    assert "codebase_version 'v2.1'" in capsys.readouterr().err
    assert not (tmp_path / "own.h5").exists()


def test_episode_lengths_must_match_the_data_rows(tmp_path, capsys):
    _write_independent_lerobot(tmp_path, episodes=12)
    path = tmp_path / "meta/episodes/chunk-000/file-000.parquet"
    records = pq.read_table(path).to_pylist()
    records[4]["length"] += 1
    pq.write_table(pa.Table.from_pylist(records), path)
    assert cli.main(["dataset", "import-lerobot", str(tmp_path), str(tmp_path / "own.h5"), "--calibration",
                     str(tmp_path / "calibration.json"), *IMPORT_OPTIONS]) == 2
    err = capsys.readouterr().err.strip()
    assert f"episode 4: meta/episodes says {records[4]['length']} frames, the data rows hold {records[4]['length'] - 1}" in err
    assert not (tmp_path / "own.h5").exists()


def test_a_folder_that_is_not_a_lerobot_dataset_is_named(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    (tmp_path / "file").write_text("x")
    (tmp_path / "broken/meta").mkdir(parents=True)
    (tmp_path / "broken/meta/info.json").write_text("{not json")
    for folder, message in (("missing", "not a folder"), ("file", "not a folder"), ("empty", "meta/info.json: missing"),
                            ("broken", "not JSON")):
        assert cli.main(["dataset", "import-lerobot", str(tmp_path / folder), str(tmp_path / "out.h5")]) == 2
        err = capsys.readouterr().err.strip()
        assert message in err and len(err.splitlines()) == 1, err
    assert not (tmp_path / "out.h5").exists()


def test_export_refuses_a_folder_in_use(metaworld, capsys):
    root, data, exported = metaworld
    before = sorted(os.listdir(exported))
    assert cli.main(["dataset", "export-lerobot", data, exported]) == 2
    assert "exists and is not an empty folder" in capsys.readouterr().err
    assert sorted(os.listdir(exported)) == before


def test_a_dataset_of_an_rgb_camera_trains_an_rgb_only_model(tmp_path):
    """No depth video: the import holds no depth, training makes an RGB-only model, and the engine predicts from the
    colour image alone. `--depth-key none` drops a depth video the dataset has."""
    _write_independent_lerobot(tmp_path)
    info = json.load(open(tmp_path / "meta/info.json"))
    json.dump(info | {"features": {k: v for k, v in info["features"].items() if not k.endswith("_depth")}},
              open(tmp_path / "meta/info.json", "w"))
    out = str(tmp_path / "rgb.h5")
    assert cli.main(["dataset", "import-lerobot", str(tmp_path), out, "--calibration", str(tmp_path / "calibration.json"),
                     *IMPORT_OPTIONS]) == 0
    assert storage.check(out) == []
    with h5py.File(out, "r") as f:
        assert "depth" not in f["train"] and "depth" not in f["test"]
    train_export_predict(out, tmp_path)
    json.dump(info, open(tmp_path / "meta/info.json", "w"))
    assert cli.main(["dataset", "import-lerobot", str(tmp_path), out, "--force", "--depth-key", "none",
                     "--calibration", str(tmp_path / "calibration.json"), *IMPORT_OPTIONS]) == 0
    with h5py.File(out, "r") as f:
        assert "depth" not in f["train"]


def test_a_colour_image_feature_of_the_data_rows_is_read_frame_for_frame(tmp_path, capsys):
    """LeRobot's `image` features (PNG bytes in the data rows, as {bytes, path}): each episode's first row is its
    image, exactly (lossless: no resize at --image-size 80, the centred crop of the 96 x 80 frame); a grayscale
    image is refused by name."""
    from PIL import Image

    _write_independent_lerobot(tmp_path)
    info = json.load(open(tmp_path / "meta/info.json"))
    info["features"] = {k: v for k, v in info["features"].items() if not k.startswith("observation.images.")}
    info["features"]["observation.images.png"] = {"dtype": "image", "shape": [HEIGHT, WIDTH, 3],
                                                  "names": ["height", "width", "channels"]}
    json.dump(info, open(tmp_path / "meta/info.json", "w"))
    path = tmp_path / "data/chunk-000/file-000.parquet"
    table = pq.read_table(path)
    rng = np.random.default_rng(3)
    images = rng.integers(0, 256, (table.num_rows, HEIGHT, WIDTH, 3), dtype=np.uint8)

    def png(array, mode="RGB"):
        buffer = io.BytesIO()
        Image.fromarray(array if mode == "RGB" else array[..., 0], mode).save(buffer, format="PNG")
        return {"bytes": buffer.getvalue(), "path": None}

    cells = [png(image) for image in images]
    column = pa.array(cells, pa.struct([("bytes", pa.binary()), ("path", pa.string())]))
    pq.write_table(table.append_column("observation.images.png", column), path)
    out = str(tmp_path / "png.h5")
    options = [o if o != "64" else "80" for o in IMPORT_OPTIONS]
    assert cli.main(["dataset", "import-lerobot", str(tmp_path), out, "--calibration", str(tmp_path / "calibration.json"),
                     *options]) == 0
    episode, frame = table["episode_index"].to_numpy(), table["frame_index"].to_numpy()
    with h5py.File(out, "r") as f:
        assert "depth" not in f["train"]
        for split, episodes in (("train", range(0, 9)), ("test", range(9, 12))):
            for slot, e in enumerate(episodes):
                first = np.flatnonzero((episode == e) & (frame == 0))[0]
                np.testing.assert_array_equal(f[split]["rgb"][slot], images[first][:, 8:88])
    cells[int(np.flatnonzero(episode == 2)[0])] = png(images[0], "L")
    column = pa.array(cells, pa.struct([("bytes", pa.binary()), ("path", pa.string())]))
    pq.write_table(table.append_column("observation.images.png", column), path)
    assert cli.main(["dataset", "import-lerobot", str(tmp_path), str(tmp_path / "gray.h5"), "--calibration",
                     str(tmp_path / "calibration.json"), *options]) == 2
    err = capsys.readouterr().err.strip()
    assert "a L image; the colour image must be 8-bit RGB" in err and "episode 2, frame 0" in err and len(err.splitlines()) == 1
    assert not (tmp_path / "gray.h5").exists()
