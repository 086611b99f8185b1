"""The C++ schedule (include/r2diff/schedule.hpp, through the bindings) equals python/r2diff/schedule.py."""

import numpy as np
import pytest

from r2diff import _engine
from r2diff import schedule as sch

DDPM_FIELDS = ("betas", "alpha_bars")


def engine_statistic(name: str):
    """The bindings' enum value of a statistic name of r2diff.schedule ("mean+2std" -> mean_plus_2std)."""
    return getattr(_engine.TargetStatistic, name.replace("+2std", "_plus_2std"))


def assert_ddpm_equal(cpp, py_schedule, tol=1e-10):
    for field in DDPM_FIELDS:
        np.testing.assert_allclose(cpp[field], getattr(py_schedule, field), rtol=tol, atol=1e-300, err_msg=field)
    np.testing.assert_allclose(cpp["one_minus_alpha_bars"], py_schedule.sqrt_one_minus_alpha_bars ** 2, rtol=tol, atol=1e-300)


def random_motion_set(seed):
    rng = np.random.default_rng(seed)
    count, length = int(rng.integers(12, 60)), int(rng.integers(2, 20))
    scale = float(rng.uniform(0.02, 0.6))
    centres = rng.uniform(-0.5, 0.5, (4, 1, sch.STATE_DIM))  # clustered, as demonstrations are
    motions = centres[rng.integers(0, 4, count)] + rng.normal(0, scale, (count, length, sch.STATE_DIM))
    return np.clip(motions, -1, 1)


@pytest.mark.parametrize("seed", range(8))
def test_neighbours_equal(seed):
    motions = random_motion_set(seed)
    rank = 1 + seed % 5
    w_rot, w_grasp = (0.01, 0.0) if seed % 2 == 0 else (0.3, 0.5)
    cpp = _engine.schedule_nearest_neighbours(motions, rank, w_rot, w_grasp)
    ours = sch.nearest_neighbours(motions, rank, w_rot, w_grasp)
    np.testing.assert_array_equal(cpp["neighbour"], ours.neighbour)
    for field in ("distance", "max_weighted", "max_uv", "max_z"):
        np.testing.assert_allclose(cpp[field], getattr(ours, field), rtol=1e-10, atol=1e-300, err_msg=field)


@pytest.mark.parametrize("seed", range(8))
@pytest.mark.parametrize("formula", sch.FORMULAS)
@pytest.mark.parametrize("statistic", sch.STATISTICS)
def test_tuned_schedules_equal(seed, formula, statistic):
    motions = random_motion_set(seed)
    rank = 1 + seed % 3
    steps = (10, 100, 1000)[seed % 3]
    ours = sch.tune(motions, rank=rank, formula=formula, statistic=statistic, steps=steps, lower_beta0=True)
    target = _engine.schedule_target(motions, rank, 0.01, 0.0, getattr(_engine.TargetFormula, formula),
                                     engine_statistic(statistic), 2.0)
    assert target["distance"] == pytest.approx(ours.distance, rel=1e-10, abs=1e-300)
    assert target["alpha_bar_N"] == pytest.approx(ours.schedule.target_alpha_bar, rel=1e-10)
    cpp = _engine.schedule_tuned(target["alpha_bar_N"], steps, sch.DEFAULT_BETA0, True)
    assert cpp["gamma"] == pytest.approx(ours.schedule.gamma, rel=1e-10)
    assert cpp["beta0"] == pytest.approx(ours.schedule.beta0, rel=1e-12)
    assert cpp["beta0_lowered"] == ours.schedule.beta0_lowered
    assert_ddpm_equal(cpp, ours.schedule)


@pytest.mark.parametrize("target", [0.999, 0.973, 0.848, 0.5, 0.05, 1e-4])
@pytest.mark.parametrize("steps", [1, 2, 50, 1000, 4000])
def test_solver_equal(target, steps):
    beta0 = 1e-5
    if sch.max_reachable_alpha_bar(steps, beta0) < target:
        with pytest.raises(RuntimeError, match="no linear schedule"):
            _engine.schedule_solve_gamma(target, steps, beta0)
        with pytest.raises(ValueError, match="no linear schedule"):
            sch.solve_gamma(target, steps, beta0)
        return
    assert _engine.schedule_solve_gamma(target, steps, beta0) == pytest.approx(
        sch.solve_gamma(target, steps, beta0), rel=1e-10)


def test_traditional_schedules_equal():
    assert_ddpm_equal(_engine.schedule_ddpm(_engine.schedule_linear_betas(1000)), sch.linear_schedule(1000), 1e-13)
    assert_ddpm_equal(_engine.schedule_ddpm(_engine.schedule_cosine_betas(1000)), sch.cosine_schedule(1000), 1e-13)


@pytest.mark.parametrize("statistic", sch.STATISTICS)
@pytest.mark.parametrize("size", [2, 7, 40])
def test_statistics_equal(statistic, size):
    values = np.random.default_rng(size).exponential(size=size)
    assert _engine.schedule_reduce_statistic(values, engine_statistic(statistic)) == pytest.approx(
        sch.reduce_statistic(values, statistic), rel=1e-12)


def test_cpp_errors_name_the_problem():
    with pytest.raises(RuntimeError, match=r"motions must be \(J, T, 10\)"):
        _engine.schedule_nearest_neighbours(np.zeros((4, 3, 9)))
    with pytest.raises(RuntimeError, match="rank 4 needs at least 5 motions"):
        _engine.schedule_nearest_neighbours(np.zeros((4, 3, 10)), 4)
    with pytest.raises(RuntimeError, match="betas\\[0\\] stands for the clean motion"):
        _engine.schedule_ddpm(np.array([0.5, 0.1]))
    with pytest.raises(TypeError):  # an option is one of the enum's values, never free text
        _engine.schedule_reduce_statistic(np.ones(3), "max")
    assert sorted(_engine.TargetStatistic.__members__) == sorted(s.replace("+2std", "_plus_2std") for s in sch.STATISTICS)
    assert sorted(_engine.TargetFormula.__members__) == sorted(sch.FORMULAS)
