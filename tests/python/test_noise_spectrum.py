"""The noise spectrum of a motion basis: noise scaled per DCT term, measured from the neighbour differences,
used by training and by the reverse process, stored in the model file and run by the engine."""

import numpy as np
import pytest
import torch

from r2diff import cli
from r2diff.model.config import preset
from r2diff.model.export import load_model_file, run_selftest
from r2diff.model.motion_basis import SPECTRUM_FLOOR, dct_basis, neighbour_spectrum
from r2diff.model.network import R2DiffNetwork
from r2diff.model.predict import noise_and_refine
from r2diff.model.scheduler import Scheduler
from r2diff.model.synthetic import write_synthetic_dataset
from r2diff.model.train import TrainOptions, train
from r2diff.schedule import dimension_weights, linear_schedule

TINY = {"image_size": 32, "dims": [8, 16, 32, 64], "feature_dim": 16, "num_layers": 1, "num_heads": 2, "ff_dim": 32}
T, K = 12, 4


def _network(spectrum=()):
    torch.manual_seed(0)
    cfg = preset("cpu", **TINY, motion_length=T, motion_basis=K, noise_spectrum=spectrum)
    return R2DiffNetwork(cfg).eval()


def _coefficients(x):
    """All T DCT-II coefficients per dimension, from the cosines (float64)."""
    t = np.arange(T)[:, None] + 0.5
    k = np.arange(T)[None, :]
    cosines = np.sqrt(2.0 / T) * np.cos(np.pi * t * k / T)
    cosines[:, 0] = np.sqrt(1.0 / T)
    return np.einsum("tk,...td->...kd", cosines, np.asarray(x, dtype=np.float64))


def test_shaped_noise_has_each_terms_scale_and_nothing_outside_the_span():
    spectrum = (1.0, 0.5, 0.2, 0.05)
    z = torch.randn((20000, T, 10), generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    shaped = _coefficients(_network(spectrum).to(torch.float64).shape_noise(z))
    std = shaped[:, :K].std(axis=(0, 2))
    np.testing.assert_allclose(std, spectrum, rtol=0.02)
    assert np.abs(shaped[:, K:]).max() < 1e-12
    # Without a spectrum the draw is left as drawn: the projection of each result puts it in the span.
    assert torch.equal(_network().shape_noise(z), z)


def test_neighbour_spectrum_is_the_rms_of_each_terms_neighbour_difference():
    basis = dct_basis(T, K)
    rng = np.random.default_rng(0)
    # Motions of three terms with known spread: term 0 by 2, term 1 by 1, term 3 by 0.5 (term 2 not at all).
    coefficients = np.zeros((6, K, 10))
    coefficients[:, 0, :3] = rng.normal(0, 2.0, (6, 3))
    coefficients[:, 1, :3] = rng.normal(0, 1.0, (6, 3))
    coefficients[:, 3, :3] = rng.normal(0, 0.5, (6, 3))
    motions = np.einsum("tk,jkd->jtd", basis, coefficients)
    neighbour = np.array([1, 2, 3, 4, 5, 0])
    weights = dimension_weights()
    diff = coefficients - coefficients[neighbour]
    rms = np.sqrt((diff**2 * weights).sum(axis=(0, 2)) / (6 * weights.sum()))
    expected = np.maximum(rms / rms.max(), SPECTRUM_FLOOR)
    got = neighbour_spectrum(motions, neighbour, K, weights)
    np.testing.assert_allclose(got, expected, rtol=1e-10, atol=1e-12)
    assert got[0] == 1.0 and got[2] == SPECTRUM_FLOOR  # the largest term is 1, a term with no difference the floor
    with pytest.raises(ValueError, match="no spectrum"):
        neighbour_spectrum(np.repeat(motions[:1], 3, axis=0), np.array([1, 2, 0]), K, weights)
    # A higher floor lifts only the terms below it.
    softer = neighbour_spectrum(motions, neighbour, K, weights, floor=0.3)
    np.testing.assert_allclose(softer, np.maximum(expected, 0.3), rtol=1e-10)


def test_config_checks_the_spectrum():
    with pytest.raises(ValueError, match="one scale per term"):
        preset("cpu", motion_length=T, motion_basis=K, noise_spectrum=(1.0, 0.5))
    with pytest.raises(ValueError, match=r"in \(0, 1\]"):
        preset("cpu", motion_length=T, motion_basis=K, noise_spectrum=(1.0, 0.5, 0.0, 0.1))
    with pytest.raises(ValueError, match="one scale per term"):
        preset("cpu", motion_length=T, motion_basis=0, noise_spectrum=(1.0,))


def test_reverse_process_draws_shaped_noise():
    """With a spectrum the refinement's every draw is shaped: the same network and draws refine differently
    than without it, and equal the flat network's refinement from the draws shaped by hand."""
    spectrum = (1.0, 0.3, 0.1, 0.02)
    shaped_net, flat_net = _network(spectrum), _network()
    scheduler = Scheduler(linear_schedule(20))
    fmap = shaped_net.encode(torch.rand(1, 4, 32, 32, generator=torch.Generator().manual_seed(2)))
    start = flat_net.project(torch.rand(1, T, 10, generator=torch.Generator().manual_seed(3)) * 2 - 1)
    noise = torch.randn((8, 1, T, 10), generator=torch.Generator().manual_seed(4))
    ours = noise_and_refine(shaped_net, fmap, start, scheduler, 7, noise)
    by_hand = noise_and_refine(flat_net, fmap, start, scheduler, 7, shaped_net.shape_noise(noise))
    torch.testing.assert_close(ours, by_hand, atol=1e-6, rtol=1e-6)
    assert not torch.allclose(ours, noise_and_refine(flat_net, fmap, start, scheduler, 7, noise), atol=1e-3)


def test_training_with_neighbour_spectrum_reaches_the_model_file_and_the_engine(tmp_path):
    data = write_synthetic_dataset(str(tmp_path / "syn.h5"), train=10, test=3, image_size=64, motion_length=T)
    overrides = dict(TINY, motion_basis=K)
    options = dict(data=data, iterations=3, batch_size=4, checkpoint_every=3, diffusion_steps=40, progress=False,
                   model_overrides=overrides)
    shaped = train(TrainOptions(out=str(tmp_path / "shaped"), noise_spectrum="neighbours", **options))
    spectrum = shaped.model.cfg.noise_spectrum
    assert len(spectrum) == K and spectrum[0] == 1.0 and all(SPECTRUM_FLOOR <= s <= 1 for s in spectrum)
    assert train(TrainOptions(out=str(tmp_path / "flat"), **options)).model.cfg.noise_spectrum == ()
    softer = train(TrainOptions(out=str(tmp_path / "softer"), noise_spectrum="neighbours", spectrum_floor=0.5,
                                **options)).model.cfg.noise_spectrum
    np.testing.assert_allclose(softer, np.maximum(spectrum, 0.5), rtol=1e-6)
    with pytest.raises(ValueError, match="spectrum-floor"):
        train(TrainOptions(out=str(tmp_path / "bad"), noise_spectrum="neighbours", spectrum_floor=0.0, **options))
    path = str(tmp_path / "model.safetensors")
    assert cli.main(["export", str(tmp_path / "shaped"), "--data", data, "--out", path]) == 0
    mf = load_model_file(path)
    assert mf.model.cfg.noise_spectrum == spectrum
    assert run_selftest(mf) <= 1e-4
    engine = pytest.importorskip("r2diff._engine")
    engine.Predictor(path)  # loading runs the file's self-test: the engine shapes the noise as PyTorch does
    with pytest.raises(ValueError, match="needs --motion-basis"):
        train(TrainOptions(out=str(tmp_path / "none"), noise_spectrum="neighbours",
                           **dict(options, model_overrides=dict(TINY, motion_basis=0))))
