// DDPM noise schedules: the quantities a denoising step reads, R2-Diff's schedule tuned to the
// nearest-neighbour distances of the training motions, and the traditional linear and cosine ones.
//
// Conventions (docs/schedule.md): per-step arrays have N + 1 entries, index n = 0..N, index 0 the clean
// motion (betas[0] = 0, alpha_bars[0] = 1). Motions are (J, T, 10) row-major, per state
// [u, v, z, r6d(6), g], normalised to [-1, 1]. The algorithms equal python/r2diff/schedule.py; a test
// holds the two to 1e-10. Everything here runs at load or tuning time, never in the hot path.
#pragma once

#include <algorithm>
#include <cmath>
#include <cstddef>
#include <cstdint>
#include <limits>
#include <sstream>
#include <string>
#include <utility>
#include <vector>

#include "r2diff/error.hpp"
#include "r2diff/motion_state.hpp"

namespace r2diff {


// ---------------------------------------------------------------------------------------------------
// DDPM quantities
// ---------------------------------------------------------------------------------------------------

// The betas of a schedule and the cumulative products every sampler reads (Scheduler<T> derives its step
// coefficients from them): alpha_bar_n = prod_{i<=n} (1 - beta_i) and 1 - alpha_bar_n, the latter from expm1 of
// the summed log1p so that small 1 - alpha_bar keep their digits.
template <typename Scalar>
class DdpmSchedule {
 public:
  explicit DdpmSchedule(std::vector<Scalar> betas) : betas_(std::move(betas)) {
    if (betas_.size() < 2) {
      throw Error("schedule: betas must have N + 1 >= 2 entries, got " + std::to_string(betas_.size()));
    }
    if (betas_[0] != Scalar(0)) {
      throw Error("schedule: betas[0] stands for the clean motion and must be 0");
    }
    for (std::size_t n = 1; n < betas_.size(); ++n) {
      if (!(std::isfinite(betas_[n]) && betas_[n] > Scalar(0) && betas_[n] < Scalar(1))) {
        std::ostringstream message;
        message.precision(17);
        message << "schedule: betas[1:] must lie in (0, 1); betas[" << n << "] = " << betas_[n];
        throw Error(message.str());
      }
    }
    alpha_bars_.resize(betas_.size());
    one_minus_alpha_bars_.resize(betas_.size());
    Scalar log_alpha_bar = 0;
    for (std::size_t n = 0; n < betas_.size(); ++n) {
      log_alpha_bar += std::log1p(-betas_[n]);
      alpha_bars_[n] = std::exp(log_alpha_bar);
      one_minus_alpha_bars_[n] = -std::expm1(log_alpha_bar);
    }
  }

  int steps() const { return static_cast<int>(betas_.size()) - 1; }
  Scalar alpha_bar_N() const { return alpha_bars_.back(); }

  const std::vector<Scalar>& betas() const { return betas_; }
  const std::vector<Scalar>& alpha_bars() const { return alpha_bars_; }
  const std::vector<Scalar>& one_minus_alpha_bars() const { return one_minus_alpha_bars_; }

 private:
  std::vector<Scalar> betas_, alpha_bars_, one_minus_alpha_bars_;
};

// ---------------------------------------------------------------------------------------------------
// The linear-in-n solver: beta_n = beta0 + gamma n, prod_{n=1}^{N} (1 - beta_n) = target
// ---------------------------------------------------------------------------------------------------

namespace schedule_detail {

inline std::string format(double value, int precision = 12) {
  std::ostringstream out;
  out.precision(precision);
  out << value;
  return out.str();
}

inline void check_steps(int steps) {
  if (steps < 1) throw Error("schedule: steps must be >= 1, got " + std::to_string(steps));
}

}  // namespace schedule_detail

// log prod_{n=1}^{N} (1 - beta0 - gamma n), summed in n order.
template <typename Scalar>
Scalar log_alpha_bar_linear(Scalar beta0, Scalar gamma, int steps) {
  Scalar total = 0;
  for (int n = 1; n <= steps; ++n) total += std::log1p(-(beta0 + gamma * static_cast<Scalar>(n)));
  return total;
}

// The largest alpha_bar_N a non-decreasing linear schedule from beta0 reaches (gamma = 0).
template <typename Scalar>
Scalar max_reachable_alpha_bar(int steps, Scalar beta0) {
  return std::exp(static_cast<Scalar>(steps) * std::log1p(-beta0));
}

// gamma >= 0 solving the product equation, by bisection down to adjacent floating-point numbers.
// The log-product falls strictly from N log(1 - beta0) at gamma = 0 to -inf at gamma = (1 - beta0) / N,
// so the root is bracketed exactly when target <= (1 - beta0)^N; otherwise this throws.
template <typename Scalar>
Scalar solve_gamma(Scalar target, int steps, Scalar beta0) {
  using schedule_detail::format;
  schedule_detail::check_steps(steps);
  if (!(std::isfinite(beta0) && beta0 >= Scalar(0) && beta0 < Scalar(1))) {
    throw Error("schedule: beta0 must lie in [0, 1), got " + format(static_cast<double>(beta0)));
  }
  if (!(std::isfinite(target) && target > Scalar(0) && target < Scalar(1))) {
    throw Error("schedule: target alpha_bar_N must lie in (0, 1), got " + format(static_cast<double>(target)) +
                (target == Scalar(1) ? " (zero nearest-neighbour distance: duplicate motions?)" : ""));
  }
  const Scalar log_target = std::log(target);
  const Scalar at_zero = static_cast<Scalar>(steps) * std::log1p(-beta0);
  if (at_zero < log_target) {
    throw Error("schedule: no linear schedule with beta_0 = " + format(static_cast<double>(beta0), 6) +
                " and N = " + std::to_string(steps) + " reaches alpha_bar_N = " +
                format(static_cast<double>(target)) + ": even constant betas give " +
                format(static_cast<double>(std::exp(at_zero))) + "; lower beta_0 below " +
                format(static_cast<double>(-std::expm1(log_target / static_cast<Scalar>(steps))), 6) +
                " or use fewer steps");
  }
  if (at_zero == log_target) return Scalar(0);
  Scalar lo = 0;
  Scalar hi = (Scalar(1) - beta0) / static_cast<Scalar>(steps);
  for (;;) {
    const Scalar mid = lo + Scalar(0.5) * (hi - lo);
    if (mid <= lo || mid >= hi) break;
    const Scalar value = log_alpha_bar_linear(beta0, mid, steps) - log_target;
    if (value == Scalar(0)) return mid;
    if (value > Scalar(0)) {
      lo = mid;
    } else {
      hi = mid;
    }
  }
  const Scalar f_lo = std::abs(log_alpha_bar_linear(beta0, lo, steps) - log_target);
  const Scalar f_hi = std::abs(log_alpha_bar_linear(beta0, hi, steps) - log_target);
  return f_lo <= f_hi ? lo : hi;
}

// The beta_0 used when the requested one cannot reach the target: half the constant beta that
// reaches it exactly, so that gamma > 0 and the schedule still increases.
template <typename Scalar>
Scalar lowered_beta0(Scalar target, int steps) {
  return Scalar(-0.5) * std::expm1(std::log(target) / static_cast<Scalar>(steps));
}

template <typename Scalar>
struct TunedSchedule {
  Scalar target;           // the alpha_bar_N asked for
  Scalar beta0_requested;  // the beta_0 asked for
  Scalar beta0;            // the beta_0 used (lower than requested only when beta0_lowered)
  Scalar gamma;
  bool beta0_lowered;
  DdpmSchedule<Scalar> ddpm;
};

template <typename Scalar>
TunedSchedule<Scalar> tuned_schedule(Scalar target, int steps, Scalar beta0, bool lower_beta0 = false) {
  schedule_detail::check_steps(steps);
  Scalar used = beta0;
  if (lower_beta0 && target > Scalar(0) && target < Scalar(1) && std::isfinite(beta0) && beta0 >= Scalar(0) &&
      beta0 < Scalar(1) && max_reachable_alpha_bar(steps, beta0) < target) {
    used = lowered_beta0(target, steps);
  }
  const Scalar gamma = solve_gamma(target, steps, used);
  std::vector<Scalar> betas(static_cast<std::size_t>(steps) + 1, Scalar(0));
  for (int n = 1; n <= steps; ++n) betas[static_cast<std::size_t>(n)] = used + gamma * static_cast<Scalar>(n);
  return TunedSchedule<Scalar>{target, beta0, used, gamma, used != beta0, DdpmSchedule<Scalar>(std::move(betas))};
}

// Ho et al. / Diffusion Policy: betas[1..N] = linspace(beta_start, beta_end, N), as numpy computes it.
template <typename Scalar>
std::vector<Scalar> linear_betas(int steps, Scalar beta_start = Scalar(1e-4), Scalar beta_end = Scalar(0.02)) {
  schedule_detail::check_steps(steps);
  std::vector<Scalar> betas(static_cast<std::size_t>(steps) + 1, Scalar(0));
  const Scalar step = steps > 1 ? (beta_end - beta_start) / static_cast<Scalar>(steps - 1) : Scalar(0);
  for (int i = 0; i < steps; ++i) betas[static_cast<std::size_t>(i) + 1] = static_cast<Scalar>(i) * step + beta_start;
  betas.back() = steps > 1 ? beta_end : beta_start;
  return betas;
}

// squaredcos_cap_v2: alpha_bar(t) = cos^2((t + 0.008) / 1.008 * pi / 2),
// beta_n = min(1 - alpha_bar(n / N) / alpha_bar((n - 1) / N), max_beta).
template <typename Scalar>
std::vector<Scalar> cosine_betas(int steps, Scalar max_beta = Scalar(0.999)) {
  schedule_detail::check_steps(steps);
  const Scalar half_pi = Scalar(std::acos(-1.0L) / 2);
  auto alpha_bar = [half_pi](Scalar t) {
    const Scalar c = std::cos((t + Scalar(0.008)) / Scalar(1.008) * half_pi);
    return c * c;
  };
  std::vector<Scalar> betas(static_cast<std::size_t>(steps) + 1, Scalar(0));
  const Scalar count = static_cast<Scalar>(steps);
  for (int n = 1; n <= steps; ++n) {
    const Scalar ratio = alpha_bar(static_cast<Scalar>(n) / count) / alpha_bar(static_cast<Scalar>(n - 1) / count);
    betas[static_cast<std::size_t>(n)] = std::min(Scalar(1) - ratio, max_beta);
  }
  return betas;
}

// ---------------------------------------------------------------------------------------------------
// Nearest-neighbour statistics and the target alpha_bar_N
// ---------------------------------------------------------------------------------------------------

enum class TargetFormula { kPaper, kCode };
enum class TargetStatistic { kMax, kMean, kMedian, kMeanPlus2Std };

// Each motion's rank-k nearest other motion and the per-motion maxima of squared differences to it.
template <typename Scalar>
struct NeighbourStats {
  int rank = 1;
  std::vector<std::int64_t> neighbour;  // index of the k-th nearest other motion
  std::vector<Scalar> distance;         // sum over t, d of w_d (diff)^2 to it
  std::vector<Scalar> max_weighted;     // max over t, d of w_d (diff)^2: the paper's max of D_0
  std::vector<Scalar> max_uv;           // max over t and u, v of (diff)^2: the authors' code
  std::vector<Scalar> max_z;            // max over t of (diff_z)^2: the authors' code
};

// The paper's D_0 weights per state dimension: position (u, v, z) 1, rotation w_rot, grasp w_grasp.
template <typename Scalar>
std::vector<Scalar> dimension_weights(Scalar w_rot, Scalar w_grasp) {
  if (!(std::isfinite(w_rot) && w_rot >= Scalar(0) && std::isfinite(w_grasp) && w_grasp >= Scalar(0))) {
    throw Error("schedule: weights must be finite and >= 0, got w_rot = " +
                schedule_detail::format(static_cast<double>(w_rot)) +
                ", w_grasp = " + schedule_detail::format(static_cast<double>(w_grasp)));
  }
  std::vector<Scalar> weights(kStateDim, Scalar(1));
  for (int d = kStateRotation; d < kStateRotation + 6; ++d) weights[static_cast<std::size_t>(d)] = w_rot;
  weights[kStateGrasp] = w_grasp;
  return weights;
}

// motions: count x length x 10, row-major, normalised. Ties in distance go to the lower index; a motion
// is never its own neighbour.
template <typename Scalar>
NeighbourStats<Scalar> nearest_neighbours(const Scalar* motions, std::int64_t count, std::int64_t length, int rank,
                                          Scalar w_rot, Scalar w_grasp) {
  if (motions == nullptr || length < 1) throw Error("schedule: motions must be (J, T, 10) with T >= 1");
  if (rank < 1) throw Error("schedule: rank must be >= 1, got " + std::to_string(rank));
  if (count < static_cast<std::int64_t>(rank) + 1) {
    throw Error("schedule: rank " + std::to_string(rank) + " needs at least " + std::to_string(rank + 1) +
                " motions, got " + std::to_string(count));
  }
  const std::vector<Scalar> weights = dimension_weights(w_rot, w_grasp);
  const std::size_t stride = static_cast<std::size_t>(length) * kStateDim;
  const std::size_t total = static_cast<std::size_t>(count) * stride;
  for (std::size_t k = 0; k < total; ++k) {
    if (!std::isfinite(motions[k])) throw Error("schedule: motions contain NaN or infinite values");
  }
  const std::size_t motions_count = static_cast<std::size_t>(count);
  NeighbourStats<Scalar> stats;
  stats.rank = rank;
  stats.neighbour.resize(motions_count);
  stats.distance.resize(motions_count);
  stats.max_weighted.resize(motions_count);
  stats.max_uv.resize(motions_count);
  stats.max_z.resize(motions_count);
  std::vector<std::pair<Scalar, std::int64_t>> candidates(motions_count - 1);
  for (std::size_t i = 0; i < motions_count; ++i) {
    const Scalar* a = motions + i * stride;
    std::size_t filled = 0;
    for (std::size_t j = 0; j < motions_count; ++j) {
      if (j == i) continue;
      const Scalar* b = motions + j * stride;
      Scalar sum = 0;
      for (std::size_t k = 0; k < stride; k += kStateDim) {
        for (std::size_t d = 0; d < static_cast<std::size_t>(kStateDim); ++d) {
          const Scalar diff = a[k + d] - b[k + d];
          sum += weights[d] * diff * diff;
        }
      }
      candidates[filled++] = {sum, static_cast<std::int64_t>(j)};
    }
    const auto kth = candidates.begin() + (rank - 1);
    std::nth_element(candidates.begin(), kth, candidates.end());  // pairs compare (distance, index)
    const std::size_t j = static_cast<std::size_t>(kth->second);
    stats.neighbour[i] = kth->second;
    stats.distance[i] = kth->first;
    const Scalar* b = motions + j * stride;
    Scalar max_weighted = 0, max_uv = 0, max_z = 0;
    for (std::size_t k = 0; k < stride; ++k) {
      const Scalar diff = a[k] - b[k];
      const Scalar sq = diff * diff;
      const std::size_t d = k % kStateDim;
      max_weighted = std::max(max_weighted, weights[d] * sq);
      if (d < 2) max_uv = std::max(max_uv, sq);
      if (d == 2) max_z = std::max(max_z, sq);
    }
    stats.max_weighted[i] = max_weighted;
    stats.max_uv[i] = max_uv;
    stats.max_z[i] = max_z;
  }
  return stats;
}

// The list a statistic is taken over: the paper's per-motion max of D_0 (J values), or the authors'
// code's per-motion max over u, v followed by the per-motion max over z (2J values).
template <typename Scalar>
std::vector<Scalar> statistic_values(const NeighbourStats<Scalar>& stats, TargetFormula formula) {
  if (formula == TargetFormula::kPaper) return stats.max_weighted;
  std::vector<Scalar> values(stats.max_uv);
  values.insert(values.end(), stats.max_z.begin(), stats.max_z.end());
  return values;
}

// max, mean, median (mean of the two middle values when even), mean + 2 sample std (n - 1).
template <typename Scalar>
Scalar reduce_statistic(std::vector<Scalar> values, TargetStatistic statistic) {
  if (values.empty()) throw Error("schedule: no values to take a statistic over");
  const std::size_t count = values.size();
  Scalar sum = 0;
  for (const Scalar v : values) sum += v;
  const Scalar mean = sum / static_cast<Scalar>(count);
  switch (statistic) {
    case TargetStatistic::kMax:
      return *std::max_element(values.begin(), values.end());
    case TargetStatistic::kMean:
      return mean;
    case TargetStatistic::kMedian: {
      const std::size_t half = count / 2;
      std::nth_element(values.begin(), values.begin() + static_cast<std::ptrdiff_t>(half), values.end());
      const Scalar upper = values[half];
      if (count % 2 == 1) return upper;
      const Scalar lower = *std::max_element(values.begin(), values.begin() + static_cast<std::ptrdiff_t>(half));
      return (lower + upper) / Scalar(2);
    }
    case TargetStatistic::kMeanPlus2Std: {
      if (count < 2) throw Error("schedule: mean+2std needs at least two values");
      Scalar squares = 0;
      for (const Scalar v : values) squares += (v - mean) * (v - mean);
      return mean + Scalar(2) * std::sqrt(squares / static_cast<Scalar>(count - 1));
    }
  }
  throw Error("schedule: unknown statistic");
}

// alpha_bar_N from the target distance D: paper 1 / (1 + D); the authors' code sigma^2 / (sigma^2 + D).
template <typename Scalar>
Scalar target_alpha_bar(Scalar distance, TargetFormula formula, Scalar sigma = Scalar(2)) {
  if (!(std::isfinite(distance) && distance >= Scalar(0))) {
    throw Error("schedule: target distance must be finite and >= 0, got " +
                schedule_detail::format(static_cast<double>(distance)));
  }
  if (formula == TargetFormula::kPaper) return Scalar(1) / (Scalar(1) + distance);
  if (!(std::isfinite(sigma) && sigma > Scalar(0))) {
    throw Error("schedule: sigma must be finite and > 0, got " + schedule_detail::format(static_cast<double>(sigma)));
  }
  return sigma * sigma / (sigma * sigma + distance);
}

}  // namespace r2diff
