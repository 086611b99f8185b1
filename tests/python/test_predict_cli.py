"""`r2diff predict` on the golden model: image files in, the engine's motion out, bad input one line and exit 2."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest
from PIL import Image
from safetensors.numpy import load_file

from r2diff import _engine
from r2diff.model.golden import write_golden

R2DIFF = [sys.executable, "-m", "r2diff.cli"]


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    root = tmp_path_factory.mktemp("predict")
    write_golden(str(root / "golden"))
    layers = load_file(str(root / "golden" / "layers_f32.safetensors"))
    rgb, depth = layers["input.rgb"], layers["input.depth"].astype(np.float32)
    millimetres = np.rint(depth * 1000).astype(np.uint16)
    images = root / "images"
    images.mkdir()
    Image.fromarray(rgb).save(images / "scene.png")
    Image.fromarray(millimetres).save(images / "scene_mm.png")
    np.save(images / "scene.npy", depth)
    import OpenEXR

    with OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}, {"Z": depth}) as f:
        f.write(str(images / "scene.exr"))
    twice = np.ones((2, 2), dtype=np.uint8)
    Image.fromarray(np.kron(rgb, twice[..., None])).save(images / "large.png")
    Image.fromarray(np.kron(millimetres, twice.astype(np.uint16))).save(images / "large_mm.png")
    return {"root": root, "model": str(root / "golden" / "model.safetensors"), "images": images, "rgb": rgb,
            "depth": depth, "millimetres": millimetres, "layers": layers}


def predict(model, *args, check=True):
    result = subprocess.run(R2DIFF + ["predict", "--model", str(model), *map(str, args)], capture_output=True, text=True,
                            timeout=300)
    if check:
        assert result.returncode == 0, result.stderr[-2000:]
    return result


def engine_motion(scene, depth):
    out = _engine.Predictor(scene["model"]).predict(scene["rgb"], depth)
    return out


def test_json_motion_is_the_engines(scene, tmp_path):
    images = scene["images"]
    out = tmp_path / "motion.json"
    result = predict(scene["model"], "--rgb", images / "scene.png", "--depth", images / "scene.npy", "--out", out)
    assert "latency median" in result.stdout
    doc = json.loads(out.read_text())
    want = engine_motion(scene, scene["depth"])
    assert doc["retrieved"] == int(want["retrieved"][0]) == int(scene["layers"]["e2e.retrieved"].reshape(-1)[0])
    got = np.array([[s[c] for c in ("u", "v", "z", *(f"r6d_{i}" for i in range(6)), "g")] for s in doc["motion"]])
    np.testing.assert_allclose(got, want["motion"][0], rtol=0, atol=1e-9)
    np.testing.assert_allclose([[s["x"], s["y"], s["z_world"]] for s in doc["motion"]], want["position"][0], atol=1e-9)


def test_depth_formats_give_the_same_motion(scene, tmp_path):
    images = scene["images"]
    motions = {}
    for name in ("scene_mm.png", "scene.npy", "scene.exr"):
        out = tmp_path / f"{name}.csv"
        predict(scene["model"], "--rgb", images / "scene.png", "--depth", images / name, "--out", out)
        lines = out.read_text().splitlines()
        assert lines[0].split(",")[:4] == ["t", "u", "v", "z"] and len(lines) == 1 + len(scene["layers"]["e2e.output"])
        motions[name] = np.loadtxt(out, delimiter=",", skiprows=1)
    np.testing.assert_array_equal(motions["scene.npy"], motions["scene.exr"])
    # 16-bit millimetres hold the depth to 1 mm: the motion is the engine's on the rounded depth.
    mm = engine_motion(scene, (scene["millimetres"].astype(np.float64) * 1e-3).astype(np.float32))
    np.testing.assert_allclose(motions["scene_mm.png"][:, 1:11], mm["motion"][0], atol=1e-6)


def test_larger_frame_is_resampled_and_overlaid(scene, tmp_path):
    images = scene["images"]
    small, large = tmp_path / "small.json", tmp_path / "large.json"
    predict(scene["model"], "--rgb", images / "scene.png", "--depth", images / "scene_mm.png", "--out", small)
    predict(scene["model"], "--rgb", images / "large.png", "--depth", images / "large_mm.png", "--out", large,
            "--overlay", tmp_path / "large.png")
    a, b = (json.loads(p.read_text())["motion"] for p in (small, large))
    # The same prediction: world poses equal, pixels mapped onto the twice-as-large frame.
    np.testing.assert_allclose([s["x"] for s in b], [s["x"] for s in a], atol=1e-12)
    np.testing.assert_allclose([s["u"] for s in b], [(s["u"] + 0.5) * 2 - 0.5 for s in a], atol=1e-9)
    with Image.open(tmp_path / "large.png") as overlay, Image.open(images / "large.png") as frame:
        # The frame enlarged to >= 512 px with the motions drawn on it, the legend in a panel beside it.
        scale = -(-512 // frame.size[0])
        w, h = frame.size[0] * scale, frame.size[1] * scale
        assert overlay.size[1] == h and overlay.size[0] > w
        scene = np.asarray(overlay.convert("RGB").crop((0, 0, w, h)), int)
        assert np.abs(scene - np.asarray(frame.convert("RGB").resize((w, h), Image.NEAREST), int)).sum() > 0


def test_user_camera_gives_world_poses(scene, tmp_path):
    """The model's own camera passed as --camera reproduces the engine's world poses."""
    images = scene["images"]
    predictor = _engine.Predictor(scene["model"])
    camera = tmp_path / "camera.json"
    camera.write_text(json.dumps({"intrinsics": predictor.camera_intrinsics.tolist(),
                                  "extrinsics": predictor.camera_extrinsics.tolist()}))
    mine, theirs = tmp_path / "mine.json", tmp_path / "theirs.json"
    predict(scene["model"], "--rgb", images / "scene.png", "--depth", images / "scene.npy", "--out", theirs)
    predict(scene["model"], "--rgb", images / "scene.png", "--depth", images / "scene.npy", "--out", mine, "--camera", camera)
    a, b = (json.loads(p.read_text())["motion"] for p in (theirs, mine))
    keys = ("x", "y", "z_world")
    np.testing.assert_allclose([[s[k] for k in keys] for s in b], [[s[k] for k in keys] for s in a], atol=1e-9)
    quat_a, quat_b = (np.array([[s[k] for k in ("qw", "qx", "qy", "qz")] for s in m]) for m in (a, b))
    np.testing.assert_allclose(np.abs((quat_a * quat_b).sum(axis=1)), 1.0, atol=1e-9)  # q and -q are one rotation


def test_directory_gives_one_result_per_image(scene, tmp_path):
    rgb_dir, depth_dir = tmp_path / "rgb", tmp_path / "depth"
    rgb_dir.mkdir()
    depth_dir.mkdir()
    for stem in ("a", "b"):
        os.symlink(scene["images"] / "scene.png", rgb_dir / f"{stem}.png")
        os.symlink(scene["images"] / "scene_mm.png", depth_dir / f"{stem}.png")
    predict(scene["model"], "--rgb", rgb_dir, "--depth", depth_dir, "--out", tmp_path / "motions", "--overlay", tmp_path / "overlays")
    assert sorted(p.name for p in (tmp_path / "motions").iterdir()) == ["a.json", "b.json"]
    assert sorted(p.name for p in (tmp_path / "overlays").iterdir()) == ["a.png", "b.png"]


def test_bad_input_is_one_line_and_exit_2(scene, tmp_path, capsys):
    from r2diff import cli

    images, model = scene["images"], scene["model"]
    Image.fromarray(scene["rgb"][:48]).save(tmp_path / "wide.png")
    np.save(tmp_path / "wide.npy", scene["depth"][:48])
    Image.fromarray((scene["depth"] * 10).astype(np.uint8)).save(tmp_path / "depth8.png")
    nan = scene["depth"].copy()
    nan[3, 3] = np.nan
    np.save(tmp_path / "nan.npy", nan)
    (tmp_path / "not-a-model.safetensors").write_bytes(b"garbage")
    good = ["--rgb", images / "scene.png", "--depth", images / "scene.npy"]
    (tmp_path / "flat.json").write_text(json.dumps({"intrinsics": [[0, 0, 0], [0, 0, 0], [0, 0, 1]], "extrinsics": np.eye(4).tolist()}))
    skew = np.eye(4)
    skew[0, 1] = 0.5
    (tmp_path / "skew.json").write_text(json.dumps({"intrinsics": np.eye(3).tolist(), "extrinsics": skew.tolist()}))
    Image.fromarray(scene["rgb"]).convert("L").save(tmp_path / "gray.png")
    np.save(tmp_path / "metres16.npy", np.round(scene["depth"]).astype(np.uint16))
    np.save(tmp_path / "clipped.npy", np.full(scene["depth"].shape, 65535, np.uint16))
    np.save(tmp_path / "mm-float.npy", scene["depth"] * 1000)
    cases = [
        ([tmp_path / "missing.safetensors", *good], "no such model file"),
        ([tmp_path / "not-a-model.safetensors", *good], "not-a-model.safetensors"),
        ([model, "--rgb", tmp_path / "none.png", "--depth", images / "scene.npy"], "none.png: no such file"),
        ([model, "--rgb", images / "scene.npy", "--depth", images / "scene.npy"], "not a readable PNG/JPEG"),
        ([model, "--rgb", tmp_path / "wide.png", "--depth", tmp_path / "wide.npy"], "square"),
        ([model, "--rgb", images / "large.png", "--depth", images / "scene.npy"], "depth is 64x64, the colour image 128x128"),
        ([model, "--rgb", images / "scene.png", "--depth", tmp_path / "depth8.png"], "16-bit"),
        ([model, "--rgb", images / "scene.png", "--depth", tmp_path / "nan.npy"], "NaN"),
        ([model, *good, "--camera", tmp_path / "flat.json"], "fx, fy > 0"),
        ([model, *good, "--camera", tmp_path / "skew.json"], "R a rotation"),
        ([model, "--rgb", tmp_path / "gray.png", "--depth", images / "scene.npy"], "mode L is not 8-bit RGB"),
        ([model, "--rgb", images / "scene.png", "--depth", tmp_path / "metres16.npy"], "looks like metres written as integers"),
        ([model, "--rgb", images / "scene.png", "--depth", tmp_path / "clipped.npy"], "clipped when written"),
        ([model, "--rgb", images / "scene.png", "--depth", tmp_path / "mm-float.npy"], "looks like millimetres"),
        ([model, *good, "--threads", "0"], "--threads: must be at least 1"),
        ([model, *good, "--seed", "-1"], "--seed must be at least 0"),
        ([model, *good, "--start-step", "-2"], "--start-step must be at least -1"),
        ([model, *good, "--start-step", "100000"], "start_step"),
        ([model, *good, "--sampler", "ddim", "--ddim-steps", "0"], "--ddim-steps must be at least 1"),
        ([model, *good, "--out", tmp_path / "no" / "such" / "dir" / "m.json"], "does not exist"),
        ([model, *good, "--out", tmp_path / "m.txt"], "must end in .json or .csv"),
        ([model, "--rgb", images, "--depth", images / "scene.npy"], "both be files or both be directories"),
    ]
    for args, message in cases:
        try:
            code = cli.main(["predict", "--model", *map(str, args)])  # an uncaught exception fails the test here
        except SystemExit as exit:  # argparse's own errors (a bad number) end the parse this way
            code = exit.code
        err = capsys.readouterr().err
        assert code == 2 and len(err.strip().splitlines()) == 1 and message in err, (args, err)
    assert not (tmp_path / "m.txt").exists()
    # n = 0 is valid: the retrieved motion, unrefined.
    out = tmp_path / "n0.json"
    predict(model, *good, "--start-step", "0", "--out", out)
    motion = np.array([[s["u"], s["v"]] for s in json.loads(out.read_text())["motion"]])
    predictor = _engine.Predictor(model)
    retrieved = predictor.denormalise(scene["layers"]["e2e.index_motions"][json.loads(out.read_text())["retrieved"]])
    np.testing.assert_allclose(motion, retrieved[:, :2], atol=1e-6)


@pytest.mark.parametrize("extra, message", [(["--threads", "0"], "threads"), (["--start-step", "99999"], "start_step")])
def test_demo_refuses_engine_options_in_one_line(scene, extra, message):
    result = subprocess.run(R2DIFF + ["demo", "--model", scene["model"], "--episodes", "1", *extra],
                            capture_output=True, text=True, timeout=300)
    assert result.returncode == 2 and len(result.stderr.strip().splitlines()) == 1 and message in result.stderr, result.stderr
