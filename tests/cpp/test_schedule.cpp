// The schedule solver and the nearest-neighbour statistics against the paper's equations.
#include <gtest/gtest.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <functional>
#include <random>
#include <string>
#include <vector>

#include "r2diff/schedule.hpp"

namespace {

// prod_{n=1}^{N} (1 - beta_n), multiplied out directly (not through the solver's log-sum).
long double product_of_one_minus(const std::vector<double>& betas) {
  long double product = 1;
  for (std::size_t n = 1; n < betas.size(); ++n) product *= 1.0L - static_cast<long double>(betas[n]);
  return product;
}

std::string error_message(const std::function<void()>& action) {
  try {
    action();
  } catch (const r2diff::Error& error) {
    return error.what();
  }
  return "";
}

TEST(Schedule, ProductOfOneMinusBetaEqualsTarget) {
  for (const int steps : {1, 2, 10, 100, 1000, 5000}) {
    for (const double target : {0.999, 0.973, 0.848, 0.5, 0.2, 1e-3}) {
      const double beta0 = 1e-5;
      if (r2diff::max_reachable_alpha_bar(steps, beta0) < target) continue;
      const auto tuned = r2diff::tuned_schedule(target, steps, beta0);
      const auto& betas = tuned.ddpm.betas();
      ASSERT_EQ(betas.size(), static_cast<std::size_t>(steps) + 1);
      EXPECT_NEAR(static_cast<double>(product_of_one_minus(betas)), target, 1e-10) << steps << " " << target;
      EXPECT_NEAR(tuned.ddpm.alpha_bar_N(), target, 1e-12);
      EXPECT_FALSE(tuned.beta0_lowered);
      EXPECT_GE(tuned.gamma, 0.0);
      // beta_n = beta_0 + gamma n: linear, non-decreasing, inside (0, 1); betas[0] the clean motion.
      EXPECT_EQ(betas[0], 0.0);
      for (int n = 1; n <= steps; ++n) {
        EXPECT_DOUBLE_EQ(betas[static_cast<std::size_t>(n)], beta0 + tuned.gamma * n);
        EXPECT_GT(betas[static_cast<std::size_t>(n)], 0.0);
        EXPECT_LT(betas[static_cast<std::size_t>(n)], 1.0);
        if (n > 1) {
          EXPECT_GE(betas[static_cast<std::size_t>(n)], betas[static_cast<std::size_t>(n) - 1]);
        }
      }
    }
  }
}

TEST(Schedule, HandSolvedCases) {
  // N = 1: beta_1 = beta_0 + gamma = 1 - target.
  EXPECT_NEAR(r2diff::solve_gamma(0.7, 1, 0.1), 0.2, 1e-15);
  // N = 2, beta_0 = 0: (1 - g)(1 - 2g) = a, so g = (3 - sqrt(1 + 8a)) / 4.
  for (const double a : {0.2, 0.5, 0.9}) {
    EXPECT_NEAR(r2diff::solve_gamma(a, 2, 0.0), (3 - std::sqrt(1 + 8 * a)) / 4, 1e-15);
  }
}

TEST(Schedule, RootIsAtMachinePrecision) {
  const double target = 0.848, beta0 = 1e-5;
  const int steps = 1000;
  const double gamma = r2diff::solve_gamma(target, steps, beta0);
  auto residual = [&](double g) {
    long double sum = 0;
    for (int n = 1; n <= steps; ++n) sum += std::log1p(-(static_cast<long double>(beta0) + g * n));
    return std::fabs(static_cast<double>(sum - std::log(static_cast<long double>(target))));
  };
  // The neighbouring doubles are no closer to the root (up to the rounding of the double sum).
  EXPECT_LE(residual(gamma), residual(std::nextafter(gamma, 0.0)) + 1e-13);
  EXPECT_LE(residual(gamma), residual(std::nextafter(gamma, 1.0)) + 1e-13);
  EXPECT_LE(residual(gamma), 1e-13);
}

TEST(Schedule, UnreachableTargetThrowsOrLowersBeta0) {
  const int steps = 1000;
  const double beta0 = 1e-5, target = 0.9999;  // (1 - 1e-5)^1000 = 0.990 < target
  ASSERT_LT(r2diff::max_reachable_alpha_bar(steps, beta0), target);
  const std::string message = error_message([&] { r2diff::tuned_schedule(target, steps, beta0); });
  EXPECT_NE(message.find("no linear schedule with beta_0 = 1e-05 and N = 1000 reaches"), std::string::npos) << message;
  const auto lowered = r2diff::tuned_schedule(target, steps, beta0, true);
  EXPECT_TRUE(lowered.beta0_lowered);
  EXPECT_EQ(lowered.beta0_requested, beta0);
  EXPECT_GT(lowered.beta0, 0.0);
  EXPECT_LT(lowered.beta0, beta0);
  EXPECT_GT(lowered.gamma, 0.0);
  EXPECT_NEAR(static_cast<double>(product_of_one_minus(lowered.ddpm.betas())), target, 1e-10);
}

TEST(Schedule, InvalidInputsThrowWithTheReason) {
  EXPECT_NE(error_message([] { r2diff::solve_gamma(1.0, 10, 1e-5); }).find("duplicate motions"), std::string::npos);
  EXPECT_NE(error_message([] { r2diff::solve_gamma(0.0, 10, 1e-5); }).find("(0, 1)"), std::string::npos);
  EXPECT_NE(error_message([] { r2diff::solve_gamma(std::nan(""), 10, 1e-5); }).find("(0, 1)"), std::string::npos);
  EXPECT_NE(error_message([] { r2diff::solve_gamma(0.5, 0, 1e-5); }).find("steps"), std::string::npos);
  EXPECT_NE(error_message([] { r2diff::solve_gamma(0.5, 10, 1.0); }).find("beta0"), std::string::npos);
  EXPECT_NE(error_message([] { r2diff::tuned_schedule(0.5, 10, 1.5, true); }).find("beta0"), std::string::npos);
  EXPECT_NE(error_message([] { r2diff::DdpmSchedule<double>({0.1, 0.2}); }).find("betas[0]"), std::string::npos);
  EXPECT_NE(error_message([] { r2diff::DdpmSchedule<double>({0.0, 0.2, 1.0}); }).find("betas[2] = 1"),
            std::string::npos);
}

TEST(Schedule, DdpmQuantitiesFollowHoEtAl) {
  const r2diff::DdpmSchedule<double> ddpm(r2diff::linear_betas<double>(1000));
  const auto& b = ddpm.betas();
  EXPECT_EQ(b[1], 1e-4);
  EXPECT_EQ(b[1000], 0.02);
  long double alpha_bar = 1;
  for (int n = 1; n <= 1000; ++n) {
    const auto i = static_cast<std::size_t>(n);
    alpha_bar *= 1.0L - b[i];
    EXPECT_NEAR(ddpm.alpha_bars()[i] / static_cast<double>(alpha_bar), 1.0, 1e-12);
    EXPECT_NEAR(ddpm.one_minus_alpha_bars()[i] / static_cast<double>(1.0L - alpha_bar), 1.0, 1e-12);
  }
  EXPECT_EQ(ddpm.alpha_bars()[0], 1.0);
  EXPECT_EQ(ddpm.one_minus_alpha_bars()[0], 0.0);
  EXPECT_LT(ddpm.alpha_bar_N(), 1e-4);
}

TEST(Schedule, CosineScheduleIsSquaredCosCapV2) {
  const auto betas = r2diff::cosine_betas<double>(1000);
  const double pi = std::acos(-1.0);
  auto f = [pi](double t) { return std::pow(std::cos((t + 0.008) / 1.008 * pi / 2), 2); };
  const r2diff::DdpmSchedule<double> ddpm(betas);
  for (int n = 1; n < 1000; ++n) {
    // Uncapped steps telescope: alpha_bar_n = f(n / N) / f(0).
    EXPECT_NEAR(ddpm.alpha_bars()[static_cast<std::size_t>(n)], f(n / 1000.0) / f(0.0), 1e-12);
  }
  EXPECT_EQ(betas[1000], 0.999);  // the cap
}

// ---------------------------------------------------------------------------------------------------

std::vector<double> random_motions(std::int64_t count, std::int64_t length, unsigned seed) {
  std::mt19937_64 rng(seed);
  std::uniform_real_distribution<double> uniform(-1.0, 1.0);
  std::vector<double> motions(static_cast<std::size_t>(count * length * r2diff::kStateDim));
  for (auto& v : motions) v = uniform(rng);
  return motions;
}

TEST(Schedule, NeighbourIsTheKthNearestOtherMotion) {
  const std::int64_t count = 17, length = 5;
  const auto motions = random_motions(count, length, 7);
  const auto weights = r2diff::dimension_weights(0.01, 0.0);
  for (const int rank : {1, 3, 10}) {
    const auto stats = r2diff::nearest_neighbours(motions.data(), count, length, rank, 0.01, 0.0);
    for (std::int64_t i = 0; i < count; ++i) {
      std::vector<std::pair<double, std::int64_t>> all;
      for (std::int64_t j = 0; j < count; ++j) {
        if (j == i) continue;
        double d = 0;
        for (std::int64_t t = 0; t < length; ++t) {
          for (int k = 0; k < r2diff::kStateDim; ++k) {
            const auto at = [&](std::int64_t m) { return motions[static_cast<std::size_t>((m * length + t) * 10 + k)]; };
            d += weights[static_cast<std::size_t>(k)] * (at(i) - at(j)) * (at(i) - at(j));
          }
        }
        all.emplace_back(d, j);
      }
      std::sort(all.begin(), all.end());
      const auto& expected = all[static_cast<std::size_t>(rank) - 1];
      EXPECT_NE(stats.neighbour[static_cast<std::size_t>(i)], i);
      EXPECT_EQ(stats.neighbour[static_cast<std::size_t>(i)], expected.second);
      EXPECT_NEAR(stats.distance[static_cast<std::size_t>(i)], expected.first, 1e-12);
    }
  }
}

TEST(Schedule, DuplicateMotionIsItsNeighbourNotItself) {
  const std::int64_t count = 6, length = 3;
  auto motions = random_motions(count, length, 3);
  const std::size_t stride = static_cast<std::size_t>(length) * r2diff::kStateDim;
  std::copy(motions.begin() + 1 * static_cast<std::ptrdiff_t>(stride),
            motions.begin() + 2 * static_cast<std::ptrdiff_t>(stride),
            motions.begin() + 4 * static_cast<std::ptrdiff_t>(stride));
  const auto stats = r2diff::nearest_neighbours(motions.data(), count, length, 1, 0.01, 0.0);
  EXPECT_EQ(stats.neighbour[1], 4);
  EXPECT_EQ(stats.neighbour[4], 1);
  EXPECT_EQ(stats.distance[1], 0.0);
}

TEST(Schedule, HandComputedTargets) {
  // 0 = origin; 1 = (u = 0.3, rot0 = 0.5); 2 = (u = -1, z = 0.1). Neighbours 0->1, 1->0, 2->0.
  std::vector<double> motions(3 * r2diff::kStateDim, 0.0);
  motions[10 + 0] = 0.3;
  motions[10 + 3] = 0.5;
  motions[20 + 0] = -1.0;
  motions[20 + 2] = 0.1;
  const auto stats = r2diff::nearest_neighbours(motions.data(), 3, 1, 1, 0.01, 0.0);
  EXPECT_EQ(stats.neighbour, (std::vector<std::int64_t>{1, 0, 0}));
  EXPECT_NEAR(stats.distance[0], 0.0925, 1e-15);
  EXPECT_NEAR(stats.distance[2], 1.01, 1e-15);
  using r2diff::TargetFormula;
  using r2diff::TargetStatistic;
  const double paper = r2diff::reduce_statistic(r2diff::statistic_values(stats, TargetFormula::kPaper), TargetStatistic::kMax);
  EXPECT_NEAR(paper, 1.0, 1e-15);
  EXPECT_NEAR(r2diff::target_alpha_bar(paper, TargetFormula::kPaper), 0.5, 1e-15);
  const auto code_values = r2diff::statistic_values(stats, TargetFormula::kCode);  // {.09,.09,1, 0,0,.01}
  ASSERT_EQ(code_values.size(), 6u);
  EXPECT_NEAR(r2diff::target_alpha_bar(r2diff::reduce_statistic(code_values, TargetStatistic::kMax), TargetFormula::kCode, 2.0),
              0.8, 1e-15);
  EXPECT_NEAR(r2diff::reduce_statistic(code_values, TargetStatistic::kMean), 1.19 / 6, 1e-15);
  EXPECT_NEAR(r2diff::reduce_statistic(code_values, TargetStatistic::kMedian), 0.05, 1e-15);
  const std::vector<double> sample{1, 2, 3, 4};  // mean 2.5, sample std sqrt(5/3)
  EXPECT_NEAR(r2diff::reduce_statistic(sample, TargetStatistic::kMeanPlus2Std), 2.5 + 2 * std::sqrt(5.0 / 3.0), 1e-14);
}

TEST(Schedule, PaperTargetMakesTheNoiseInequalityTight) {
  // sqrt(alpha_bar_N) sqrt(D_0) <= sqrt(1 - alpha_bar_N) for every motion and dimension, equal at the max.
  const std::int64_t count = 25, length = 6;
  const auto motions = random_motions(count, length, 11);
  const auto stats = r2diff::nearest_neighbours(motions.data(), count, length, 1, 0.01, 0.0);
  const double d = r2diff::reduce_statistic(stats.max_weighted, r2diff::TargetStatistic::kMax);
  const double alpha_bar = r2diff::target_alpha_bar(d, r2diff::TargetFormula::kPaper);
  for (const double v : stats.max_weighted) EXPECT_LE(std::sqrt(alpha_bar * v), std::sqrt(1 - alpha_bar) * (1 + 1e-12));
  EXPECT_NEAR(std::sqrt(alpha_bar * d), std::sqrt(1 - alpha_bar), 1e-12);
}

TEST(Schedule, BadMotionsThrow) {
  std::vector<double> motions(2 * r2diff::kStateDim, 0.0);
  EXPECT_NE(error_message([&] { r2diff::nearest_neighbours(motions.data(), 2, 1, 2, 0.01, 0.0); })
                .find("rank 2 needs at least 3 motions"),
            std::string::npos);
  motions[5] = std::nan("");
  EXPECT_NE(error_message([&] { r2diff::nearest_neighbours(motions.data(), 2, 1, 1, 0.01, 0.0); }).find("NaN"),
            std::string::npos);
}

TEST(Schedule, FloatBuildAgreesWithDouble) {
  const auto tuned_f = r2diff::tuned_schedule(0.848f, 1000, 1e-5f);
  const auto tuned_d = r2diff::tuned_schedule(0.848, 1000, 1e-5);
  EXPECT_NEAR(tuned_f.gamma / tuned_d.gamma, 1.0, 1e-4);
  EXPECT_NEAR(tuned_f.ddpm.alpha_bar_N(), 0.848f, 1e-5f);
  const auto motions_d = random_motions(12, 4, 5);
  const std::vector<float> motions_f(motions_d.begin(), motions_d.end());
  const auto stats_f = r2diff::nearest_neighbours(motions_f.data(), 12, 4, 2, 0.01f, 0.0f);
  const auto stats_d = r2diff::nearest_neighbours(motions_d.data(), 12, 4, 2, 0.01, 0.0);
  EXPECT_EQ(stats_f.neighbour, stats_d.neighbour);
  const float median = r2diff::reduce_statistic(r2diff::statistic_values(stats_f, r2diff::TargetFormula::kCode),
                                                r2diff::TargetStatistic::kMedian);
  EXPECT_NEAR(median, r2diff::reduce_statistic(r2diff::statistic_values(stats_d, r2diff::TargetFormula::kCode),
                                               r2diff::TargetStatistic::kMedian), 1e-5);
  EXPECT_GT(r2diff::cosine_betas<float>(100)[50], 0.0f);
  EXPECT_GT(r2diff::linear_betas<float>(100)[50], 0.0f);
}

}  // namespace
