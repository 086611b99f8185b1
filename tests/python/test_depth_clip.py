"""Depth clipped at the workspace (ModelConfig.depth_clip): train sets it from the training motions' farthest camera
depth, the PyTorch network and the engine read depth beyond it as depth at it, and a model without it (files written
before the option, --depth-clip 0) reads depth as rendered."""

import json

import h5py
import numpy as np
import pytest
import torch
from safetensors import safe_open

from r2diff import _engine, cli
from r2diff.model.config import preset
from r2diff.model.data import preprocess_image
from r2diff.model.export import load_model_file, run_selftest
from r2diff.model.network import R2DiffNetwork
from r2diff.model.synthetic import write_synthetic_dataset
from r2diff.model.data import WORKSPACE_DEPTH_MARGIN, workspace_depth
from r2diff.motion_state import Z

@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("depth-clip")
    return write_synthetic_dataset(str(root / "syn.h5"), train=10, test=3, image_size=64, motion_length=8)


@pytest.fixture(scope="module")
def clipped_model(train_tiny_model, dataset, tmp_path_factory):
    return train_tiny_model(dataset, tmp_path_factory.mktemp("clipped"))


def test_train_clips_depth_beyond_the_reach_of_the_training_motions(dataset, clipped_model):
    with h5py.File(dataset, "r") as f:
        farthest = float(f["train/motion"][..., Z].max())
    with safe_open(clipped_model, "np") as f:
        depth_clip = json.loads(f.metadata()["config"])["depth_clip"]
    assert depth_clip == pytest.approx(WORKSPACE_DEPTH_MARGIN * farthest, abs=1e-3)
    assert depth_clip >= WORKSPACE_DEPTH_MARGIN * farthest  # rounded up: the workspace itself is never clipped
    assert run_selftest(load_model_file(clipped_model)) <= 1e-4


def test_the_rule_refuses_motions_with_no_depth():
    with pytest.raises(ValueError, match="no workspace to clip depth to"):
        workspace_depth(np.zeros((2, 5, 10)))
    with pytest.raises(ValueError, match="no workspace"):
        workspace_depth(np.full((2, 5, 10), np.nan))


def test_pytorch_and_the_engine_read_any_depth_beyond_depth_clip_alike(dataset, clipped_model):
    mf = load_model_file(clipped_model)
    assert 1.4 < mf.model.cfg.depth_clip < 5.0  # the synthetic scenes' background (1.5 m) is within it
    with h5py.File(dataset, "r") as f:
        rgb, depth = f["test/rgb"][0], f["test/depth"][0]
    far, farther = np.where(depth > 1.4, 5.0, depth), np.where(depth > 1.4, 80.0, depth)  # the background moved away
    with torch.no_grad():
        maps = [mf.model.encode(preprocess_image(rgb, d, 32)) for d in (far, farther)]
    torch.testing.assert_close(maps[0], maps[1], rtol=0, atol=0)
    predictor = _engine.Predictor(clipped_model, seed=3)
    motions = [predictor.predict(rgb, d.astype(np.float32))["motion"] for d in (far, farther)]
    np.testing.assert_array_equal(motions[0], motions[1])


def test_without_depth_clip_the_background_changes_the_prediction(train_tiny_model, dataset, tmp_path):
    model = train_tiny_model(dataset, tmp_path, "--depth-clip", "0")
    mf = load_model_file(model)
    assert mf.model.cfg.depth_clip == 0
    with h5py.File(dataset, "r") as f:
        rgb, depth = f["test/rgb"][0], f["test/depth"][0]
    far, farther = np.where(depth > 1.4, 5.0, depth), np.where(depth > 1.4, 80.0, depth)
    with torch.no_grad():
        maps = [mf.model.encode(preprocess_image(rgb, d, 32)) for d in (far, farther)]
    assert not torch.allclose(maps[0], maps[1])
    predictor = _engine.Predictor(model, seed=3)
    motions = [predictor.predict(rgb, d.astype(np.float32))["motion"] for d in (far, farther)]
    assert not np.array_equal(motions[0], motions[1])


def test_a_config_names_a_bad_depth_clip():
    for bad in (-0.5, float("nan"), float("inf"), "2"):
        with pytest.raises(ValueError, match="depth_clip must be"):
            preset("cpu", depth_clip=bad)
    assert R2DiffNetwork(preset("cpu", motion_length=8, image_size=32, depth_clip=2.0)).cfg.depth_clip == 2.0


BASELINE_FLAGS = {
    "rt1": ["--image-size", "64", "--bins", "16", "--width", "8", "--model-dim", "32", "--heads", "2", "--layers", "1",
            "--waypoint-dim", "8"],
    "vinn": ["--image-size", "32", "--k", "3"],
    "dmo-ebm": ["--negatives", "7", "--refine-passes", "1", "--candidates", "3"],
    "dp": ["--image-size", "32", "--encoder-width", "8", "--down-dims", "32", "64", "--n-groups", "8",
           "--step-embed-dim", "32", "--diffusion-steps", "20"],
}


@pytest.mark.parametrize("kind", sorted(BASELINE_FLAGS))
def test_every_baseline_clips_depth_as_r2diff_does(kind, dataset, clipped_model, tmp_path):
    """The same workspace rule, so that every method of a comparison sees the same image; the trained policy reads
    any depth beyond it alike."""
    from r2diff.baselines import load as load_baseline

    run = str(tmp_path / kind)
    assert cli.main(["baseline", kind, "--data", dataset, "--out", run, "--iterations", "1", "--batch-size", "4",
                     "--no-progress", *BASELINE_FLAGS[kind]]) == 0
    policy = load_baseline(run)
    with h5py.File(dataset, "r") as f:
        rgb, depth = f["test/rgb"][0], f["test/depth"][0]
    far, farther = np.where(depth > 1.4, 5.0, depth), np.where(depth > 1.4, 80.0, depth)
    with torch.no_grad():
        motions = [policy.predict(preprocess_image(rgb, d, policy.image_size), torch.Generator().manual_seed(0)).motion
                   for d in (far, farther)]
    torch.testing.assert_close(motions[0], motions[1], rtol=0, atol=0)
    with open(f"{run}/baseline.json") as f:
        recorded = json.dumps(json.load(f))
    assert f'"depth_clip": {load_model_file(clipped_model).model.cfg.depth_clip}' in recorded
