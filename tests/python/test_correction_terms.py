"""ModelConfig.correction_terms: a refinement from a given motion keeps the first K' DCT terms of its correction,
checked against scipy's orthonormal DCT-II."""

import numpy as np
import pytest
import torch
from scipy.fft import dct

from r2diff.model.config import preset
from r2diff.model.network import R2DiffNetwork
from r2diff.model.predict import predict
from r2diff.model.retrieval import SteRetriever, index_features
from r2diff.model.scheduler import Scheduler
from r2diff.schedule import linear_schedule

LENGTH = 12


def tiny(**changes) -> R2DiffNetwork:
    torch.manual_seed(0)
    cfg = preset("cpu", image_size=32, dims=(8, 16, 32, 64), feature_dim=16, num_layers=1, num_heads=2, ff_dim=32,
                 motion_length=LENGTH, **changes)
    return R2DiffNetwork(cfg).eval()


def terms(motion: torch.Tensor) -> np.ndarray:
    """DCT-II coefficients (orthonormal) over the states of (..., T, D) motions."""
    return dct(motion.to(torch.float64).numpy(), type=2, norm="ortho", axis=-2)


@pytest.mark.parametrize("kept", [1, 3, LENGTH])
def test_keep_correction_replaces_the_slow_terms_of_the_start(kept):
    model = tiny()
    start, refined = torch.randn(2, LENGTH, 10, dtype=torch.float64), torch.randn(2, LENGTH, 10, dtype=torch.float64)
    out = model.keep_correction(start, refined, kept)
    np.testing.assert_allclose(terms(out)[..., :kept, :], terms(refined)[..., :kept, :], atol=1e-12)
    np.testing.assert_allclose(terms(out)[..., kept:, :], terms(start)[..., kept:, :], atol=1e-12)
    assert model.keep_correction(start, refined, 0) is refined
    assert model.keep_correction(start, refined) is refined  # the config's: 0


def test_prediction_keeps_the_config_terms_from_a_retrieved_start_only():
    kept, plain = tiny(correction_terms=3), tiny()
    assert kept.cfg.correction_terms == 3
    plain.load_state_dict(kept.state_dict())
    images, motions = torch.rand(3, 4, 32, 32), torch.rand(3, LENGTH, 10) * 2 - 1
    feats = index_features(kept, images, motions)
    scheduler = Scheduler(linear_schedule(20))
    for sampler in ("ddpm", "ddim"):
        def run(model):
            return predict(model, images[:1], scheduler, SteRetriever(model, motions, feats, k=2), n=10,
                           sampler=sampler, ddim_steps=3, generator=torch.Generator().manual_seed(1))

        a, b = run(kept), run(plain)
        assert torch.equal(a.retrieved, b.retrieved)
        change_kept, change_plain = terms(a.motion - a.retrieved), terms(b.motion - b.retrieved)
        np.testing.assert_allclose(change_kept[:, :3], change_plain[:, :3], atol=1e-5)
        np.testing.assert_allclose(change_kept[:, 3:], 0, atol=1e-5)
        assert np.abs(change_plain[:, 3:]).max() > 1e-2
    # From random noise there is no motion to correct: the same prediction as without the option.
    rand = [predict(m, images[:1], scheduler, None, generator=torch.Generator().manual_seed(2)).motion for m in (kept, plain)]
    assert torch.equal(*rand)


def test_config_checks_the_correction_terms():
    with pytest.raises(ValueError, match="correction_terms must lie in 0..motion_length = 12, got 13"):
        tiny(correction_terms=13)
    with pytest.raises(ValueError, match="correction_terms"):
        tiny(correction_terms=-1)
