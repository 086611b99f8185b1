// The diffusion process, owned in one place (python/r2diff/model/scheduler.py is its reference): noising
// a motion to step n, the steps a refinement visits, and the reverse step of DDPM or DDIM for each
// prediction type. Per-call factors come from the schedule's alpha_bar in double and are rounded once to
// the scalar type, in the reference's order of operations. Steps are indexed n = 0..N, 0 the clean motion.
#pragma once

#include <algorithm>
#include <cmath>
#include <string>

#include "r2diff/error.hpp"
#include "r2diff/schedule.hpp"
#include "r2diff/tensor.hpp"

namespace r2diff {

enum class Sampler { kDdpm, kDdim };

// What the network outputs; diffusers' names in the model file's config.
enum class PredictionType {
  kEpsilon,  // the noise (the paper); the network adds x_n to its heads
  kSample,   // the clean motion x_0; the network adds x_n / sqrt(alpha_bar_n)
  kV,        // v = sqrt(alpha_bar_n) eps - sqrt(1 - alpha_bar_n) x_0; no residual
};

inline PredictionType prediction_type_from_string(const std::string& name) {
  if (name == "epsilon") return PredictionType::kEpsilon;
  if (name == "sample") return PredictionType::kSample;
  if (name == "v_prediction") return PredictionType::kV;
  throw Error("config: prediction_type must be epsilon, sample or v_prediction, got '" + name + "'");
}

template <typename T>
class Scheduler {
 public:
  Scheduler(const DdpmSchedule<double>& schedule, PredictionType type)
      : type_(type), alpha_bars_(schedule.alpha_bars()), one_minus_alpha_bars_(schedule.one_minus_alpha_bars()) {
    const std::size_t count = alpha_bars_.size();
    sqrt_alpha_bars_.resize(count), sqrt_one_minus_alpha_bars_.resize(count), residual_scales_.resize(count);
    for (std::size_t n = 0; n < count; ++n) {
      sqrt_alpha_bars_[n] = static_cast<T>(std::sqrt(alpha_bars_[n]));
      sqrt_one_minus_alpha_bars_[n] = static_cast<T>(std::sqrt(one_minus_alpha_bars_[n]));
      const double residual = type == PredictionType::kEpsilon ? 1.0
                              : type == PredictionType::kSample ? 1.0 / std::sqrt(alpha_bars_[n])
                                                                : 0.0;
      residual_scales_[n] = static_cast<T>(residual);
    }
  }

  int steps() const { return static_cast<int>(alpha_bars_.size()) - 1; }
  PredictionType prediction_type() const { return type_; }
  const std::vector<double>& alpha_bars() const { return alpha_bars_; }
  // The multiple r_n of the noisy motion the network adds to its heads' output at step n.
  const Buffer<T>& residual_scales() const { return residual_scales_; }

  // The strictly decreasing steps from n to 0 a refinement visits, written to taus; returns their count:
  // every step for DDPM (n + 1), S + 1 evenly spaced as numpy's round(linspace(n, 0, S + 1)) for DDIM.
  // Preconditions: 0 <= n <= N; for DDIM 1 <= S <= n. taus holds N + 1 ints.
  static int timesteps(int n, Sampler kind, int sampling_steps, int* taus) noexcept {
    if (kind == Sampler::kDdpm) {
      for (int i = 0; i <= n; ++i) taus[i] = n - i;
      return n + 1;
    }
    const double stride = -static_cast<double>(n) / sampling_steps;
    for (int i = 0; i < sampling_steps; ++i) taus[i] = static_cast<int>(std::nearbyint(i * stride + n));
    taus[sampling_steps] = 0;
    return sampling_steps + 1;
  }

  // out = sqrt(alpha_bar_n) x0 + sqrt(1 - alpha_bar_n) z over count values; out may alias x0.
  void add_noise(const T* x0, const T* z, int n, Index count, T* out) const noexcept {
    const T a = sqrt_alpha_bars_[static_cast<std::size_t>(n)], b = sqrt_one_minus_alpha_bars_[static_cast<std::size_t>(n)];
    for (Index i = 0; i < count; ++i) out[i] = a * x0[i] + b * z[i];
  }

  // Whether the step t -> t_prev of this sampler adds noise (and so reads z).
  bool adds_noise(int t, int t_prev, Sampler kind) const noexcept {
    return kind == Sampler::kDdpm && ddpm_factors(t, t_prev).std != T(0);
  }

  // x_{t_prev} from x_t in place over count values: DDPM's posterior mean given the x_0 estimate plus its
  // std times z (read only where adds_noise()), or deterministic DDIM (eta = 0). 0 <= t_prev < t <= N.
  void step(const T* model_output, int t, int t_prev, T* x, const T* z, Index count, Sampler kind) const noexcept {
    const T a = sqrt_alpha_bars_[static_cast<std::size_t>(t)], b = sqrt_one_minus_alpha_bars_[static_cast<std::size_t>(t)];
    const PredictionType type = type_;
    // (x_0, eps) implied by the output, as Scheduler.estimates.
    auto estimates = [a, b, type](T out, T xt, T& x0, T& eps) {
      if (type == PredictionType::kEpsilon) {
        x0 = (xt - b * out) / a, eps = out;
      } else if (type == PredictionType::kSample) {
        x0 = out, eps = (xt - a * out) / b;
      } else {
        x0 = a * xt - b * out, eps = a * out + b * xt;
      }
    };
    if (kind == Sampler::kDdpm) {
      const Factors f = ddpm_factors(t, t_prev);
      for (Index i = 0; i < count; ++i) {
        T x0, eps;
        estimates(model_output[i], x[i], x0, eps);
        const T mean = f.c0 * x0 + f.ct * x[i];
        x[i] = f.std != T(0) ? mean + f.std * z[i] : mean;
      }
      return;
    }
    const double ab_p = alpha_bars_[static_cast<std::size_t>(t_prev)];
    const T a_prev = static_cast<T>(std::sqrt(ab_p));
    const T b_prev = static_cast<T>(std::sqrt(std::max(one_minus_alpha_bars_[static_cast<std::size_t>(t_prev)], 0.0)));
    for (Index i = 0; i < count; ++i) {
      T x0, eps;
      estimates(model_output[i], x[i], x0, eps);
      x[i] = a_prev * x0 + b_prev * eps;
    }
  }

 private:
  struct Factors {
    T c0, ct, std;
  };

  // DDPM's posterior of the (possibly strided) step t_prev -> t: mean c0 x_0 + ct x_t, std.
  Factors ddpm_factors(int t, int t_prev) const noexcept {
    const double ab_t = alpha_bars_[static_cast<std::size_t>(t)], ab_p = alpha_bars_[static_cast<std::size_t>(t_prev)];
    const double om_t = one_minus_alpha_bars_[static_cast<std::size_t>(t)];
    const double om_p = one_minus_alpha_bars_[static_cast<std::size_t>(t_prev)];
    const double alpha = ab_t / ab_p, beta = 1.0 - alpha;
    return {static_cast<T>(std::sqrt(ab_p) * beta / om_t), static_cast<T>(std::sqrt(alpha) * om_p / om_t),
            static_cast<T>(std::sqrt(om_p / om_t * beta))};
  }

  PredictionType type_;
  std::vector<double> alpha_bars_, one_minus_alpha_bars_;
  Buffer<T> sqrt_alpha_bars_, sqrt_one_minus_alpha_bars_, residual_scales_;
};

}  // namespace r2diff
