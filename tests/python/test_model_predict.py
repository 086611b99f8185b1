"""Prediction against independent references: diffusers' DDPM and DDIM schedulers, retrieval identities."""

import numpy as np
import pytest
import torch
from diffusers import DDIMScheduler, DDPMScheduler

from r2diff.model.config import preset
from r2diff.model.network import R2DiffNetwork
from r2diff.model.motion_basis import dct_basis
from r2diff.model.predict import predict, refine
from r2diff.model.retrieval import (CheatRetriever, MseRetriever, PixelIndex, PixelsMeanRetriever, PooledMeanRetriever, Query, RetrievalRule,
                                    SteRetriever, cheat_distances, feature_maps, index_features, index_pooled_maps, top_k)
from r2diff.model.scheduler import Scheduler
from r2diff.schedule import linear_schedule, tuned_schedule

T = 6


def _model(seed=0):
    torch.manual_seed(seed)
    cfg = preset("cpu", image_size=32, dims=(8, 16, 32, 64), feature_dim=16, num_layers=1, num_heads=2, ff_dim=32,
                 motion_length=T)
    return R2DiffNetwork(cfg).eval()


def test_ddpm_refine_equals_diffusers_ancestral_steps():
    model = _model()
    schedule = tuned_schedule(0.3, steps=40)
    scheduler = Scheduler(schedule)
    ref = DDPMScheduler(num_train_timesteps=40, trained_betas=schedule.betas[1:], variance_type="fixed_small",
                        clip_sample=False, prediction_type="epsilon")
    ref.set_timesteps(40)
    fmap = model.encode(torch.rand(1, 4, 32, 32))
    start = torch.rand(2, T, 10) * 2 - 1
    n = 7
    eps0 = torch.randn(2, T, 10)
    x_n = scheduler.add_noise(start, eps0, n)
    torch.testing.assert_close(x_n, ref.add_noise(start, eps0, torch.tensor([n - 1])), atol=1e-6, rtol=1e-6)
    # diffusers draws its variance noise with torch.randn(generator=...) once per step; replay the same draws.
    g_ours, g_ref = torch.Generator().manual_seed(5), torch.Generator().manual_seed(5)
    noise = torch.stack([torch.randn((2, T, 10), generator=g_ours) for _ in range(n)])
    ours = refine(model, fmap, x_n, scheduler, n, noise=noise)
    x = x_n
    with torch.no_grad():
        for k in range(n, 0, -1):
            eps = model.model_output(fmap, x, torch.full((2,), k))
            x = ref.step(eps, k - 1, x, generator=g_ref).prev_sample
    torch.testing.assert_close(ours, x, atol=2e-5, rtol=1e-5)


def test_ddim_refine_equals_diffusers_ddim():
    model = _model(1)
    schedule = linear_schedule(20, 1e-3, 0.2)
    ref = DDIMScheduler(num_train_timesteps=20, trained_betas=schedule.betas[1:], clip_sample=False,
                        set_alpha_to_one=True, prediction_type="epsilon")
    ref.set_timesteps(4)  # spacing 20 // 4 = 5: our n = 20, 15, 10, 5 -> 0 are diffusers' t = 19, 14, 9, 4 -> -1
    fmap = model.encode(torch.rand(1, 4, 32, 32))
    x_n = torch.randn(1, T, 10)
    ours = refine(model, fmap, x_n, Scheduler(schedule), 20, "ddim", 4)
    x = x_n
    with torch.no_grad():
        for n in (20, 15, 10, 5):
            eps = model.model_output(fmap, x, torch.tensor([n]))
            x = ref.step(eps, n - 1, x, eta=0.0).prev_sample
    torch.testing.assert_close(ours, x, atol=2e-5, rtol=1e-5)


def test_motion_basis_keeps_the_refinement_in_its_span():
    torch.manual_seed(0)
    cfg = preset("cpu", image_size=32, dims=(8, 16, 32, 64), feature_dim=16, num_layers=1, num_heads=2, ff_dim=32,
                 motion_length=12, motion_basis=4)
    model = R2DiffNetwork(cfg).eval()
    images, motions = torch.rand(3, 4, 32, 32), torch.rand(3, 12, 10) * 2 - 1
    feats = index_features(model, images, motions)
    basis = torch.from_numpy(dct_basis(12, 12)).to(torch.float32)
    for sampler in ("ddpm", "ddim"):
        pred = predict(model, images[:1], Scheduler(linear_schedule(20)), SteRetriever(model, motions, feats), n=10,
                       sampler=sampler, ddim_steps=3, generator=torch.Generator().manual_seed(1))
        coefficients = basis.T @ pred.motion[0]  # all 12 DCT-II coefficients per dimension
        assert coefficients[:4].abs().max() > 1e-2
        assert coefficients[4:].abs().max() < 1e-5
        # The retrieved motion itself is reported unprojected.
        torch.testing.assert_close(pred.retrieved[0], motions[int(pred.indices[0])])


def _index(model, j=5, seed=3):
    g = torch.Generator().manual_seed(seed)
    images = torch.rand((j, 4, 32, 32), generator=g)
    motions = torch.rand((j, T, 10), generator=g) * 1.6 - 0.8
    return images, motions, index_features(model, images, motions)


def test_ste_retrieval_of_a_training_image_finds_itself():
    model = _model(2)
    images, motions, feats = _index(model)
    scheduler = Scheduler(linear_schedule(10))
    for i in range(len(images)):
        pred = predict(model, images[i : i + 1], scheduler, SteRetriever(model, motions, feats, k=2), n=0)
        assert int(pred.indices[0]) == i
        assert float(pred.distances[i]) == pytest.approx(0.0, abs=1e-5)
        assert float(pred.distances[pred.indices[1]]) >= float(pred.distances[i])
        # n = 0 means no refinement: the output is the retrieved motion itself, one per retrieved entry.
        torch.testing.assert_close(pred.motion[0], motions[i])
        torch.testing.assert_close(pred.motion[1], motions[int(pred.indices[1])])


def test_mse_and_cheat_retrieval():
    model = _model(3)
    images, motions, feats = _index(model)
    with torch.no_grad():
        query = Query(model.encode(images[2:3]), truth=motions[4] + 0.01)
    mse = MseRetriever(motions, feature_maps(model, images)).retrieve(query)
    assert mse.indices.tolist() == [2] and float(mse.distances[2]) == pytest.approx(0.0, abs=1e-10)
    torch.testing.assert_close(mse.starts, motions[2:3])
    assert mse.neighbours is None
    assert CheatRetriever(motions).retrieve(query).indices.tolist() == [4]
    with pytest.raises(ValueError, match="ground-truth"):
        CheatRetriever(motions).retrieve(Query(query.feature_map))
    # Rotation counts with w_r, grasp not at all (w_g = 0): a grasp-only difference is invisible.
    shifted = motions[1].clone()
    shifted[:, 9] += 5.0
    assert float(cheat_distances(shifted, motions)[1]) == 0.0


def test_averaging_retrievers_start_from_the_mean_of_their_nearest_entries():
    model = _model(3)
    images, motions, feats = _index(model)
    with torch.no_grad():
        query = Query(model.encode(images[1:2]))
    mean = MseRetriever(motions, feature_maps(model, images), k=3, average=True).retrieve(query)
    order = torch.sort(((feature_maps(model, images) - query.feature_map) ** 2).mean((1, 2, 3)), stable=True).indices[:3]
    assert mean.neighbours == order.tolist() and mean.neighbours[0] == 1
    torch.testing.assert_close(mean.starts, motions[order].mean(0, keepdim=True))
    rule = RetrievalRule("feature-map-mean", neighbours=2, pool=4)
    pooled = PooledMeanRetriever(motions, index_pooled_maps(model, images, 4), rule).retrieve(query)
    assert len(pooled.neighbours) == 2 and pooled.neighbours[0] == 1 and pooled.starts.shape == (1, T, 10)
    torch.testing.assert_close(pooled.starts[0], motions[pooled.indices].mean(0))
    with pytest.raises(ValueError, match="1 <= k <= 5"):
        SteRetriever(model, motions, feats, k=6)
    # pixels-mean: a training image retrieves itself first (its distance is 0), and the start is its k entries' mean
    pixels = PixelsMeanRetriever(model, motions, PixelIndex.of_images(model, images), k=2)
    own = pixels.retrieve(Query(query.feature_map, image=images[1:2]))
    assert own.neighbours[0] == 1 and own.distances[1] == 0 and bool((own.distances > 0).sum() == len(motions) - 1)
    torch.testing.assert_close(own.starts[0], motions[own.indices].mean(0))
    with pytest.raises(ValueError, match="needs the query image"):
        pixels.retrieve(query)
    with pytest.raises(ValueError, match="4 pixel codes for an index of 5"):
        PixelsMeanRetriever(model, motions, PixelIndex.of_images(model, images[:4]))


def test_top_k_order_and_ties():
    d = torch.tensor([3.0, 1.0, 2.0, 1.0])
    assert top_k(d, 3).tolist() == [1, 3, 2]
    with pytest.raises(ValueError, match="top-k"):
        top_k(d, 5)


def test_injected_noise_reproduces_and_is_checked():
    model = _model(4)
    images, motions, feats = _index(model)
    coef = Scheduler(linear_schedule(30))
    noise = torch.randn(6, 1, T, 10)
    ste = SteRetriever(model, motions, feats)
    a = predict(model, images[:1], coef, ste, n=5, noise=noise).motion
    b = predict(model, images[:1], coef, ste, n=5, noise=noise.clone()).motion
    c = predict(model, images[:1], coef, ste, n=5,
                generator=torch.Generator().manual_seed(9)).motion
    assert torch.equal(a, b) and not torch.equal(a, c)
    with pytest.raises(ValueError, match="injected noise must have shape"):
        predict(model, images[:1], coef, ste, n=5, noise=torch.zeros(5, 1, T, 10))


def test_rand_mode_starts_from_noise_at_N():
    model = _model(5)
    coef = Scheduler(linear_schedule(8))
    noise = torch.randn(9, 1, T, 10)
    pred = predict(model, torch.rand(1, 4, 32, 32), coef, None, noise=noise)
    assert pred.retrieved is None and pred.motion.shape == (1, T, 10)
    fmap = model.encode(torch.rand(1, 4, 32, 32))
    assert np.isfinite(pred.motion.numpy()).all()
    with pytest.raises(ValueError, match="unknown sampler"):
        predict(model, torch.rand(1, 4, 32, 32), coef, None, sampler="euler")
    with pytest.raises(ValueError, match="outside"):
        refine(model, fmap, noise[0], coef, 9, noise=noise[1:])
