// Scheduler::step and add_noise against the Python Scheduler (tests/golden/make_op_goldens.py, float64;
// itself held to diffusers' DDPM and DDIM schedulers at 1e-12), for every prediction type and sampler.
#include <gtest/gtest.h>

#include "golden.hpp"
#include "r2diff/scheduler.hpp"

namespace r2diff {
namespace {

using testing::case_params;
using testing::expect_close;

const SafetensorsFile& ops_file() { return testing::golden_file("ops.safetensors"); }

DdpmSchedule<double> golden_schedule() {
  const auto betas = ops_file().read<double>("scheduler.betas");
  return DdpmSchedule<double>(std::vector<double>(betas.begin(), betas.end()));
}

template <typename T>
class SchedulerParity : public ::testing::Test {};
using Scalars = ::testing::Types<float, double>;
TYPED_TEST_SUITE(SchedulerParity, Scalars);

TYPED_TEST(SchedulerParity, StepOfEveryPredictionTypeAndSampler) {
  using T = TypeParam;
  const DdpmSchedule<double> schedule = golden_schedule();
  int cases = 0;
  for (const auto& [name, value] : ops_file().metadata()) {
    if (name.rfind("scheduler_", 0) != 0 || name == "scheduler_add_noise") continue;
    const nlohmann::json params = case_params(ops_file(), name);
    const Scheduler<T> scheduler(schedule, prediction_type_from_string(params["prediction_type"].get<std::string>()));
    const Sampler sampler = params["sampler"] == "ddpm" ? Sampler::kDdpm : Sampler::kDdim;
    const int t = params["t"], prev = params["t_prev"];
    const auto output = ops_file().read<T>(name + ".output"), z = ops_file().read<T>(name + ".z");
    auto x = ops_file().read<T>(name + ".x");
    EXPECT_EQ(scheduler.adds_noise(t, prev, sampler), sampler == Sampler::kDdpm && prev > 0) << name;
    scheduler.step(output.data(), t, prev, x.data(), z.data(), params["count"].get<Index>(), sampler);
    expect_close(name, x, ops_file().read<double>(name + ".expected"));
    ++cases;
  }
  EXPECT_EQ(cases, 18);  // 3 prediction types x 2 samplers x 3 steps
}

TYPED_TEST(SchedulerParity, AddNoise) {
  using T = TypeParam;
  const Scheduler<T> scheduler(golden_schedule(), PredictionType::kEpsilon);
  const nlohmann::json params = case_params(ops_file(), "scheduler_add_noise");
  const auto x0 = ops_file().read<T>("scheduler_add_noise.x0"), z = ops_file().read<T>("scheduler_add_noise.z");
  std::vector<T> out(x0.size());
  scheduler.add_noise(x0.data(), z.data(), params["n"].get<int>(), params["count"].get<Index>(), out.data());
  expect_close("scheduler_add_noise", out, ops_file().read<double>("scheduler_add_noise.expected"));
}

TEST(Scheduler, TimestepsAndResidualScales) {
  int taus[41];
  ASSERT_EQ(Scheduler<double>::timesteps(4, Sampler::kDdpm, 0, taus), 5);
  EXPECT_EQ(std::vector<int>(taus, taus + 5), (std::vector<int>{4, 3, 2, 1, 0}));
  ASSERT_EQ(Scheduler<double>::timesteps(10, Sampler::kDdim, 4, taus), 5);
  EXPECT_EQ(std::vector<int>(taus, taus + 5), (std::vector<int>{10, 8, 5, 2, 0}));  // round half to even
  const DdpmSchedule<double> schedule = golden_schedule();
  const Scheduler<double> eps(schedule, PredictionType::kEpsilon), x0(schedule, PredictionType::kSample),
      v(schedule, PredictionType::kV);
  for (std::size_t n = 0; n < schedule.alpha_bars().size(); ++n) {
    EXPECT_EQ(eps.residual_scales()[n], 1.0);
    EXPECT_DOUBLE_EQ(x0.residual_scales()[n], 1.0 / std::sqrt(schedule.alpha_bars()[n]));
    EXPECT_EQ(v.residual_scales()[n], 0.0);
  }
  EXPECT_THROW(prediction_type_from_string("score"), Error);
}

}  // namespace
}  // namespace r2diff
