"""DDPM noise schedules: R2-Diff's schedule tuned to nearest-neighbour distances, and the traditional ones.

Conventions (docs/schedule.md has the equations):

* Steps are indexed n = 0..N. Every per-step array has length N + 1 and index 0 stands for the clean
  motion: ``betas[0] = 0`` and ``alpha_bars[0] = 1`` (the authors' indexing, ``[0] + linspace(...)``).
  ``betas[0]`` is a placeholder, not the paper's parameter beta_0 of ``beta_n = beta_0 + gamma * n``.
  diffusers' timestep t = 0..N-1 is our n = t + 1.
* Motions are (J, T, 10) arrays with per-state [u, v, z, r6d(6), g], normalised per dimension to
  [-1, 1] with the train split's min/max (:class:`Normaliser`) before any distance is taken.
* Everything is float64.

The same algorithms live in C++ in include/r2diff/schedule.hpp; tests/python/test_schedule_engine.py
holds the two equal.
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass

import numpy as np

from r2diff.motion_state import ROT, ROTATION_COLUMNS, ROTATION_CONVENTIONS, STATE_DIM, rot6d_transposed

POSITION_DIMS = (0, 1, 2)  # u, v, z
UV_DIMS = (0, 1)
Z_DIM = 2
ROTATION_DIMS = (3, 4, 5, 6, 7, 8)  # 6-D rotation
GRASP_DIM = 9

FORMULAS = ("paper", "code")
STATISTICS = ("max", "mean", "median", "mean+2std")

# Defaults: the paper's weights; beta_0 and sigma as the authors' configuration (START 1e-5, SIGMA 2.0).
DEFAULT_W_ROT = 0.01
DEFAULT_W_GRASP = 0.0
DEFAULT_STEPS = 1000
DEFAULT_BETA0 = 1e-5
DEFAULT_SIGMA = 2.0


# --------------------------------------------------------------------------------------------------
# The normaliser convention
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Normaliser:
    """Per-dimension affine map to [-1, 1]: ``x_norm = 2 * (x - min) / (max - min) - 1``.

    A dimension whose min equals its max carries no information; it maps to 0 and back to min.
    With ``rotation_6d = "rows"`` (a network trained on the authors' convention, motion_state.py) the
    dataset's column 6-D rotation is turned into rows before the map and back after the inverse, so the
    dataset side always speaks columns.
    """

    minimum: np.ndarray  # (D,) float64
    maximum: np.ndarray  # (D,) float64
    rotation_6d: str = ROTATION_COLUMNS

    def __post_init__(self) -> None:
        if self.rotation_6d not in ROTATION_CONVENTIONS:
            raise ValueError(f"normaliser: rotation_6d must be one of {ROTATION_CONVENTIONS}, got {self.rotation_6d!r}")

    def _rotation_swapped(self, x: np.ndarray) -> np.ndarray:
        if self.rotation_6d == ROTATION_COLUMNS:
            return x
        x = x.copy()
        x[..., ROT] = rot6d_transposed(x[..., ROT])
        return x

    @classmethod
    def from_motions(cls, motions: np.ndarray) -> "Normaliser":
        """Min/max over episodes and timesteps of (E, T, D) motions (the train split)."""
        motions = np.asarray(motions, dtype=np.float64)
        if motions.ndim != 3 or motions.shape[0] == 0 or motions.shape[1] == 0:
            raise ValueError(f"motions must be a non-empty (E, T, D) array, got shape {motions.shape}")
        if not np.all(np.isfinite(motions)):
            raise ValueError("motions contain NaN or infinite values")
        return cls(motions.min(axis=(0, 1)), motions.max(axis=(0, 1)))

    def _range(self) -> np.ndarray:
        return self.maximum - self.minimum

    def normalise(self, x: np.ndarray) -> np.ndarray:
        x = np.asarray(x, dtype=np.float64)
        span = self._range()
        safe = np.where(span > 0, span, 1.0)
        x = self._rotation_swapped(x)
        return np.where(span > 0, 2.0 * (x - self.minimum) / safe - 1.0, 0.0)

    def denormalise(self, x: np.ndarray) -> np.ndarray:
        x = np.asarray(x, dtype=np.float64)
        return self._rotation_swapped((x + 1.0) * 0.5 * self._range() + self.minimum)


# --------------------------------------------------------------------------------------------------
# Nearest-neighbour statistics
# --------------------------------------------------------------------------------------------------


def dimension_weights(w_rot: float = DEFAULT_W_ROT, w_grasp: float = DEFAULT_W_GRASP) -> np.ndarray:
    """The paper's D_0 weights per state dimension: position 1, rotation w_r, grasp w_g."""
    if not (math.isfinite(w_rot) and w_rot >= 0 and math.isfinite(w_grasp) and w_grasp >= 0):
        raise ValueError(f"weights must be finite and >= 0, got w_rot={w_rot}, w_grasp={w_grasp}")
    weights = np.ones(STATE_DIM)
    weights[list(ROTATION_DIMS)] = w_rot
    weights[GRASP_DIM] = w_grasp
    return weights


def _check_motions(motions: np.ndarray, rank: int) -> np.ndarray:
    motions = np.ascontiguousarray(motions, dtype=np.float64)
    if motions.ndim != 3 or motions.shape[2] != STATE_DIM or motions.shape[1] == 0:
        raise ValueError(f"motions must be (J, T, {STATE_DIM}) with T >= 1, got shape {motions.shape}")
    if not np.all(np.isfinite(motions)):
        raise ValueError("motions contain NaN or infinite values")
    if not isinstance(rank, (int, np.integer)) or rank < 1:
        raise ValueError(f"rank must be an integer >= 1, got {rank!r}")
    if motions.shape[0] < rank + 1:
        raise ValueError(f"rank {rank} needs at least {rank + 1} motions, got {motions.shape[0]}")
    return motions


def pairwise_distances(motions: np.ndarray, weights: np.ndarray, progress: bool = False) -> np.ndarray:
    """(J, J) matrix of sum over t, d of weights[d] * (m_i[t, d] - m_j[t, d])^2, the squared argument
    of the paper's Eq. (motion retrieval). Computed from the differences, not from a Gram matrix, so
    that near-ties are ranked the same way as the C++ engine ranks them."""
    count = motions.shape[0]
    flat = motions.reshape(count, -1)
    flat_weights = np.tile(weights, motions.shape[1])
    # Rows per chunk: keep the (rows, J, T*D) difference block near 32 MB.
    rows = max(1, int(4_000_000 // max(1, flat.size)))
    out = np.empty((count, count))
    starts = range(0, count, rows)
    if progress:
        from tqdm import tqdm

        starts = tqdm(starts, desc="neighbour distances", unit="chunk", file=sys.stderr)
    for start in starts:
        block = flat[start : start + rows, None, :] - flat[None, :, :]
        out[start : start + rows] = np.einsum("ijf,ijf,f->ij", block, block, flat_weights)
    return out


@dataclass(frozen=True)
class NeighbourStats:
    """Each motion's rank-k nearest neighbour among the others, and the per-motion maxima the target
    formulas take their statistic over (all squared differences of normalised motions)."""

    rank: int
    w_rot: float
    w_grasp: float
    neighbour: np.ndarray  # (J,) int64: index of the k-th nearest other motion
    distance: np.ndarray  # (J,) weighted squared distance to it
    max_weighted: np.ndarray  # (J,) max over t, d of weights[d] * diff^2 (the paper's max of D_0)
    max_uv: np.ndarray  # (J,) max over t and u, v of diff^2 (the authors' code)
    max_z: np.ndarray  # (J,) max over t of diff_z^2 (the authors' code)


def nearest_neighbours(
    motions: np.ndarray,
    rank: int = 1,
    w_rot: float = DEFAULT_W_ROT,
    w_grasp: float = DEFAULT_W_GRASP,
    progress: bool = False,
) -> NeighbourStats:
    """Rank-k nearest neighbour of every motion among the others (never itself).

    ``motions`` are (J, T, 10) and already normalised. Ties in distance go to the lower index.
    """
    motions = _check_motions(motions, rank)
    weights = dimension_weights(w_rot, w_grasp)
    distances = pairwise_distances(motions, weights, progress)
    count = motions.shape[0]
    distances[np.arange(count), np.arange(count)] = np.inf  # a motion is not its own neighbour
    order = np.argsort(distances, axis=1, kind="stable")
    neighbour = order[:, rank - 1].astype(np.int64)
    diff_sq = (motions - motions[neighbour]) ** 2
    return NeighbourStats(
        rank=int(rank),
        w_rot=float(w_rot),
        w_grasp=float(w_grasp),
        neighbour=neighbour,
        distance=distances[np.arange(count), neighbour],
        max_weighted=(diff_sq * weights).max(axis=(1, 2)),
        max_uv=diff_sq[:, :, list(UV_DIMS)].max(axis=(1, 2)),
        max_z=diff_sq[:, :, Z_DIM].max(axis=1),
    )


def statistic_values(stats: NeighbourStats, formula: str = "paper") -> np.ndarray:
    """The list a target statistic is taken over: the paper's per-motion max of D_0 (J values), or the
    authors' code's per-motion max over u, v followed by per-motion max over z (2J values)."""
    if formula == "paper":
        return stats.max_weighted
    if formula == "code":
        return np.concatenate([stats.max_uv, stats.max_z])
    raise ValueError(f"formula must be one of {FORMULAS}, got {formula!r}")


def reduce_statistic(values: np.ndarray, statistic: str = "max") -> float:
    """max, mean, median (mean of the two middle values when even) or mean + 2 * sample std (ddof 1)."""
    values = np.asarray(values, dtype=np.float64)
    if values.size == 0:
        raise ValueError("no values to take a statistic over")
    if statistic == "max":
        return float(values.max())
    if statistic == "mean":
        return float(values.mean())
    if statistic == "median":
        return float(np.median(values))
    if statistic == "mean+2std":
        if values.size < 2:
            raise ValueError("mean+2std needs at least two values")
        return float(values.mean() + 2.0 * values.std(ddof=1))
    raise ValueError(f"statistic must be one of {STATISTICS}, got {statistic!r}")


def target_alpha_bar(distance: float, formula: str = "paper", sigma: float = DEFAULT_SIGMA) -> float:
    """alpha_bar_N from the target distance D: paper 1 / (1 + D); authors' code sigma^2 / (sigma^2 + D)."""
    if not (math.isfinite(distance) and distance >= 0):
        raise ValueError(f"target distance must be finite and >= 0, got {distance}")
    if formula == "paper":
        return 1.0 / (1.0 + distance)
    if formula == "code":
        if not (math.isfinite(sigma) and sigma > 0):
            raise ValueError(f"sigma must be finite and > 0, got {sigma}")
        return sigma * sigma / (sigma * sigma + distance)
    raise ValueError(f"formula must be one of {FORMULAS}, got {formula!r}")


# --------------------------------------------------------------------------------------------------
# Schedules
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Schedule:
    """A DDPM schedule and the quantities the forward noising and the ancestral step use.

    Arrays are float64 of length N + 1, index n = 0..N, index 0 the clean motion (see module doc).
    Noising to step n: ``m_n = sqrt_alpha_bars[n] * m_0 + sqrt_one_minus_alpha_bars[n] * eps``.
    Ancestral step n -> n-1:
    ``m_{n-1} = sqrt_recip_alphas[n] * (m_n - eps_coefs[n] * eps_theta) + sqrt(posterior_variances[n]) * z``.
    """

    kind: str  # "tuned", "linear" or "cosine"
    betas: np.ndarray
    alphas: np.ndarray
    alpha_bars: np.ndarray
    posterior_variances: np.ndarray  # beta_tilde_n = beta_n (1 - alpha_bar_{n-1}) / (1 - alpha_bar_n); 0 at n = 0, 1
    sqrt_alpha_bars: np.ndarray
    sqrt_one_minus_alpha_bars: np.ndarray
    sqrt_recip_alphas: np.ndarray
    eps_coefs: np.ndarray  # beta_n / sqrt(1 - alpha_bar_n); 0 at n = 0
    # Only for kind == "tuned": beta_n = beta0 + gamma * n; beta0_requested differs when it was lowered.
    beta0: float | None = None
    gamma: float | None = None
    beta0_requested: float | None = None
    target_alpha_bar: float | None = None

    @property
    def steps(self) -> int:
        return len(self.betas) - 1

    @property
    def alpha_bar_N(self) -> float:
        return float(self.alpha_bars[-1])

    @property
    def beta0_lowered(self) -> bool:
        return self.beta0 is not None and self.beta0 != self.beta0_requested


def ddpm_schedule(betas: np.ndarray, kind: str = "custom", **solver: float) -> Schedule:
    """Derive every DDPM quantity from ``betas`` (length N + 1, betas[0] = 0, 0 < betas[n] < 1)."""
    betas = np.array(betas, dtype=np.float64)
    if betas.ndim != 1 or betas.size < 2:
        raise ValueError(f"betas must be a 1-D array of length N + 1 >= 2, got shape {betas.shape}")
    if betas[0] != 0.0:
        raise ValueError(f"betas[0] stands for the clean motion and must be 0, got {betas[0]}")
    inner = betas[1:]
    if not np.all(np.isfinite(inner)) or np.any(inner <= 0) or np.any(inner >= 1):
        bad = int(np.argmax(~(np.isfinite(inner) & (inner > 0) & (inner < 1)))) + 1
        raise ValueError(f"betas[1:] must lie in (0, 1); betas[{bad}] = {betas[bad]}")
    alphas = 1.0 - betas
    alpha_bars = np.exp(np.cumsum(np.log1p(-betas)))
    one_minus = -np.expm1(np.cumsum(np.log1p(-betas)))  # 1 - alpha_bar without cancellation
    posterior = np.zeros_like(betas)
    posterior[1:] = betas[1:] * one_minus[:-1] / one_minus[1:]
    eps_coefs = np.zeros_like(betas)
    eps_coefs[1:] = betas[1:] / np.sqrt(one_minus[1:])
    return Schedule(
        kind=kind,
        betas=betas,
        alphas=alphas,
        alpha_bars=alpha_bars,
        posterior_variances=posterior,
        sqrt_alpha_bars=np.sqrt(alpha_bars),
        sqrt_one_minus_alpha_bars=np.sqrt(one_minus),
        sqrt_recip_alphas=1.0 / np.sqrt(alphas),
        eps_coefs=eps_coefs,
        **solver,
    )


def _log_alpha_bar_linear(beta0: float, gamma: float, steps: int) -> float:
    """log prod_{n=1}^{N} (1 - beta0 - gamma n), summed in n order (as the C++ solver does)."""
    total = 0.0
    for n in range(1, steps + 1):
        total += math.log1p(-(beta0 + gamma * n))
    return total


def _check_solver_inputs(target: float, steps: int, beta0: float) -> None:
    if not isinstance(steps, (int, np.integer)) or steps < 1:
        raise ValueError(f"steps must be an integer >= 1, got {steps!r}")
    if not (math.isfinite(beta0) and 0.0 <= beta0 < 1.0):
        raise ValueError(f"beta0 must lie in [0, 1), got {beta0}")
    if not (math.isfinite(target) and 0.0 < target < 1.0):
        raise ValueError(
            f"target alpha_bar_N must lie in (0, 1), got {target}"
            + (" (zero nearest-neighbour distance: duplicate motions?)" if target == 1.0 else "")
        )


def max_reachable_alpha_bar(steps: int, beta0: float) -> float:
    """The largest alpha_bar_N a non-decreasing linear schedule from beta0 reaches (gamma = 0)."""
    return math.exp(steps * math.log1p(-beta0))


def solve_gamma(target: float, steps: int = DEFAULT_STEPS, beta0: float = DEFAULT_BETA0) -> float:
    """gamma >= 0 with prod_{n=1}^{N} (1 - beta0 - gamma n) = target, by bisection to machine precision.

    The log-product is strictly decreasing in gamma on [0, (1 - beta0) / N), from N log(1 - beta0) to
    -inf, so the root is bracketed whenever target <= (1 - beta0)^N. Raises ValueError otherwise.
    """
    _check_solver_inputs(target, steps, beta0)
    log_target = math.log(target)
    at_zero = steps * math.log1p(-beta0)
    if at_zero < log_target:
        raise ValueError(
            f"no linear schedule with beta_0 = {beta0:g} and N = {steps} reaches alpha_bar_N = {target:.12g}: "
            f"even constant betas give {math.exp(at_zero):.12g}; lower beta_0 below "
            f"{-math.expm1(log_target / steps):.6g} (option lower_beta0 / --lower-beta0) or use fewer steps"
        )
    if at_zero == log_target:
        return 0.0
    lo, hi = 0.0, (1.0 - beta0) / steps  # f(lo) >= 0 > f(hi) = -inf
    while True:
        mid = lo + 0.5 * (hi - lo)
        if mid <= lo or mid >= hi:
            break
        value = _log_alpha_bar_linear(beta0, mid, steps) - log_target
        if value == 0.0:
            return mid
        if value > 0.0:
            lo = mid
        else:
            hi = mid
    # Two adjacent doubles bracket the root: keep the closer one.
    f_lo = abs(_log_alpha_bar_linear(beta0, lo, steps) - log_target)
    f_hi = abs(_log_alpha_bar_linear(beta0, hi, steps) - log_target)
    return lo if f_lo <= f_hi else hi


def lowered_beta0(target: float, steps: int) -> float:
    """The beta_0 used when the requested one cannot reach ``target``: half the constant beta that
    reaches it exactly, so that gamma > 0 and the schedule still increases."""
    return -0.5 * math.expm1(math.log(target) / steps)


def tuned_schedule(
    target: float, steps: int = DEFAULT_STEPS, beta0: float = DEFAULT_BETA0, lower_beta0: bool = False
) -> Schedule:
    """The R2-Diff schedule: beta_n = beta0 + gamma n with prod (1 - beta_n) = target.

    If no gamma >= 0 reaches the target from ``beta0`` (the neighbours are so close that constant betas
    already add too much noise), raise ValueError, or with ``lower_beta0`` use :func:`lowered_beta0`
    (the result's ``beta0_lowered`` is then true and ``beta0_requested`` keeps the asked value).
    """
    _check_solver_inputs(target, steps, beta0)
    requested = beta0
    if lower_beta0 and max_reachable_alpha_bar(steps, beta0) < target:
        beta0 = lowered_beta0(target, steps)
    gamma = solve_gamma(target, steps, beta0)
    betas = np.zeros(steps + 1)
    betas[1:] = beta0 + gamma * np.arange(1, steps + 1, dtype=np.float64)
    return ddpm_schedule(
        betas, "tuned", beta0=float(beta0), gamma=float(gamma), beta0_requested=float(requested),
        target_alpha_bar=float(target),
    )


def linear_schedule(steps: int = DEFAULT_STEPS, beta_start: float = 1e-4, beta_end: float = 0.02) -> Schedule:
    """Ho et al. / Diffusion Policy: betas linear from beta_start (n = 1) to beta_end (n = N)."""
    if not isinstance(steps, (int, np.integer)) or steps < 1:
        raise ValueError(f"steps must be an integer >= 1, got {steps!r}")
    betas = np.zeros(steps + 1)
    betas[1:] = np.linspace(beta_start, beta_end, steps, dtype=np.float64)
    return ddpm_schedule(betas, "linear")


def cosine_schedule(steps: int = DEFAULT_STEPS, max_beta: float = 0.999) -> Schedule:
    """squaredcos_cap_v2 (Nichol & Dhariwal, as diffusers and Diffusion Policy): alpha_bar(t) =
    cos^2((t + 0.008) / 1.008 * pi / 2), beta_n = min(1 - alpha_bar(n/N) / alpha_bar((n-1)/N), max_beta)."""
    if not isinstance(steps, (int, np.integer)) or steps < 1:
        raise ValueError(f"steps must be an integer >= 1, got {steps!r}")

    def alpha_bar(t: float) -> float:
        return math.cos((t + 0.008) / 1.008 * math.pi / 2) ** 2

    betas = np.zeros(steps + 1)
    for n in range(1, steps + 1):
        betas[n] = min(1 - alpha_bar(n / steps) / alpha_bar((n - 1) / steps), max_beta)
    return ddpm_schedule(betas, "cosine")


# --------------------------------------------------------------------------------------------------
# Dataset entry point and CLI
# --------------------------------------------------------------------------------------------------


def load_train_motions(path: str) -> np.ndarray:
    """The train split's motions (E, T, 10) as float64, from a dataset HDF5 file."""
    from r2diff.data.storage import open_dataset

    with open_dataset(path, needs=("motion",)) as f:
        motions = np.asarray(f["train/motion"][...], dtype=np.float64)
    if motions.ndim != 3 or motions.shape[2] != STATE_DIM:
        raise ValueError(f"{path}: /train/motion must be (E, T, {STATE_DIM}), got {motions.shape}")
    return motions


@dataclass(frozen=True)
class TuningResult:
    stats: NeighbourStats
    formula: str
    statistic: str
    sigma: float
    distance: float  # the target distance D
    schedule: Schedule


def tune(
    normalised_motions: np.ndarray,
    rank: int = 1,
    w_rot: float = DEFAULT_W_ROT,
    w_grasp: float = DEFAULT_W_GRASP,
    formula: str = "paper",
    statistic: str = "max",
    sigma: float = DEFAULT_SIGMA,
    steps: int = DEFAULT_STEPS,
    beta0: float = DEFAULT_BETA0,
    lower_beta0: bool = False,
    progress: bool = False,
) -> TuningResult:
    """Nearest neighbours -> target distance -> alpha_bar_N -> tuned schedule, in one call."""
    stats = nearest_neighbours(normalised_motions, rank, w_rot, w_grasp, progress)
    distance = reduce_statistic(statistic_values(stats, formula), statistic)
    target = target_alpha_bar(distance, formula, sigma)
    schedule = tuned_schedule(target, steps, beta0, lower_beta0)
    return TuningResult(stats, formula, statistic, float(sigma), distance, schedule)
