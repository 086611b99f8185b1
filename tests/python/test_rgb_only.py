"""RGB-only models: trained with --rgb-only on an RGB-D dataset (depth dropped where the network reads its input) or on
a dataset without depth, exported without a depth self-test, and predicted by PyTorch and the engine from the colour
image alone; the engine's load-time self-test holds it to PyTorch's refinement."""

import json

import h5py
import numpy as np
import pytest
import torch
from safetensors import safe_open

from r2diff import _engine, cli
from r2diff.model.config import preset
from r2diff.model.export import load_model_file, run_selftest
from r2diff.model.network import R2DiffNetwork
from r2diff.model.synthetic import write_synthetic_dataset

@pytest.fixture(scope="module")
def rgb_model(train_tiny_model, tmp_path_factory):
    root = tmp_path_factory.mktemp("rgb-only")
    data = write_synthetic_dataset(str(root / "syn.h5"), train=10, test=3, image_size=64, motion_length=8)
    return data, train_tiny_model(data, root, "--rgb-only")


def test_the_file_says_rgb_only_and_its_self_test_has_no_depth(rgb_model):
    data, model = rgb_model
    with safe_open(model, "np") as f:
        meta, names = f.metadata(), set(f.keys())
    assert json.loads(meta["config"])["in_channels"] == 3
    assert json.loads(meta["preprocess"])["depth"] == "none"
    assert "selftest.depth" not in names and "selftest.rgb" in names
    assert tuple(load_model_file(model).model.enc.stem[0].weight.shape[1:2]) == (3,)
    assert run_selftest(load_model_file(model)) <= 1e-4


def test_the_engine_predicts_from_the_colour_image_alone_as_pytorch_does(rgb_model):
    data, model = rgb_model
    predictor = _engine.Predictor(model)  # loading runs the self-test: PyTorch's refinement to 1e-4
    assert predictor.reads_depth is False
    with h5py.File(data, "r") as f:
        rgb, depth = f["test/rgb"][1], f["test/depth"][1]
    alone = predictor.predict(rgb)
    np.testing.assert_array_equal(predictor.predict(rgb, np.full_like(depth, np.nan))["motion"], alone["motion"])
    # PyTorch's network on the same image: the same retrieval and feature map whether or not depth is passed.
    mf = load_model_file(model)
    from r2diff.model.data import preprocess_images
    from r2diff.model.retrieval import Query

    with torch.no_grad():
        rgb_only = mf.model.encode(preprocess_images(rgb[None], None, 32))
        rgbd = mf.model.encode(preprocess_images(rgb[None], depth[None], 32))
        other_depth = mf.model.encode(preprocess_images(rgb[None], 3 * depth[None] + 1, 32))
    torch.testing.assert_close(rgbd, other_depth, rtol=0, atol=0)  # the depth channel is not read
    torch.testing.assert_close(rgb_only, rgbd, rtol=0, atol=1e-6)  # a sliced batch: other kernels, float rounding
    with torch.no_grad():
        retrieval = mf.retriever().retrieve(Query(rgb_only))
    assert int(retrieval.indices[0]) == int(alone["retrieved"][0])


def test_a_dataset_without_depth_trains_an_rgb_only_model(train_tiny_model, tmp_path, capsys):
    data = write_synthetic_dataset(str(tmp_path / "syn.h5"), train=10, test=3, image_size=64, motion_length=8)
    with h5py.File(data, "a") as f:
        del f["train/depth"], f["test/depth"]
    model = train_tiny_model(data, tmp_path)
    assert "holds no depth: training an RGB-only model" in capsys.readouterr().out
    assert _engine.Predictor(model).reads_depth is False


def test_an_rgbd_model_asks_for_depth_and_configs_name_their_channels():
    data_free = R2DiffNetwork(preset("cpu", motion_length=8, image_size=32))
    with pytest.raises(ValueError, match="an RGB-D model needs depth"):
        data_free.encode(torch.zeros(1, 3, 32, 32))
    with pytest.raises(ValueError, match="in_channels must be 4"):
        preset("cpu", motion_length=8, in_channels=5)


def test_the_engine_refuses_an_rgbd_prediction_without_depth(train_tiny_model, tmp_path, capsys):
    from PIL import Image

    data = write_synthetic_dataset(str(tmp_path / "syn.h5"), train=10, test=3, image_size=64, motion_length=8)
    model = train_tiny_model(data, tmp_path)
    predictor = _engine.Predictor(model)
    assert predictor.reads_depth is True
    with h5py.File(data, "r") as f:
        rgb = f["test/rgb"][0]
    with pytest.raises(ValueError, match="depth is needed"):
        predictor.predict(rgb)
    Image.fromarray(rgb).save(tmp_path / "a.png")
    capsys.readouterr()
    assert cli.main(["predict", "--model", model, "--rgb", str(tmp_path / "a.png"), "--out", str(tmp_path / "a.json")]) == 2
    assert "an RGB-D model: --depth is needed" in capsys.readouterr().err and not (tmp_path / "a.json").exists()


def test_r2diff_predict_takes_no_depth_for_an_rgb_only_model(rgb_model, tmp_path, capsys):
    from PIL import Image

    data, model = rgb_model
    with h5py.File(data, "r") as f:
        rgb = f["test/rgb"][1]
    (tmp_path / "frames").mkdir()
    Image.fromarray(rgb).save(tmp_path / "frames" / "a.png")
    assert cli.main(["predict", "--model", model, "--rgb", str(tmp_path / "frames" / "a.png"), "--out", str(tmp_path / "a.json")]) == 0
    assert cli.main(["predict", "--model", model, "--rgb", str(tmp_path / "frames"), "--out", str(tmp_path / "out"),
                     "--no-progress"]) == 0
    single, listed = (json.load(open(p)) for p in (tmp_path / "a.json", tmp_path / "out" / "a.json"))
    engine = _engine.Predictor(model).predict(rgb)["motion"][0]
    np.testing.assert_allclose([row["u"] for row in single["motion"]], engine[:, 0], rtol=0, atol=1e-4)
    assert single["motion"] == listed["motion"]
