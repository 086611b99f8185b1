"""The model file: written from a run, read back per docs/model-format.md, self-test; golden vectors."""

import json
import os

import numpy as np
import pytest
import torch
from safetensors import safe_open
from safetensors.numpy import load_file, save_file

from r2diff import cli
from r2diff.model.data import read_split
from r2diff.model.export import load_model_file, run_selftest
from r2diff.model.golden import golden_model, write_golden
from r2diff.model.retrieval import RetrievalRule, feature_maps, index_features
from r2diff.model.synthetic import write_synthetic_dataset
from r2diff.model.train import TrainOptions, train

TINY = {"image_size": 32, "dims": [8, 16, 32, 64], "feature_dim": 16, "num_layers": 1, "num_heads": 2, "ff_dim": 32}


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    root = tmp_path_factory.mktemp("export")
    data = write_synthetic_dataset(str(root / "syn.h5"), train=10, test=3, image_size=64, motion_length=8)
    train(TrainOptions(data=data, out=str(root / "run"), iterations=4, batch_size=4, checkpoint_every=4, diffusion_steps=40,
                       progress=False, model_overrides=TINY))
    path = str(root / "model.safetensors")
    assert cli.main(["export", str(root / "run"), "--data", data, "--out", path]) == 0
    return data, path


def test_model_file_follows_the_spec(exported):
    data, path = exported
    with safe_open(path, "np") as f:
        meta = f.metadata()
        names = set(f.keys())
    assert meta["format_version"] == "1"
    for key in ("config", "schedule", "normaliser", "camera", "preprocess", "retrieval", "selftest", "training"):
        json.loads(meta[key])
    cfg = json.loads(meta["config"])
    tensors = load_file(path)
    assert tensors["schedule.betas"].dtype == np.float64 and tensors["schedule.betas"][0] == 0.0
    assert tensors["schedule.betas"].shape == (41,)
    assert tensors["retrieval.motions"].shape == (10, 8, 10) and tensors["retrieval.features"].shape == (10, 8, cfg["feature_dim"])
    assert tensors["selftest.rgb"].dtype == np.uint8 and tensors["selftest.rgb"].shape == (64, 64, 3)
    st = json.loads(meta["selftest"])
    assert tensors["selftest.noise"].shape == (st["refine_step"] + 1, 8, 10)
    pre = json.loads(meta["preprocess"])
    assert (pre["stored_image_size"], pre["network_image_size"], pre["box_factor"]) == (64, 32, 2)
    weights = {n for n in names if n.startswith("denoiser.")}
    mf = load_model_file(path)
    assert weights == {f"denoiser.{k}" for k in mf.model.state_dict()}
    assert all(tensors[n].dtype == np.float32 for n in weights)
    # The index features are the STE features of each training image along its own motion, by the EMA weights.
    split = read_split(data, "train", 32)
    feats = index_features(mf.model, split.images, mf.index_motions)
    torch.testing.assert_close(feats, mf.index_features, atol=1e-5, rtol=1e-5)
    # The motion section: what the dataset's motions follow and each index entry's demonstration length; the
    # engine hands a prediction the mean length of the entries its start averages (the default rule).
    assert json.loads(meta["motion"]) == {"point": "mocap", "durations": "retrieval.durations"}
    import h5py

    with h5py.File(data, "r") as f:
        np.testing.assert_array_equal(tensors["retrieval.durations"], f["train/length"][:10])
    assert mf.motion_point == "mocap" and mf.duration(3) == tensors["retrieval.durations"][3]
    from r2diff import _engine

    predictor = _engine.Predictor(path)
    prediction = predictor.predict(tensors["selftest.rgb"], tensors["selftest.depth"])
    assert predictor.motion_point == "mocap"
    assert prediction["duration"][0] == pytest.approx(tensors["retrieval.durations"][prediction["neighbours"]].mean(), rel=1e-12)
    assert predictor.fallback_duration == mf.duration(None) == np.sort(tensors["retrieval.durations"])[5]
    # The normalised index motions denormalise to the dataset's motions.
    np.testing.assert_allclose(mf.normaliser.denormalise(mf.index_motions.numpy()), split.motions, atol=1e-3)


def test_selftest_passes_and_catches_a_corrupted_file(exported, tmp_path):
    _, path = exported
    assert run_selftest(load_model_file(path)) <= 1e-4
    tensors = load_file(path)
    with safe_open(path, "np") as f:
        meta = f.metadata()
    tensors["denoiser.predictor.heads.uv.4.linear.bias"] = tensors["denoiser.predictor.heads.uv.4.linear.bias"] + 0.01
    bad = str(tmp_path / "bad.safetensors")
    save_file(tensors, bad, metadata=meta)
    with pytest.raises(ValueError, match="self-test"):
        run_selftest(load_model_file(bad))


def test_refine_step_chosen_at_export_is_the_engines_start(exported, tmp_path, capsys):
    from r2diff import _engine

    data, path = exported
    run = os.path.join(os.path.dirname(path), "run")
    assert _engine.Predictor(path).start_step == 20  # N / 2 of N = 40
    chosen = str(tmp_path / "n30.safetensors")
    assert cli.main(["export", run, "--data", data, "--out", chosen, "--refine-step", "30"]) == 0
    assert load_model_file(chosen).refine_step == 30 and _engine.Predictor(chosen).start_step == 30
    assert cli.main(["export", run, "--data", data, "--out", str(tmp_path / "bad.safetensors"), "--refine-step", "41"]) == 2
    assert "refine step 41 outside 0..N = 40" in capsys.readouterr().err


def test_wrong_format_version_is_refused(exported, tmp_path):
    _, path = exported
    with safe_open(path, "np") as f:
        meta = dict(f.metadata(), format_version="2")
    bad = str(tmp_path / "v2.safetensors")
    save_file(load_file(path), bad, metadata=meta)
    with pytest.raises(ValueError, match="format_version"):
        load_model_file(bad)


def test_golden_vectors_regenerate_identically_and_f64_agrees(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    write_golden(str(a), seed=0)
    write_golden(str(b), seed=0)
    for name in ("layers_f32.safetensors", "layers_f64.safetensors", "model.safetensors"):
        ta, tb = load_file(str(a / name)), load_file(str(b / name))
        assert ta.keys() == tb.keys(), name
        for key in ta:
            assert ta[key].dtype == tb[key].dtype and np.array_equal(ta[key], tb[key]), f"{name}: {key}"
        with safe_open(str(a / name), "np") as fa, safe_open(str(b / name), "np") as fb:
            assert fa.metadata() == fb.metadata(), name
    f32, f64 = load_file(str(a / "layers_f32.safetensors")), load_file(str(a / "layers_f64.safetensors"))
    assert f64["eps"].dtype == np.float64
    np.testing.assert_allclose(f32["eps"], f64["eps"], atol=1e-4)
    np.testing.assert_allclose(f32["e2e.output"], f64["e2e.output"], atol=1e-4)
    assert int(f32["e2e.retrieved"][0]) == int(f64["e2e.retrieved"][0])
    with safe_open(str(a / "layers_f32.safetensors"), "np") as f:
        order = json.loads(f.metadata()["order"])
    assert order[0] == "layer.enc.stem" and order[-1] == "eps" and set(order) <= set(f32)
    # The per-layer vectors are the model's own: recompute the first layer from the stored input.
    model = golden_model(0)
    with torch.no_grad():
        stem = model.enc.stem(torch.from_numpy(f32["input.image"]))
    np.testing.assert_allclose(stem.numpy()[0], f32["layer.enc.stem"][0], atol=1e-6)
    assert run_selftest(load_model_file(str(a / "model.safetensors"))) <= 1e-4


def test_default_start_is_the_mean_of_the_nearest_pooled_feature_maps(exported):
    """The default rule (feature-map-mean, k = 5, maps pooled to 8 x 8 cells: windows of 4 px at 32 px) against an
    independent computation: the training images' feature maps averaged over 4 x 4 blocks by a reshape, the
    query's the same way, ranked by mean squared difference; the engine's prediction starts from the mean of
    those 5 motions."""
    from r2diff import _engine

    data, path = exported
    mf = load_model_file(path)
    assert mf.retrieval == RetrievalRule("feature-map-mean", 5, 4)
    with safe_open(path, "np") as f:
        assert json.loads(f.metadata()["retrieval"])["rule"] == "feature-map-mean"
    images = read_split(data, "train", 32).images[:10]
    maps = feature_maps(mf.model, images)  # (10, C, 32, 32)
    c = maps.shape[1]
    blocks = maps.reshape(10, c, 8, 4, 8, 4).mean(dim=(3, 5)).permute(0, 2, 3, 1)
    torch.testing.assert_close(mf.index_pooled, blocks, atol=1e-6, rtol=1e-5)
    predictor = _engine.Predictor(path, start_step=0)  # loading runs the self-test of the mean rule
    assert (predictor.retrieval_rule, predictor.neighbours) == ("feature-map-mean", 5)
    test = read_split(data, "test", 32)
    with h5py_file(data) as f:
        rgbs, depths = f["test/rgb"][:], f["test/depth"][:]
    for i in range(len(rgbs)):
        query = feature_maps(mf.model, test.images[i : i + 1]).reshape(1, c, 8, 4, 8, 4).mean(dim=(3, 5)).permute(0, 2, 3, 1)
        distances = ((blocks - query) ** 2).mean(dim=(1, 2, 3))
        nearest = torch.sort(distances, stable=True).indices[:5]
        out = predictor.predict(rgbs[i], depths[i])
        np.testing.assert_array_equal(out["neighbours"], nearest.numpy())
        np.testing.assert_allclose(out["neighbour_distances"], distances[nearest].numpy(), rtol=1e-4)
        assert out["retrieved"][0] == nearest[0]
        np.testing.assert_allclose(out["start"][0], mf.index_motions[nearest].mean(0).numpy(), atol=1e-6)
        np.testing.assert_array_equal(out["normalised"], out["start"])  # n = 0 executes the start
        assert out["duration"][0] == pytest.approx(mf.mean_duration(nearest), rel=1e-12)


def test_pixels_mean_rule_is_written_and_run_by_the_engine(exported, tmp_path):
    """--retrieval pixels-mean against numpy: the training images' network pixels (depth clipped as the network
    clips it) averaged over 2 x 2 blocks to 16 x 16 cells, each cell standardised by its mean and (floored)
    standard deviation over the training images; the engine's neighbours of every test image are the numpy
    ranking's, its start their mean, and the PyTorch file rule retrieves the same."""
    from r2diff import _engine
    from r2diff.model.retrieval import PIXEL_STD_FLOOR, Query

    data, path = exported
    run = os.path.join(os.path.dirname(path), "run")
    out = str(tmp_path / "pixels.safetensors")
    assert cli.main(["export", run, "--data", data, "--out", out, "--retrieval", "pixels-mean", "--neighbours", "3"]) == 0
    mf = load_model_file(out)
    assert mf.retrieval == RetrievalRule("pixels-mean", 3, 2) and mf.index_pooled is None
    clip = mf.model.cfg.depth_clip

    def cells(images: torch.Tensor) -> np.ndarray:
        x = images.numpy().astype(np.float64)
        if clip:
            x[:, 3] = np.minimum(x[:, 3], clip)
        return x.reshape(len(x), 4, 16, 2, 16, 2).mean(axis=(3, 5)).transpose(0, 2, 3, 1)  # channels-last

    train = cells(read_split(data, "train", 32).images)
    mean, std = train.mean(0), np.maximum(train.std(0, ddof=1), PIXEL_STD_FLOOR)
    np.testing.assert_allclose(mf.index_pixels.mean.numpy(), mean, atol=1e-6)
    np.testing.assert_allclose(mf.index_pixels.std.numpy(), std, rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(mf.index_pixels.codes.numpy(), (train - mean) / std, rtol=1e-4, atol=1e-4)
    predictor = _engine.Predictor(out, start_step=0)  # loading runs the pixels rule's self-test
    assert (predictor.retrieval_rule, predictor.neighbours) == ("pixels-mean", 3)
    test = read_split(data, "test", 32)
    queries = (cells(test.images) - mean) / std
    with h5py_file(data) as f:
        rgbs, depths = f["test/rgb"][:], f["test/depth"][:]
    retriever = mf.retriever()
    for i in range(len(rgbs)):
        distances = ((((train - mean) / std) - queries[i]) ** 2).mean(axis=(1, 2, 3))
        nearest = np.argsort(distances, kind="stable")[:3]
        got = predictor.predict(rgbs[i], depths[i])
        np.testing.assert_array_equal(got["neighbours"], nearest)
        np.testing.assert_allclose(got["neighbour_distances"], distances[nearest], rtol=1e-4)
        np.testing.assert_allclose(got["start"][0], mf.index_motions[nearest].mean(0).numpy(), atol=1e-6)
        torch_rule = retriever.retrieve(Query(feature_maps(mf.model, test.images[i : i + 1]), image=test.images[i : i + 1]))
        assert torch_rule.neighbours == nearest.tolist()


def h5py_file(path):
    import h5py

    return h5py.File(path, "r")


def test_export_keeps_the_papers_ste_rule_on_request(exported, tmp_path, capsys):
    from r2diff import _engine

    data, path = exported
    run = os.path.join(os.path.dirname(path), "run")
    ste = str(tmp_path / "ste.safetensors")
    assert cli.main(["export", run, "--data", data, "--out", ste, "--retrieval", "ste"]) == 0
    mf = load_model_file(ste)
    assert mf.retrieval == RetrievalRule() and mf.index_pooled is None
    assert "retrieval.pooled_maps" not in load_file(ste)
    tensors = load_file(ste)
    out = _engine.Predictor(ste).predict(tensors["selftest.rgb"], tensors["selftest.depth"])
    assert len(out["neighbours"]) == 0 and out["retrieved"][0] == mf.selftest["meta"]["retrieved_index"]
    assert out["duration"][0] == tensors["retrieval.durations"][out["retrieved"][0]]
    # A rule the file cannot hold is refused with its reason, and nothing is written.
    bad = str(tmp_path / "bad.safetensors")
    assert cli.main(["export", run, "--data", data, "--out", bad, "--retrieval", "ste", "--neighbours", "3"]) == 2
    assert "--neighbours and --pool belong to --retrieval feature-map-mean and pixels-mean" in capsys.readouterr().err
    assert cli.main(["export", run, "--data", data, "--out", bad, "--pool", "5"]) == 2
    assert "pool 5 does not divide the network image size 32" in capsys.readouterr().err
    assert cli.main(["export", run, "--data", data, "--out", bad, "--neighbours", "11"]) == 2
    assert "11 neighbours from an index of 10 motions" in capsys.readouterr().err
    assert not os.path.exists(bad)
