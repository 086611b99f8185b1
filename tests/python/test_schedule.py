"""Schedule tuning against the paper's equations, brute-force references, hand-computed cases and diffusers."""

import json
import math
import statistics

import h5py
import numpy as np
import pytest
import torch

from r2diff import cli
from r2diff import schedule as sch


def random_motions(seed, count=40, length=8, scale=1.0):
    rng = np.random.default_rng(seed)
    return np.clip(rng.normal(0.0, 0.4 * scale, (count, length, sch.STATE_DIM)), -1, 1)


def brute_force_neighbour(motions, i, rank, weights):
    """k-th nearest other motion by explicit loops over every scalar of the motion (the paper's Eq.)."""
    count, length, dims = motions.shape
    candidates = []
    for j in range(count):
        if j == i:
            continue
        total = 0.0
        for t in range(length):
            for d in range(dims):
                total += weights[d] * (motions[i, t, d] - motions[j, t, d]) ** 2
        candidates.append((total, j))
    candidates.sort()
    return candidates[rank - 1]


# --- nearest neighbours ---------------------------------------------------------------------------


@pytest.mark.parametrize("rank", [1, 2, 5, 10])
def test_rank_k_is_the_kth_nearest_by_brute_force(rank):
    motions = random_motions(seed=rank, count=15, length=4)
    weights = sch.dimension_weights(0.01, 0.0)
    stats = sch.nearest_neighbours(motions, rank=rank)
    for i in range(len(motions)):
        distance, j = brute_force_neighbour(motions, i, rank, weights)
        assert stats.neighbour[i] == j
        assert stats.distance[i] == pytest.approx(distance, rel=1e-12, abs=1e-15)


def test_neighbour_is_never_the_motion_itself_even_with_duplicates():
    motions = random_motions(seed=3, count=20)
    motions[7] = motions[3]  # an exact duplicate: distance 0 to another motion
    for rank in (1, 2, 3, 19):
        stats = sch.nearest_neighbours(motions, rank=rank)
        assert np.all(stats.neighbour != np.arange(len(motions)))
    stats = sch.nearest_neighbours(motions, rank=1)
    assert stats.neighbour[3] == 7 and stats.neighbour[7] == 3
    assert stats.distance[3] == 0.0


def test_weights_change_which_motion_is_nearest():
    # Motion 1 differs from 0 in rotation only (large), motion 2 in position only (small).
    motions = np.zeros((3, 1, sch.STATE_DIM))
    motions[1, 0, 3] = 1.0  # rotation diff^2 = 1 -> weighted 0.01
    motions[2, 0, 0] = 0.2  # position diff^2 = 0.04
    assert sch.nearest_neighbours(motions, w_rot=0.01).neighbour[0] == 1
    assert sch.nearest_neighbours(motions, w_rot=1.0).neighbour[0] == 2
    motions[1, 0, 9] = 1.0  # grasp ignored at w_g = 0, decisive at w_g = 1
    assert sch.nearest_neighbours(motions, w_rot=0.01, w_grasp=0.0).neighbour[0] == 1
    assert sch.nearest_neighbours(motions, w_rot=0.01, w_grasp=1.0).neighbour[0] == 2


def test_hand_computed_statistics_and_targets():
    # Three one-state motions; by hand:
    #   0 = origin; 1 = (u=0.3, rot0=0.5); 2 = (u=-1, z=0.1)
    #   d(0,1) = 0.09 + 0.01*0.25 = 0.0925, d(0,2) = 1 + 0.01 = 1.01, d(1,2) = 1.69 + 0.01 + 0.0025 = 1.7025
    #   neighbours: 0 -> 1, 1 -> 0, 2 -> 0 (1.01 < 1.7025)
    motions = np.zeros((3, 1, sch.STATE_DIM))
    motions[1, 0, 0], motions[1, 0, 3] = 0.3, 0.5
    motions[2, 0, 0], motions[2, 0, 2] = -1.0, 0.1
    stats = sch.nearest_neighbours(motions)
    np.testing.assert_array_equal(stats.neighbour, [1, 0, 0])
    np.testing.assert_allclose(stats.distance, [0.0925, 0.0925, 1.01], rtol=1e-14)
    # Paper: per-motion max of weighted diff^2 = [0.09, 0.09, 1.0]; max 1 -> alpha_bar_N = 1/2.
    np.testing.assert_allclose(stats.max_weighted, [0.09, 0.09, 1.0], rtol=1e-14)
    distance = sch.reduce_statistic(sch.statistic_values(stats, "paper"), "max")
    assert distance == pytest.approx(1.0, rel=1e-14)
    assert sch.target_alpha_bar(distance, "paper") == pytest.approx(0.5, rel=1e-14)
    # Code: uv maxima [0.09, 0.09, 1.0], z maxima [0, 0, 0.01]; max 1, sigma 2 -> 4 / 5.
    np.testing.assert_allclose(stats.max_uv, [0.09, 0.09, 1.0], rtol=1e-14)
    np.testing.assert_allclose(stats.max_z, [0.0, 0.0, 0.01], rtol=1e-14, atol=1e-18)
    values = sch.statistic_values(stats, "code")
    assert sch.target_alpha_bar(sch.reduce_statistic(values, "max"), "code", sigma=2.0) == pytest.approx(0.8)
    # mean over the 6 values (0.09+0.09+1+0+0+0.01)/6 = 0.19833...; median (0.01+0.09)/2 = 0.05
    assert sch.reduce_statistic(values, "mean") == pytest.approx(1.19 / 6, rel=1e-14)
    assert sch.reduce_statistic(values, "median") == pytest.approx(0.05, rel=1e-14)


def test_rotation_weight_enters_the_paper_target_but_not_the_code_target():
    motions = np.zeros((2, 1, sch.STATE_DIM))
    motions[1, 0, 0] = 0.05  # position diff^2 = 0.0025
    motions[1, 0, 4] = 2.0  # rotation diff^2 = 4 -> weighted 0.04
    stats = sch.nearest_neighbours(motions)
    assert sch.reduce_statistic(sch.statistic_values(stats, "paper")) == pytest.approx(0.04, rel=1e-14)
    assert sch.reduce_statistic(sch.statistic_values(stats, "code")) == pytest.approx(0.0025, rel=1e-14)


@pytest.mark.parametrize("statistic", ["mean", "median", "mean+2std", "max"])
def test_statistics_match_the_python_statistics_module(statistic):
    values = np.random.default_rng(11).exponential(size=37)
    reference = {
        "mean": statistics.fmean(values),
        "median": statistics.median(values),
        "mean+2std": statistics.fmean(values) + 2 * statistics.stdev(values),
        "max": max(values),
    }[statistic]
    assert sch.reduce_statistic(values, statistic) == pytest.approx(reference, rel=1e-13)


def test_paper_target_makes_the_noise_inequality_tight():
    # Paper Eqs.: sqrt(alpha_bar_N) * sqrt(D_0) <= sqrt(1 - alpha_bar_N) for every motion and dimension,
    # with equality at the largest D_0 (the smallest noise that covers every neighbour).
    motions = random_motions(seed=5, count=30)
    stats = sch.nearest_neighbours(motions)
    weights = sch.dimension_weights()
    d0 = (motions - motions[stats.neighbour]) ** 2 * weights
    alpha_bar = sch.target_alpha_bar(float(d0.max()), "paper")
    assert np.all(np.sqrt(alpha_bar * d0) <= np.sqrt(1 - alpha_bar) * (1 + 1e-12))
    assert math.sqrt(alpha_bar * d0.max()) == pytest.approx(math.sqrt(1 - alpha_bar), rel=1e-12)


def test_bad_motion_input_is_rejected_with_a_clear_message():
    with pytest.raises(ValueError, match=r"\(J, T, 10\)"):
        sch.nearest_neighbours(np.zeros((5, 4, 9)))
    with pytest.raises(ValueError, match="rank 3 needs at least 4 motions"):
        sch.nearest_neighbours(np.zeros((3, 4, 10)), rank=3)
    bad = np.zeros((3, 4, 10))
    bad[1, 2, 3] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        sch.nearest_neighbours(bad)


# --- the gamma solver -----------------------------------------------------------------------------


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("formula,statistic", [("paper", "max"), ("code", "max"), ("code", "mean"),
                                                ("paper", "median"), ("code", "mean+2std")])
def test_product_of_one_minus_beta_equals_the_target(seed, formula, statistic):
    rng = np.random.default_rng(seed)
    motions = random_motions(seed, count=int(rng.integers(12, 40)), length=int(rng.integers(3, 12)),
                             scale=float(rng.uniform(0.05, 1.0)))
    rank = int(rng.integers(1, 6))
    steps = int(rng.choice([10, 100, 1000]))
    result = sch.tune(motions, rank=rank, formula=formula, statistic=statistic, steps=steps, lower_beta0=True)
    betas = result.schedule.betas
    target = sch.target_alpha_bar(result.distance, formula)
    assert abs(np.prod(1.0 - betas[1:]) - target) <= 1e-10
    assert result.schedule.alpha_bar_N == pytest.approx(target, abs=1e-12)
    # Linear in n, increasing, inside (0, 1), and betas[0] the clean-motion placeholder.
    n = np.arange(1, steps + 1)
    np.testing.assert_allclose(betas[1:], result.schedule.beta0 + result.schedule.gamma * n, rtol=1e-14)
    assert betas[0] == 0.0 and np.all(np.diff(betas[1:]) >= 0)
    assert np.all(betas[1:] > 0) and np.all(betas[1:] < 1)


def test_solver_hand_cases():
    # N = 1: beta_1 = beta_0 + gamma = 1 - target.
    assert sch.solve_gamma(0.7, steps=1, beta0=0.1) == pytest.approx(0.2, rel=1e-15)
    # N = 2, beta_0 = 0: (1 - g)(1 - 2g) = a  ->  g = (3 - sqrt(1 + 8a)) / 4.
    for a in (0.2, 0.5, 0.9):
        assert sch.solve_gamma(a, steps=2, beta0=0.0) == pytest.approx((3 - math.sqrt(1 + 8 * a)) / 4, rel=1e-14)


def test_solver_is_at_machine_precision():
    target, steps, beta0 = 0.848, 1000, 1e-5
    gamma = sch.solve_gamma(target, steps, beta0)
    log_target = math.log(target)

    def residual(g):
        return math.fsum(math.log1p(-(beta0 + g * n)) for n in range(1, steps + 1)) - log_target

    # The neighbouring doubles do no better than the root found (up to summation rounding).
    assert abs(residual(gamma)) <= 1e-13
    assert abs(residual(gamma)) <= min(abs(residual(np.nextafter(gamma, 0))), abs(residual(np.nextafter(gamma, 1)))) + 1e-13


def test_unreachable_target_raises_or_lowers_beta0_explicitly():
    steps, beta0 = 1000, 1e-5
    target = 0.9999  # (1 - 1e-5)^1000 = 0.990 < 0.9999: even constant betas add too much noise
    assert sch.max_reachable_alpha_bar(steps, beta0) < target
    with pytest.raises(ValueError, match="no linear schedule with beta_0 = 1e-05 and N = 1000 reaches"):
        sch.tuned_schedule(target, steps, beta0)
    lowered = sch.tuned_schedule(target, steps, beta0, lower_beta0=True)
    assert lowered.beta0_lowered and lowered.beta0_requested == beta0
    assert 0 < lowered.beta0 < beta0 and lowered.gamma > 0
    assert abs(np.prod(1 - lowered.betas[1:]) - target) <= 1e-10
    # A reachable target leaves beta_0 alone even when lowering is allowed.
    kept = sch.tuned_schedule(0.9, steps, beta0, lower_beta0=True)
    assert not kept.beta0_lowered and kept.beta0 == beta0


@pytest.mark.parametrize("target", [0.0, 1.0, -0.1, 1.5, float("nan")])
def test_invalid_targets_are_rejected(target):
    with pytest.raises(ValueError, match="must lie in \\(0, 1\\)"):
        sch.solve_gamma(target)


def test_lowering_never_hides_an_invalid_beta0_or_step_count():
    with pytest.raises(ValueError, match="beta0 must lie in"):
        sch.tuned_schedule(0.5, 10, 1.5, lower_beta0=True)
    with pytest.raises(ValueError, match="steps must be an integer"):
        sch.tuned_schedule(0.5, 0, 1e-5, lower_beta0=True)


def test_zero_distance_is_reported_as_duplicates():
    with pytest.raises(ValueError, match="duplicate motions"):
        sch.tuned_schedule(sch.target_alpha_bar(0.0))


# --- DDPM quantities ------------------------------------------------------------------------------


def test_ddpm_quantities_follow_ho_et_al():
    schedule = sch.tuned_schedule(0.6, steps=50)
    b = schedule.betas
    abar = np.cumprod(1 - b)
    np.testing.assert_allclose(schedule.alpha_bars, abar, rtol=1e-13)
    for n in range(2, 51):
        expected = b[n] * (1 - abar[n - 1]) / (1 - abar[n])
        assert schedule.posterior_variances[n] == pytest.approx(expected, rel=1e-10)
        assert schedule.eps_coefs[n] == pytest.approx(b[n] / math.sqrt(1 - abar[n]), rel=1e-12)
    assert schedule.posterior_variances[1] == 0.0 and schedule.posterior_variances[0] == 0.0
    assert schedule.alpha_bars[0] == 1.0 and schedule.sqrt_recip_alphas[0] == 1.0


def test_ddpm_schedule_rejects_bad_betas():
    with pytest.raises(ValueError, match="betas\\[0\\] stands for the clean motion"):
        sch.ddpm_schedule(np.array([0.1, 0.2]))
    with pytest.raises(ValueError, match="betas\\[2\\] = 1.0"):
        sch.ddpm_schedule(np.array([0.0, 0.2, 1.0]))


# --- traditional schedules against diffusers ------------------------------------------------------


def _diffusers_scheduler(kind, steps, make_float64=None):
    from diffusers import DDPMScheduler

    config = dict(num_train_timesteps=steps, beta_start=1e-4, beta_end=0.02,
                  beta_schedule="linear" if kind == "linear" else "squaredcos_cap_v2")
    return DDPMScheduler(**config) if make_float64 is None else make_float64(DDPMScheduler, **config)


def _diffusers_variances(scheduler, steps):
    # diffusers' "fixed_small" variance of timestep t = our posterior variance of step n = t + 1,
    # clamped by diffusers to >= 1e-20 (our step 1 is exactly 0).
    return np.array([float(scheduler._get_variance(t, variance_type="fixed_small")) for t in range(steps)])


@pytest.mark.parametrize("kind", ["linear", "cosine"])
def test_traditional_schedules_equal_diffusers_in_double(kind, float64_diffusers):
    steps = 1000
    ours = sch.linear_schedule(steps) if kind == "linear" else sch.cosine_schedule(steps)
    scheduler = _diffusers_scheduler(kind, steps, float64_diffusers)
    np.testing.assert_allclose(ours.betas[1:], scheduler.betas.numpy(), rtol=1e-12, atol=0)
    np.testing.assert_allclose(ours.alphas[1:], scheduler.alphas.numpy(), rtol=1e-12, atol=0)
    np.testing.assert_allclose(ours.alpha_bars[1:], scheduler.alphas_cumprod.numpy(), rtol=1e-12, atol=1e-300)
    variances = _diffusers_variances(scheduler, steps)
    np.testing.assert_allclose(ours.posterior_variances[2:], variances[1:], rtol=1e-12, atol=0)
    assert ours.posterior_variances[1] == 0.0 and variances[0] == pytest.approx(1e-20)


@pytest.mark.parametrize("kind", ["linear", "cosine"])
def test_traditional_schedules_equal_stock_diffusers_to_float32_precision(kind):
    # Stock diffusers computes in float32: betas agree to float32 rounding, alpha_bars to accumulated
    # float32 rounding over 1000 products.
    steps = 1000
    ours = sch.linear_schedule(steps) if kind == "linear" else sch.cosine_schedule(steps)
    scheduler = _diffusers_scheduler(kind, steps)
    assert scheduler.betas.dtype == torch.float32
    np.testing.assert_allclose(ours.betas[1:], scheduler.betas.double().numpy(), rtol=2.4e-7, atol=0)
    np.testing.assert_allclose(ours.alpha_bars[1:], scheduler.alphas_cumprod.double().numpy(), rtol=1e-4, atol=1e-9)


def test_traditional_schedules_end_near_pure_noise():
    assert sch.linear_schedule().alpha_bar_N < 1e-4
    assert sch.cosine_schedule().alpha_bar_N < 1e-6


# --- normaliser and CLI ---------------------------------------------------------------------------


def test_normaliser_maps_train_range_to_minus_one_one():
    motions = random_motions(seed=2, count=10) * 50 + 3
    motions[:, :, 9] = 0.25  # a constant dimension
    normaliser = sch.Normaliser.from_motions(motions)
    x = normaliser.normalise(motions)
    np.testing.assert_allclose(x[:, :, :9].min(axis=(0, 1)), -1, atol=1e-15)
    np.testing.assert_allclose(x[:, :, :9].max(axis=(0, 1)), 1, atol=1e-15)
    assert np.all(x[:, :, 9] == 0.0)
    np.testing.assert_allclose(normaliser.denormalise(x), motions, rtol=1e-13, atol=1e-13)


def write_dataset(path, motions):
    with h5py.File(path, "w") as f:
        f.attrs["schema_version"] = 1
        f.attrs["task"] = "synthetic"
        f.attrs["motion_length"] = motions.shape[1]
        f.create_dataset("train/motion", data=motions.astype(np.float32))
        f.create_dataset("test/motion", data=motions[:3].astype(np.float32))


def test_cli_prints_the_schedule_of_a_dataset(tmp_path, capsys):
    rng = np.random.default_rng(9)
    raw = np.concatenate([rng.uniform(0, 128, (25, 6, 2)), rng.uniform(0.5, 1.5, (25, 6, 1)),
                          rng.uniform(-1, 1, (25, 6, 6)), rng.uniform(0, 1, (25, 6, 1))], axis=2)
    path = tmp_path / "synthetic.h5"
    write_dataset(path, raw)
    assert cli.main(["schedule", str(path), "--rank", "2", "--formula", "code", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    stored = raw.astype(np.float32).astype(np.float64)
    expected = sch.tune(sch.Normaliser.from_motions(stored).normalise(stored), rank=2, formula="code")
    assert report["alpha_bar_N"] == pytest.approx(expected.schedule.alpha_bar_N, rel=1e-14)
    assert report["beta_N"] == pytest.approx(expected.schedule.betas[-1], rel=1e-14)
    assert report["motions"] == 25 and report["rank"] == 2 and not report["beta0_lowered"]
    assert cli.main(["schedule", str(path)]) == 0
    text = capsys.readouterr().out
    for label in ("alpha_bar_N", "beta_1", "beta_N", "per-motion max of D_0"):
        assert label in text


def test_cli_reports_unreachable_targets_and_lowering(tmp_path, capsys):
    raw = np.zeros((5, 4, 10))
    raw[:, :, 0] = np.linspace(0, 1, 5)[:, None] * 1e-3
    raw[0, 0, :] = 1.0  # spread the range so that neighbours are very close in normalised units
    raw[1, 0, :] = -1.0
    path = tmp_path / "tight.h5"
    write_dataset(path, raw)
    assert cli.main(["schedule", str(path), "--diffusion-steps", "1000", "--beta0", "0.01"]) == 2
    assert "no linear schedule" in capsys.readouterr().err
    assert cli.main(["schedule", str(path), "--diffusion-steps", "1000", "--beta0", "0.01", "--lower-beta0"]) == 0
    assert "lowered to" in capsys.readouterr().out


def test_cli_names_a_missing_dataset(tmp_path, capsys):
    assert cli.main(["schedule", str(tmp_path / "missing.h5")]) == 2
    assert "missing.h5" in capsys.readouterr().err
