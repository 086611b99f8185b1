"""r2diff import-checkpoint: the authors' state_dict layout (a fixture of their key names and shapes, facts
read from their code) into the paper preset, round-tripped from a random network of ours."""

import json
import os
import math
import re
from pathlib import Path

import numpy as np
import pytest
import torch

from r2diff.cli import main
from r2diff.model.config import preset
from r2diff.model.network import R2DiffNetwork
from r2diff.model.train import load_checkpoint
from r2diff.motion_state import rot6d, rot6d_to_matrix, rot6d_transposed

FIXTURE = Path(__file__).parents[1] / "fixtures" / "authors_r2diff_state_dict.json"
T = 12


def authors_keys() -> dict:
    return {name: tuple(shape) for name, shape in json.loads(FIXTURE.read_text())["keys"]}


def to_authors_layout(ours: dict) -> dict:
    """Our paper state_dict written as the authors' Denoising_Diffusion stores it (written from the fixture
    and their module names, independently of r2diff.model.authors)."""
    prefixes = {"predictor.motion_embed.": "predictor.query_emb_model.query_emb_model.",
                "predictor.step_embed.": "predictor.steps_encoder.linear_layer.",
                "predictor.layers.": "predictor.seqTransEncoder.layers.",
                "predictor.heads.": "predictor.output_module_dict."}
    groups = {"uv": [0, 1], "z": [2], "rotation": [3, 4, 5, 6, 7, 8], "grasp_state": [9]}
    their_columns = [dim for name in sorted(groups) for dim in groups[name]]  # Query_emb_model sorts its keys
    theirs = {}
    for key, value in ours.items():
        if key in ("grid_scale", "grid_offset"):
            continue
        name = key
        for mine, their in prefixes.items():
            if key.startswith(mine):
                name = their + key[len(mine):]
        parts = name.split(".")
        if parts[:2] == ["dec", "stages"] and parts[3] == "0":  # their 1x1 conv sits in a ConvBlock
            name = ".".join(parts[:4] + ["conv"] + parts[4:])
        theirs[name] = value.clone()
    first = "predictor.query_emb_model.query_emb_model.0.weight"
    theirs[first] = ours["predictor.motion_embed.0.weight"][:, their_columns].clone()
    # Their PositionalEncoding, float32 as they compute it.
    d = ours["predictor.motion_embed.0.weight"].shape[0]
    position = torch.arange(0, 5000, dtype=torch.float).unsqueeze(1)
    div_term = torch.exp(torch.arange(0, d, 2).float() * (-math.log(10000.0) / d))
    pe = torch.zeros(5000, d)
    pe[:, 0::2], pe[:, 1::2] = torch.sin(position * div_term), torch.cos(position * div_term)
    theirs["predictor.sequence_pos_encoder.pe"] = pe.unsqueeze(0).transpose(0, 1)
    return theirs


@pytest.fixture(scope="module")
def network():
    """A random paper-preset network whose every parameter is perturbed (layer scales and PReLU slopes too)."""
    torch.manual_seed(0)
    model = R2DiffNetwork(preset("paper", motion_length=T)).eval()
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.05 * torch.randn_like(p))
    return model


@pytest.fixture(scope="module")
def authors_files(network, tmp_path_factory):
    folder = tmp_path_factory.mktemp("authors_run")
    (folder / "model").mkdir()
    checkpoint = folder / "model" / "model_iter10000.pth"
    torch.save({"model": to_authors_layout(network.state_dict()), "optimizer": {}, "epoch": 3, "iteration": 10000}, checkpoint)
    (folder / "forward_config.json").write_text(json.dumps({"max_steps": 1000, "start": 1e-5, "end": 0.0123}))
    return checkpoint


def test_helper_writes_exactly_the_fixture_layout(network):
    facts = json.loads(FIXTURE.read_text())
    assert facts["entries"] == len(facts["keys"]) == 426
    written = {k: tuple(v.shape) for k, v in to_authors_layout(network.state_dict()).items()}
    assert written == authors_keys()
    assert sum(math.prod(s) for k, s in authors_keys().items() if k not in facts["buffers"]) == facts["parameters"] == 37_701_846


def test_import_round_trips_to_equal_outputs(network, authors_files, tmp_path):
    assert main(["import-checkpoint", str(authors_files), "--out", str(tmp_path / "run"), "--motion-length", str(T)]) == 0
    ckpt = load_checkpoint(str(tmp_path / "run"))
    assert ckpt["config"]["rotation_6d"] == "rows" and ckpt["iteration"] == 10000
    assert ckpt["schedule"]["kind"] == "authors-linear" and ckpt["betas"][1] == pytest.approx(1e-5) and ckpt["betas"][-1] == pytest.approx(0.0123)
    imported = R2DiffNetwork(network.cfg.replace(rotation_6d="rows")).eval()
    imported.load_state_dict(ckpt["ema"])
    g = torch.Generator().manual_seed(1)
    image = torch.rand(1, 4, 256, 256, generator=g)
    x = torch.rand(2, T, 10, generator=g) * 2 - 1
    steps = torch.tensor([3, 800])
    with torch.no_grad():
        assert (imported.encode(image) - network.encode(image)).abs().max() <= 1e-6
        assert (imported(image.expand(2, -1, -1, -1), x, steps) - network(image.expand(2, -1, -1, -1), x, steps)).abs().max() <= 1e-6
    # Their normalisation is the grid coordinate itself; z, rotation and grasp pass unchanged.
    assert torch.equal(ckpt["ema"]["grid_scale"], torch.ones(2)) and torch.equal(ckpt["ema"]["grid_offset"], torch.zeros(2))
    assert ckpt["normaliser_min"].tolist() == [0, 0] + [-1] * 8 and ckpt["normaliser_max"].tolist() == [255, 255] + [1] * 8


def save_variant(authors_files, tmp_path, change) -> Path:
    raw = torch.load(authors_files, weights_only=True)
    change(raw["model"])
    path = tmp_path / "model" / "variant.pth"
    path.parent.mkdir(exist_ok=True)
    torch.save(raw, path)
    (tmp_path / "forward_config.json").write_text((authors_files.parents[1] / "forward_config.json").read_text())
    return path


def rename(key, new):
    def change(state):
        state[new] = state.pop(key)
    return change


def reshape(key):
    def change(state):
        state[key] = state[key][:-1]
    return change


@pytest.mark.parametrize("change, message", [
    (rename("predictor.seqTransEncoder.layers.3.linear1.weight", "predictor.seqTransEncoder.layers.3.linear9.weight"),
     "key 'predictor.seqTransEncoder.layers.3.linear9.weight' is not a parameter"),
    (reshape("predictor.output_module_dict.rotation.4.linear.bias"),
     r"key 'predictor.output_module_dict.rotation.4.linear.bias' has shape \(5,\), the paper preset needs \(6,\)"),
    (lambda state: state.pop("enc.stages.2.8.gamma"), "1 keys of the authors' network are missing, first 'enc.stages.2.8.gamma'"),
    (lambda state: state["predictor.sequence_pos_encoder.pe"].mul_(2), "differs from the sinusoid position table"),
    (lambda state: state.pop("predictor.sequence_pos_encoder.pe"), "'predictor.sequence_pos_encoder.pe' .* is missing"),
])
def test_a_checkpoint_of_another_layout_is_refused_naming_the_key(authors_files, tmp_path, capsys, change, message):
    path = save_variant(authors_files, tmp_path, change)
    assert main(["import-checkpoint", str(path), "--out", str(tmp_path / "run"), "--motion-length", str(T)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("r2diff import-checkpoint: ") and len(err.strip().splitlines()) == 1
    assert re.search(message, err), err
    assert not (tmp_path / "run").exists()


def test_bad_files_are_one_line(tmp_path, capsys, authors_files):
    (tmp_path / "junk.pth").write_bytes(b"not a checkpoint")
    cases = [
        ([str(tmp_path / "missing.pth"), "--forward-config", "x.json"], "no such checkpoint file"),
        ([str(tmp_path / "junk.pth"), "--forward-config", str(authors_files.parents[1] / "forward_config.json")], "not a PyTorch checkpoint"),
        ([str(tmp_path / "junk.pth")], "no forward_config.json beside"),
        ([str(authors_files), "--model-file", str(tmp_path / "m.safetensors")], "--model-file needs --data"),
    ]
    for args, message in cases:
        assert main(["import-checkpoint", *args, "--out", str(tmp_path / "run")]) == 2
        err = capsys.readouterr().err
        assert message in err and len(err.strip().splitlines()) == 1, err
    (tmp_path / "bad.json").write_text(json.dumps({"max_steps": 10}))
    assert main(["import-checkpoint", str(authors_files), "--forward-config", str(tmp_path / "bad.json"), "--out", str(tmp_path / "run")]) == 2
    assert "not the authors' forward_config.json" in capsys.readouterr().err


def test_imported_model_file_speaks_columns_in_both_engines(network, authors_files, tmp_path):
    """With --data the run becomes a model file; its index holds the dataset's motions in the network's row
    convention, and both engines hand back the dataset's columns."""
    from r2diff.model.export import load_model_file
    from r2diff.model.synthetic import write_synthetic_dataset

    data = write_synthetic_dataset(str(tmp_path / "synthetic.h5"), train=3, test=1, image_size=256, motion_length=T)
    out = tmp_path / "imported.safetensors"
    assert main(["import-checkpoint", str(authors_files), "--out", str(tmp_path / "run"), "--data", data, "--model-file", str(out)]) == 0
    mf = load_model_file(str(out))
    assert mf.model.cfg.rotation_6d == "rows" and mf.metadata["training"]["imported"]["authors_iteration"] == 10000
    import h5py

    with h5py.File(data) as f:
        motions = f["train/motion"][:3].astype(np.float64)
    index = mf.index_motions.numpy().astype(np.float64)
    np.testing.assert_allclose(index[..., 3:9], rot6d_transposed(motions[..., 3:9]), atol=1e-6)
    expected = motions.copy()
    expected[..., 3:9] = rot6d(rot6d_to_matrix(motions[..., 3:9]))  # both readers orthonormalise
    np.testing.assert_allclose(mf.normaliser.denormalise(index), expected, atol=1e-4)

    _engine = pytest.importorskip("r2diff._engine")
    predictor = _engine.Predictor(str(out))
    x = np.random.default_rng(0).uniform(-1, 1, (T, 10)).astype(np.float32)
    np.testing.assert_allclose(predictor.denormalise(x), mf.normaliser.denormalise(x.astype(np.float64)), atol=1e-9)


def test_import_finds_the_config_beside_a_symlink_and_changes_nothing_it_did_not_finish(authors_files, tmp_path, capsys):
    from r2diff.model.synthetic import write_synthetic_dataset

    store, given = tmp_path / "store", tmp_path / "given"
    store.mkdir()
    given.mkdir()
    (store / "ckpt.pth").write_bytes(authors_files.read_bytes())  # no forward_config.json near the target
    (given / "forward_config.json").write_text((authors_files.parents[1] / "forward_config.json").read_text())
    (given / "ckpt.pth").symlink_to(store / "ckpt.pth")
    run = tmp_path / "run"
    assert main(["import-checkpoint", str(given / "ckpt.pth"), "--out", str(run), "--motion-length", str(T)]) == 0
    capsys.readouterr()
    # An existing run is refused unless --force replaces it.
    assert main(["import-checkpoint", str(given / "ckpt.pth"), "--out", str(run), "--motion-length", str(T)]) == 2
    assert "holds a run already" in capsys.readouterr().err
    assert main(["import-checkpoint", str(given / "ckpt.pth"), "--out", str(run), "--motion-length", str(T), "--force"]) == 0
    # A failed export leaves neither the run it made nor a model file.
    data = write_synthetic_dataset(str(tmp_path / "synthetic.h5"), train=3, test=1, image_size=256, motion_length=T)
    model = tmp_path / "m.safetensors"
    assert main(["import-checkpoint", str(authors_files), "--out", str(tmp_path / "new"), "--data", data, "--model-file",
                 str(model), "--selftest-episode", "5"]) == 2
    assert "--selftest-episode 5" in capsys.readouterr().err
    assert not (tmp_path / "new").exists() and not model.exists() and not list(tmp_path.glob("m.safetensors*"))
    # A model file is written as open() writes files (safetensors itself writes 0600).
    assert main(["import-checkpoint", str(authors_files), "--out", str(tmp_path / "new"), "--data", data, "--model-file",
                 str(model)]) == 0
    umask = os.umask(0)
    os.umask(umask)
    assert model.stat().st_mode & 0o777 == 0o666 & ~umask
