"""The diffusion process, owned in one place: noising, training targets and the reverse step.

`Scheduler` is built from a DDPM schedule's betas (r2diff.schedule) and a prediction type, in the manner
of diffusers' schedulers, and is what the trainers, the PyTorch prediction and (in C++,
include/r2diff/scheduler.hpp) the engine use; no other code writes a noising or posterior formula.
Per-call factors are computed in float64 from alpha_bar and rounded once to the tensors' dtype, so that
the float32 engine follows the same order of operations. Steps are indexed n = 0..N, n = 0 the clean
motion (diffusers' timestep t is our n - 1).

Prediction types (diffusers' names), and the multiple of the noisy motion x_n the network adds to its
head's output (its residual):
- "epsilon": the noise (the paper's); residual x_n, as the authors' model.
- "sample": the clean motion x_0; residual x_n / sqrt(alpha_bar_n), the clean motion if x_n had no noise.
- "v_prediction": v = sqrt(alpha_bar_n) eps - sqrt(1 - alpha_bar_n) x_0; no residual.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from r2diff.schedule import Schedule

PREDICTION_TYPES = ("epsilon", "sample", "v_prediction")
SAMPLERS = ("ddpm", "ddim")


def check_prediction_type(kind: str) -> str:
    if kind not in PREDICTION_TYPES:
        raise ValueError(f"unknown prediction type {kind!r}; use one of {', '.join(PREDICTION_TYPES)}")
    return kind


def timesteps(n: int, kind: str = "ddpm", sampling_steps: int | None = None) -> list[int]:
    """The strictly decreasing steps a refinement from n visits, ending at 0: every step for DDPM;
    S + 1 evenly spaced (rounded half to even) for DDIM."""
    if n < 0:
        raise ValueError(f"start step n must be >= 0, got {n}")
    if kind == "ddpm":
        return list(range(n, -1, -1))
    if kind == "ddim":
        if sampling_steps is None or not 1 <= sampling_steps <= max(n, 1) or n == 0:
            raise ValueError(f"DDIM needs 1 <= S <= n, got S = {sampling_steps}, n = {n}")
        return [int(t) for t in np.round(np.linspace(n, 0, sampling_steps + 1)).astype(int)]
    raise ValueError(f"unknown sampler {kind!r}; use ddpm or ddim")


class Scheduler:
    def __init__(self, schedule: Schedule, prediction_type: str = "epsilon", dtype: torch.dtype = torch.float32,
                 clip_sample: float | None = None) -> None:
        self.schedule = schedule
        self.prediction_type = check_prediction_type(prediction_type)
        self.dtype = dtype
        self.clip_sample = clip_sample  # clamp the x_0 estimate to [-c, c] in step() (Diffusion Policy's)
        self.alpha_bars = np.asarray(schedule.alpha_bars, dtype=np.float64)
        self.one_minus_alpha_bars = -np.expm1(np.cumsum(np.log1p(-np.asarray(schedule.betas, dtype=np.float64))))

        def cast(values) -> torch.Tensor:
            return torch.from_numpy(np.asarray(values, dtype=np.float64)).to(dtype)

        # Named per-step factors, n = 0..N, rounded once.
        self.sqrt_alpha_bars = cast(np.sqrt(self.alpha_bars))
        self.sqrt_one_minus_alpha_bars = cast(np.sqrt(self.one_minus_alpha_bars))
        self.residual_scales = cast(self.residual_scale_table())

    @property
    def steps(self) -> int:
        return len(self.alpha_bars) - 1

    def check_step(self, n: int) -> None:
        if not 0 <= n <= self.steps:
            raise ValueError(f"noise step n = {n} outside 0..N = {self.steps}")

    def residual_scale_table(self) -> np.ndarray:
        """float64 (N + 1,): the multiple of x_n in the network's output for this prediction type."""
        if self.prediction_type == "epsilon":
            return np.ones_like(self.alpha_bars)
        if self.prediction_type == "sample":
            return 1.0 / np.sqrt(self.alpha_bars)
        return np.zeros_like(self.alpha_bars)

    def _factor(self, table: torch.Tensor, n, like: torch.Tensor) -> torch.Tensor:
        if isinstance(n, int):
            self.check_step(n)
            return table[n].to(like.dtype)
        return table.to(like.device)[n].to(like.dtype).reshape(-1, *([1] * (like.dim() - 1)))

    def add_noise(self, x0: torch.Tensor, z: torch.Tensor, n) -> torch.Tensor:
        """x_n = sqrt(alpha_bar_n) x_0 + sqrt(1 - alpha_bar_n) z; n an int or one step per motion."""
        return self._factor(self.sqrt_alpha_bars, n, x0) * x0 + self._factor(self.sqrt_one_minus_alpha_bars, n, x0) * z

    def target(self, x0: torch.Tensor, z: torch.Tensor, n) -> torch.Tensor:
        """What the network is trained to output for x_n = add_noise(x0, z, n)."""
        if self.prediction_type == "epsilon":
            return z
        if self.prediction_type == "sample":
            return x0
        return self._factor(self.sqrt_alpha_bars, n, x0) * z - self._factor(self.sqrt_one_minus_alpha_bars, n, x0) * x0

    def loss_weights(self, n: torch.Tensor, gamma: float | None) -> torch.Tensor | None:
        """Min-SNR-gamma weights (Hang et al. 2023) of the training loss at steps n, for this prediction type:
        min(SNR, gamma) / SNR for epsilon, min(SNR, gamma) for sample, min(SNR, gamma) / (SNR + 1) for v;
        None (all 1) when gamma is None. SNR_n = alpha_bar_n / (1 - alpha_bar_n)."""
        if gamma is None:
            return None
        steps = n.cpu().numpy()
        snr = torch.from_numpy(self.alpha_bars[steps] / self.one_minus_alpha_bars[steps])
        clipped = torch.clamp(snr, max=gamma)
        weights = {"epsilon": clipped / snr, "sample": clipped, "v_prediction": clipped / (snr + 1)}[self.prediction_type]
        return weights.to(torch.float32).to(n.device)

    def estimates(self, model_output: torch.Tensor, n, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(x_0, eps) implied by the network's output at step n (an int, or one step per motion)."""
        a, b = self._factor(self.sqrt_alpha_bars, n, x), self._factor(self.sqrt_one_minus_alpha_bars, n, x)
        if self.prediction_type == "epsilon":
            return (x - b * model_output) / a, model_output
        if self.prediction_type == "sample":
            return model_output, (x - a * model_output) / b
        return a * x - b * model_output, a * model_output + b * x

    def step(self, model_output: torch.Tensor, t: int, t_prev: int, x: torch.Tensor, z: torch.Tensor | None = None,
             kind: str = "ddpm", eta: float = 0.0) -> torch.Tensor:
        """x_{t_prev} from x_t: DDPM's posterior mean given the x_0 estimate plus its std times z (z may be
        None only where that std is 0), or DDIM with eta (z needed when eta > 0)."""
        if not 0 <= t_prev < t <= self.steps:
            raise ValueError(f"a step goes from t to t_prev with 0 <= t_prev < t <= N = {self.steps}, got {t} -> {t_prev}")
        x0, eps = self.estimates(model_output, t, x)
        if self.clip_sample is not None:
            x0 = x0.clamp(-self.clip_sample, self.clip_sample)
            eps = (x - self._factor(self.sqrt_alpha_bars, t, x) * x0) / self._factor(self.sqrt_one_minus_alpha_bars, t, x)
        ab_t, ab_p = float(self.alpha_bars[t]), float(self.alpha_bars[t_prev])
        om_t, om_p = float(self.one_minus_alpha_bars[t]), float(self.one_minus_alpha_bars[t_prev])
        if kind == "ddpm":
            alpha = ab_t / ab_p  # of the (possibly strided) step t_prev -> t
            beta = 1.0 - alpha
            mean = (math.sqrt(ab_p) * beta / om_t) * x0 + (math.sqrt(alpha) * om_p / om_t) * x
            std = math.sqrt(om_p / om_t * beta)
        elif kind == "ddim":
            std = eta * math.sqrt(om_p / om_t * (1.0 - ab_t / ab_p))
            mean = math.sqrt(ab_p) * x0 + math.sqrt(max(om_p - std**2, 0.0)) * eps
        else:
            raise ValueError(f"unknown sampler {kind!r}; use ddpm or ddim")
        if std == 0.0:
            return mean
        if z is None:
            raise ValueError(f"{kind} step {t} -> {t_prev} has noise std {std:.3g} and needs z")
        return mean + std * z
