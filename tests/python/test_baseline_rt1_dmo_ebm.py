"""The RT1 and DMO-EBM baselines: their discretisation, losses and ranking against references written here, exact
resume, learning on a synthetic dataset, the prediction protocol and the CLI's errors."""

import csv
import subprocess
import sys

import h5py
import numpy as np
import pytest
import torch

from r2diff.baselines import Prediction, dmo_ebm, rt1
from r2diff.baselines import load as load_baseline
from r2diff.model.data import read_split
from r2diff.model.synthetic import write_synthetic_dataset

R2DIFF = [sys.executable, "-m", "r2diff.cli"]


@pytest.fixture(autouse=True)
def _one_thread():
    torch.set_num_threads(1)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    path = write_synthetic_dataset(str(tmp_path_factory.mktemp("data") / "syn.h5"), train=24, test=4, image_size=64,
                                   motion_length=12)
    with h5py.File(path, "r+") as f:  # a fixed rotation: its per-state jitter is white noise no model predicts
        motion = f["train/motion"][...]
        motion[..., 3:9] = [1, 0, 0, 0, 1, 0]
        f["train/motion"][...] = motion
    return path


def _rt1(data, out, iterations, **kw):
    return rt1.Rt1Options(data=data, out=str(out), iterations=iterations, batch_size=8, image_size=64, bins=16, width=8,
                          model_dim=32, heads=2, layers=1, waypoint_dim=8, limit_episodes=16, progress=False, threads=1,
                          checkpoint_every=2, **kw)


def _dmo(data, out, iterations, **kw):
    return dmo_ebm.DmoEbmOptions(data=data, out=str(out), iterations=iterations, batch_size=4, negatives=7,
                                 refine_passes=2, candidates=3, limit_episodes=16, progress=False, threads=1,
                                 checkpoint_every=2, **kw)


def test_bins_cover_the_normalised_range_and_decode_at_their_centres():
    x = torch.linspace(-1, 1, 1001)
    for bins in (2, 16, 256):
        idx = rt1.discretise(x, bins)
        assert idx.min() == 0 and idx.max() == bins - 1
        assert (rt1.bin_centres(idx, bins) - x).abs().max() <= 1.0 / bins + 1e-6
    # Values outside [-1, 1] land in the end bins.
    assert rt1.discretise(torch.tensor([-3.0, 3.0]), 8).tolist() == [0, 7]


def test_rt1_resumes_exactly_logs_validation_and_learns(dataset, tmp_path):
    # A deadline that has passed after the first step stops the run there, with a checkpoint.
    assert rt1.train(_rt1(dataset, tmp_path / "split", 4, val_episodes=4, max_minutes=1e-9)).iteration == 1
    rt1.train(_rt1(dataset, tmp_path / "split", 4, val_episodes=4, resume=True))
    rt1.train(_rt1(dataset, tmp_path / "straight", 4, val_episodes=4))
    a, b = (torch.load(tmp_path / run / rt1.CHECKPOINT, weights_only=False) for run in ("split", "straight"))
    assert a["iteration"] == b["iteration"] == 4
    assert all(torch.equal(a["model"][k], b["model"][k]) for k in a["model"])
    with open(tmp_path / "split" / "train.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert [int(r["iteration"]) for r in rows] == [1, 2, 3, 4] and [bool(r["val_loss"]) for r in rows] == [True, True, False, True]
    with pytest.raises(ValueError, match="iterations differ"):
        rt1.train(_rt1(dataset, tmp_path / "split", 6, val_episodes=4, resume=True))
    # The cross-entropy of uniform logits is log(bins); training on 16 episodes brings it well below.
    result = rt1.train(_rt1(dataset, tmp_path / "learn", 60, lr=3e-3))
    assert result.last_loss < 0.6 * np.log(16)


def test_rt1_predicts_bin_centres_of_the_argmax(dataset, tmp_path):
    rt1.train(_rt1(dataset, tmp_path / "run", 2))
    policy = load_baseline(str(tmp_path / "run"))
    image = read_split(dataset, "test", 64, 1).images
    prediction = policy.predict(image)
    assert isinstance(prediction, Prediction) and prediction.neighbours is None
    logits = policy.net(image)[0]
    expected = (logits.argmax(-1).float() + 0.5) * (2 / 16) - 1
    torch.testing.assert_close(prediction.motion, expected)
    with pytest.raises(ValueError, match="image must be"):
        policy.predict(torch.zeros(1, 4, 32, 32))


def test_perturbations_are_smooth_and_within_their_scale():
    gen = torch.Generator().manual_seed(0)
    motions = torch.zeros(3, 100, 10)
    noisy = dmo_ebm.perturb(motions, 50, gen)
    assert noisy.shape == (3, 50, 100, 10)
    rms = noisy.pow(2).mean(dim=(2, 3)).sqrt()
    assert rms.max() <= 1.5 * dmo_ebm.PERTURBATION and rms.min() < 0.2 * dmo_ebm.PERTURBATION
    # Smooth: the second difference is far below the values (white noise of the same RMS would have ~2.4x).
    second = noisy.diff(n=2, dim=2).pow(2).mean().sqrt()
    assert second < 0.05 * noisy.pow(2).mean().sqrt()


def test_candidates_put_the_positive_first_then_the_batch_then_perturbed_copies():
    motions = torch.arange(5 * 4 * 10, dtype=torch.float32).reshape(5, 4, 10)
    idx = torch.tensor([3, 0, 4])
    c = dmo_ebm.candidate_batch(motions, idx, 5, torch.Generator().manual_seed(0))
    assert c.shape == (3, 6, 4, 10)
    for row, i in enumerate(idx.tolist()):
        assert torch.equal(c[row, 0], motions[i])
        others = [j for j in idx.tolist() if j != i]
        assert all(torch.equal(c[row, 1 + n], motions[j]) for n, j in enumerate(others))
        assert not torch.equal(c[row, 3], motions[i])  # perturbed copies of its own motion, not equal to it


def test_dmo_loss_weights_uv_ten_times():
    truth = torch.zeros(1, 1, 3, 10)
    off_uv, off_z = truth.clone(), truth.clone()
    off_uv[..., 0:2] = 1.0
    off_z[..., 2] = 1.0
    assert dmo_ebm.dmo_loss([off_uv], truth) == pytest.approx(10 * dmo_ebm.dmo_loss([off_z], truth).item())
    assert dmo_ebm.dmo_loss([off_uv, truth.clone()], truth) == pytest.approx(dmo_ebm.dmo_loss([off_uv], truth).item() / 2)


def test_dmo_ebm_resumes_exactly_and_its_energy_ranks_the_true_motion_first(dataset, tmp_path):
    assert dmo_ebm.train(_dmo(dataset, tmp_path / "split", 4, val_episodes=4, max_minutes=1e-9)).iteration == 1
    dmo_ebm.train(_dmo(dataset, tmp_path / "split", 4, val_episodes=4, resume=True))
    dmo_ebm.train(_dmo(dataset, tmp_path / "straight", 4, val_episodes=4))
    a, b = (torch.load(tmp_path / run / dmo_ebm.CHECKPOINT, weights_only=False) for run in ("split", "straight"))
    for part in ("ebm", "dmo"):
        assert all(torch.equal(a[part][k], b[part][k]) for k in a[part]), part
    with open(tmp_path / "split" / "train.csv", newline="") as f:
        assert [r["val_loss"] != "" for r in csv.DictReader(f)] == [True, True, False, True]
    # After training, the EBM gives each training image's own motion a lower energy than most other motions.
    dmo_ebm.train(_dmo(dataset, tmp_path / "learn", 150, lr=2e-3))
    policy = load_baseline(str(tmp_path / "learn"))
    images = read_split(dataset, "train", 64, 16).images
    ranks = []
    with torch.no_grad():
        for i in range(16):
            energies = policy.ebm.energies(policy.ebm.body.features(images[i : i + 1]), policy.motions[None])[0]
            ranks.append(int((energies < energies[i]).sum()))
    assert np.mean(ranks) < 3, ranks  # chance: 7.5
    prediction = policy.predict(images[:1])
    assert prediction.motion.shape == (12, 10) and len(prediction.neighbours) == 1
    assert torch.isfinite(prediction.motion).all()


def test_cli_names_bad_options(dataset, tmp_path):
    for args, message in ((["rt1", "--heads", "3", "--model-dim", "32"], "divisible by --heads"),
                          (["dmo-ebm", "--negatives", "3", "--batch-size", "4"], "at least --batch-size"),
                          (["dmo-ebm", "--image-size", "32"], "cpu preset's 64"),
                          (["dmo-ebm", "--refine-passes", "0"], "--refine-passes must be at least 1")):
        result = subprocess.run(R2DIFF + ["baseline", *args, "--data", dataset, "--out", str(tmp_path / "x"),
                                          "--iterations", "1", "--no-progress"], capture_output=True, text=True)
        assert result.returncode == 2 and message in result.stderr and "Traceback" not in result.stderr, result.stderr
