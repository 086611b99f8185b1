// Reverse diffusion from step n to 0 (docs/model-format.md, Refinement): DDPM ancestral steps, as the
// paper, and DDIM with S steps. Per-step factors are derived in double from the betas and rounded to the
// scalar type once, so that every build follows the reference's order of operations.
#pragma once

#include <cmath>
#include <vector>

#include "r2diff/denoiser.hpp"
#include "r2diff/schedule.hpp"

namespace r2diff {

template <typename T>
struct StepCoefficients {
  Buffer<T> a, b, c, e, s;         // sqrt(ab_n), sqrt(1 - ab_n), 1/sqrt(alpha_n), beta_n/sqrt(1 - ab_n), posterior std
  std::vector<double> alpha_bar;  // for DDIM's factors

  explicit StepCoefficients(const DdpmSchedule<double>& schedule) {
    const std::size_t count = schedule.betas().size();
    a.resize(count), b.resize(count), c.resize(count), e.resize(count), s.resize(count);
    for (std::size_t n = 0; n < count; ++n) {
      a[n] = static_cast<T>(schedule.sqrt_alpha_bars()[n]);
      b[n] = static_cast<T>(schedule.sqrt_one_minus_alpha_bars()[n]);
      c[n] = static_cast<T>(schedule.sqrt_recip_alphas()[n]);
      e[n] = static_cast<T>(schedule.eps_coefs()[n]);
      s[n] = static_cast<T>(std::sqrt(schedule.posterior_variances()[n]));
    }
    alpha_bar = schedule.alpha_bars();
  }

  int steps() const { return static_cast<int>(a.size()) - 1; }
};

// x = a_n m + b_n z: the forward process in one jump. x may alias m.
template <typename T>
void noise_to(const StepCoefficients<T>& coef, int n, const T* m, const T* z, Index count, T* x) {
  const T a = coef.a[static_cast<std::size_t>(n)], b = coef.b[static_cast<std::size_t>(n)];
  for (Index i = 0; i < count; ++i) x[i] = a * m[i] + b * z[i];
}

// DDPM ancestral steps k = n..1 on `batch` motions in place:
//   x <- c_k (x - e_k eps(x, k)) + s_k z_j,  j = n - k + 1
// noise(j, out) writes the batch x T x 10 draws of step j. eps: batch x T x 10 scratch.
template <typename T, typename Noise>
void ddpm_refine(Denoiser<T>& denoiser, const StepCoefficients<T>& coef, const T* feature_map, T* x, Index batch, int n,
                 Noise&& noise, T* eps, T* z) {
  const Index count = batch * denoiser.config().motion_length * denoiser.config().state_dim;
  for (int k = n, j = 1; k >= 1; --k, ++j) {
    denoiser(feature_map, x, batch, k, eps);
    noise(j, z);
    const std::size_t kk = static_cast<std::size_t>(k);
    const T c = coef.c[kk], e = coef.e[kk], s = coef.s[kk];
    for (Index i = 0; i < count; ++i) x[i] = c * (x[i] - e * eps[i]) + s * z[i];
  }
}

// The S + 1 DDIM steps n = tau_S > ... > tau_0 = 0, as numpy's round(linspace(n, 0, S + 1)) gives them
// (round half to even). Precondition 1 <= S <= n.
inline void ddim_timesteps(int n, int sampling_steps, int* taus) {
  const double step = -static_cast<double>(n) / sampling_steps;
  for (int i = 0; i < sampling_steps; ++i) taus[i] = static_cast<int>(std::nearbyint(i * step + n));
  taus[sampling_steps] = 0;
}

// Deterministic DDIM (eta = 0) from step n in `sampling_steps` steps, in place. taus: S + 1 ints scratch.
template <typename T>
void ddim_refine(Denoiser<T>& denoiser, const StepCoefficients<T>& coef, const T* feature_map, T* x, Index batch,
                 int n, int sampling_steps, T* eps, int* taus) {
  const Index count = batch * denoiser.config().motion_length * denoiser.config().state_dim;
  ddim_timesteps(n, sampling_steps, taus);
  for (int j = 0; j < sampling_steps; ++j) {
    const int t = taus[j], prev = taus[j + 1];
    const double ab_t = coef.alpha_bar[static_cast<std::size_t>(t)];
    const double ab_prev = coef.alpha_bar[static_cast<std::size_t>(prev)];
    denoiser(feature_map, x, batch, t, eps);
    const T b_t = static_cast<T>(std::sqrt(1 - ab_t)), a_t = static_cast<T>(std::sqrt(ab_t));
    const T a_prev = static_cast<T>(std::sqrt(ab_prev)), b_prev = static_cast<T>(std::sqrt(std::max(1 - ab_prev, 0.0)));
    for (Index i = 0; i < count; ++i) {
      const T x0 = (x[i] - b_t * eps[i]) / a_t;
      x[i] = a_prev * x0 + b_prev * eps[i];
    }
  }
}

}  // namespace r2diff
