"""The motion bases of model/motion_basis.py against independent references: scipy's B-splines, the cubic
polynomials a cubic spline space holds, and the refinement staying in the span."""

import numpy as np
import pytest
import torch
from scipy.interpolate import BSpline

from r2diff.cli import build_parser
from r2diff.model.config import preset
from r2diff.model.motion_basis import bspline_basis, bspline_knots, bspline_values, dct_basis, motion_basis
from r2diff.model.network import R2DiffNetwork
from r2diff.model.predict import predict
from r2diff.model.retrieval import SteRetriever, index_features
from r2diff.model.scheduler import Scheduler
from r2diff.schedule import linear_schedule
from r2diff.commands.train import model_overrides_from_args


def times(length):
    return (np.arange(length) + 0.5) / length


@pytest.mark.parametrize("length, terms", [(100, 24), (100, 12), (40, 9), (6, 4), (8, 8)])
def test_bspline_values_are_scipys_clamped_cubic_splines(length, terms):
    expected = BSpline.design_matrix(times(length), bspline_knots(terms), 3).toarray()
    np.testing.assert_allclose(bspline_values(length, terms), expected, atol=1e-14)
    # Clamped uniform knots: 4 at each end, the interior evenly spaced.
    np.testing.assert_allclose(bspline_knots(6), [0, 0, 0, 0, 1 / 3, 2 / 3, 1, 1, 1, 1])


@pytest.mark.parametrize("length, terms", [(100, 24), (40, 9), (8, 8)])
def test_bspline_basis_is_an_orthonormal_basis_of_the_splines(length, terms):
    basis = bspline_basis(length, terms)
    np.testing.assert_allclose(basis.T @ basis, np.eye(terms), atol=1e-12)
    splines = bspline_values(length, terms)
    np.testing.assert_allclose(basis @ (basis.T @ splines), splines, atol=1e-12)  # the same span
    # Gram-Schmidt in the splines' order: column k combines splines 0..k with a positive weight on spline k.
    coefficients = np.linalg.lstsq(splines, basis, rcond=None)[0]
    np.testing.assert_allclose(np.tril(coefficients, -1), 0, atol=1e-10)
    assert np.all(np.diag(coefficients) > 0)


def test_bspline_projection_keeps_cubics_and_a_corner_local():
    length = 100
    x = times(length)
    cubic = 0.3 - 2 * x + 5 * x**2 - 4 * x**3
    basis = bspline_basis(length, 12)
    np.testing.assert_allclose(basis @ (basis.T @ cubic), cubic, atol=1e-12)
    # A sharp turn at x = 0.6 (a reach that reverses). The cut cosine series rings over the whole motion; the
    # splines' error stays near the turn, so where the motion is straight (x < 0.35) their projection is.
    turn, straight = np.abs(x - 0.6), x < 0.35
    bspline, dct = bspline_basis(length, 24), dct_basis(length, 24)
    by_bspline, by_dct = bspline @ (bspline.T @ turn), dct @ (dct.T @ turn)
    assert np.abs(by_bspline - turn)[straight].max() < 1e-3 < np.abs(by_dct - turn)[straight].max()
    curvature = np.abs(np.diff([by_bspline, by_dct], 2, axis=1))[:, straight[1:-1]].mean(axis=1)
    assert curvature[0] < curvature[1] / 10


def test_motion_basis_dispatches_and_rejects_bad_sizes():
    np.testing.assert_array_equal(motion_basis("dct", 10, 4), dct_basis(10, 4))
    np.testing.assert_array_equal(motion_basis("bspline", 10, 4), bspline_basis(10, 4))
    with pytest.raises(ValueError, match="kind must be one of"):
        motion_basis("wavelet", 10, 4)
    with pytest.raises(ValueError, match="need K > 3"):
        bspline_basis(10, 3)
    with pytest.raises(ValueError, match="K <= T"):
        bspline_basis(10, 11)


def test_config_checks_the_basis_kind():
    assert preset("cpu").motion_basis_kind == "dct"
    with pytest.raises(ValueError, match="motion_basis_kind must be one of"):
        preset("cpu", motion_basis_kind="wavelet")
    with pytest.raises(ValueError, match="needs motion_basis > 3"):
        preset("cpu", motion_length=12, motion_basis=3, motion_basis_kind="bspline")
    with pytest.raises(ValueError, match="noise_spectrum scales the terms of a dct motion basis"):
        preset("cpu", motion_length=12, motion_basis=4, motion_basis_kind="bspline", noise_spectrum=(1.0, 1.0, 1.0, 1.0))
    # A config written before the kind existed reads as dct.
    data = preset("cpu").to_dict()
    del data["motion_basis_kind"]
    assert type(preset("cpu")).from_dict(data).motion_basis_kind == "dct"


def test_train_option_sets_the_kind():
    args = build_parser().parse_args(["train", "--data", "d.h5", "--out", "run", "--motion-basis", "12",
                                      "--motion-basis-kind", "bspline"])
    assert model_overrides_from_args(args) == {"motion_basis": 12, "motion_basis_kind": "bspline"}
    assert model_overrides_from_args(build_parser().parse_args(["train", "--data", "d.h5", "--out", "run"])) == {}


def test_bspline_refinement_stays_in_the_span():
    torch.manual_seed(0)
    cfg = preset("cpu", image_size=32, dims=(8, 16, 32, 64), feature_dim=16, num_layers=1, num_heads=2, ff_dim=32,
                 motion_length=12, motion_basis=5, motion_basis_kind="bspline")
    model = R2DiffNetwork(cfg).eval()
    images, motions = torch.rand(3, 4, 32, 32), torch.rand(3, 12, 10) * 2 - 1
    feats = index_features(model, images, motions)
    splines = torch.from_numpy(bspline_values(12, 5))
    for sampler in ("ddpm", "ddim"):
        pred = predict(model, images[:1], Scheduler(linear_schedule(20)), SteRetriever(model, motions, feats), n=10,
                       sampler=sampler, ddim_steps=3, generator=torch.Generator().manual_seed(1))
        refined = pred.motion[0].to(torch.float64)
        fit = splines @ torch.linalg.lstsq(splines, refined).solution
        assert (refined - fit).abs().max() < 1e-5  # a combination of the 5 splines, per dimension
        assert (refined - refined.mean(0)).abs().max() > 1e-2
