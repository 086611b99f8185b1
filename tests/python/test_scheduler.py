"""The Scheduler against diffusers' DDPMScheduler and DDIMScheduler `step`, in float64 at 1e-12, for every
prediction type; training targets and loss weights against their definitions."""

import numpy as np
import pytest
import torch
from diffusers import DDIMScheduler, DDPMScheduler

from r2diff.model.scheduler import PREDICTION_TYPES, Scheduler, timesteps
from r2diff.schedule import linear_schedule, tuned_schedule

STEPS = 40


def _ours(kind):
    schedule = tuned_schedule(0.4, steps=STEPS) if kind == "tuned" else linear_schedule(STEPS, 1e-3, 0.1)
    return schedule


def _tensors(seed, shape=(3, 7, 10)):
    g = torch.Generator().manual_seed(seed)
    return [torch.randn(shape, generator=g, dtype=torch.float64) for _ in range(3)]


@pytest.mark.parametrize("prediction_type", PREDICTION_TYPES)
@pytest.mark.parametrize("kind", ["tuned", "linear"])
@pytest.mark.parametrize("inference_steps", [STEPS, 8])  # every step, and strided by 5
def test_ddpm_step_equals_diffusers(prediction_type, kind, inference_steps, float64_diffusers):
    schedule = _ours(kind)
    ours = Scheduler(schedule, prediction_type, torch.float64)
    ref = float64_diffusers(DDPMScheduler, num_train_timesteps=STEPS, trained_betas=schedule.betas[1:],
                            variance_type="fixed_small", clip_sample=False, prediction_type=prediction_type)
    ref.set_timesteps(inference_steps)
    output, x, z = _tensors(1)
    for t in ref.timesteps.tolist():
        prev = ref.previous_timestep(t)
        prev = int(prev) + 1 if prev >= 0 else 0
        # diffusers draws its variance noise from the generator: draw the same z for ours.
        g = torch.Generator().manual_seed(t)
        expected = ref.step(output, t, x, generator=g).prev_sample
        z = torch.randn(x.shape, generator=torch.Generator().manual_seed(t), dtype=torch.float64)
        got = ours.step(output, t + 1, prev, x, z if prev > 0 else None)
        torch.testing.assert_close(got, expected, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("prediction_type", PREDICTION_TYPES)
@pytest.mark.parametrize("eta", [0.0, 0.7])
def test_ddim_step_equals_diffusers(prediction_type, eta, float64_diffusers):
    schedule = _ours("tuned")
    ours = Scheduler(schedule, prediction_type, torch.float64)
    ref = float64_diffusers(DDIMScheduler, num_train_timesteps=STEPS, trained_betas=schedule.betas[1:],
                            clip_sample=False, set_alpha_to_one=True, prediction_type=prediction_type)
    ref.set_timesteps(5)  # diffusers' t = 32, 24, ..., 0 are our n = 33, 25, ..., 1 -> then 0
    output, x, z = _tensors(2)
    for t in ref.timesteps.tolist():
        prev = t - STEPS // 5
        expected = ref.step(output, t, x, eta=eta, variance_noise=z).prev_sample
        got = ours.step(output, t + 1, prev + 1 if prev >= 0 else 0, x, z, kind="ddim", eta=eta)
        torch.testing.assert_close(got, expected, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("prediction_type", PREDICTION_TYPES)
def test_add_noise_target_and_estimates_agree(prediction_type, float64_diffusers):
    schedule = _ours("tuned")
    ours = Scheduler(schedule, prediction_type, torch.float64)
    ref = float64_diffusers(DDPMScheduler, num_train_timesteps=STEPS, trained_betas=schedule.betas[1:],
                            prediction_type=prediction_type)
    x0, z, _ = _tensors(3)
    n = torch.tensor([1, 17, STEPS])
    xn = ours.add_noise(x0, z, n)
    torch.testing.assert_close(xn, ref.add_noise(x0, z, n - 1), rtol=1e-12, atol=1e-12)
    if prediction_type == "v_prediction":
        torch.testing.assert_close(ours.target(x0, z, n), ref.get_velocity(x0, z, n - 1), rtol=1e-12, atol=1e-12)
    # A perfect output recovers the clean motion and the noise.
    x0_hat, eps_hat = ours.estimates(ours.target(x0, z, n), n, xn)
    torch.testing.assert_close(x0_hat, x0, rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(eps_hat, z, rtol=1e-9, atol=1e-9)


def test_residual_scales_and_min_snr_weights():
    schedule = _ours("tuned")
    ab = schedule.alpha_bars
    np.testing.assert_array_equal(Scheduler(schedule, "epsilon").residual_scale_table(), np.ones(STEPS + 1))
    np.testing.assert_allclose(Scheduler(schedule, "sample").residual_scale_table(), 1 / np.sqrt(ab), rtol=1e-15)
    np.testing.assert_array_equal(Scheduler(schedule, "v_prediction").residual_scale_table(), np.zeros(STEPS + 1))
    n = torch.arange(1, STEPS + 1)
    snr = ab[1:] / (1 - ab[1:])
    gamma = float(np.median(snr))
    for kind, expected in (("epsilon", np.minimum(snr, gamma) / snr), ("sample", np.minimum(snr, gamma)),
                           ("v_prediction", np.minimum(snr, gamma) / (snr + 1))):
        np.testing.assert_allclose(Scheduler(schedule, kind).loss_weights(n, gamma).numpy(), expected, rtol=1e-6)
    assert Scheduler(schedule).loss_weights(n, None) is None


def test_timesteps_and_bad_calls():
    assert timesteps(4) == [4, 3, 2, 1, 0]
    assert timesteps(0) == [0]
    assert timesteps(10, "ddim", 4) == [10, 8, 5, 2, 0]  # round half to even, as numpy
    with pytest.raises(ValueError, match="DDIM needs"):
        timesteps(3, "ddim", 4)
    s = Scheduler(_ours("linear"))
    x = torch.zeros(1, 7, 10)
    with pytest.raises(ValueError, match="needs z"):
        s.step(x, 5, 4, x)
    with pytest.raises(ValueError, match="t_prev < t"):
        s.step(x, 5, 5, x)
    with pytest.raises(ValueError, match="unknown prediction type"):
        Scheduler(_ours("linear"), "score")
