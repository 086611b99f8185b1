// Predictors share nothing: two of them predicting on two threads at once (each with its own worker pool)
// give the motions each gives alone. Run under ThreadSanitizer by the tsan preset, where a shared static
// written by both would be reported.
#include <gtest/gtest.h>

#include <atomic>
#include <chrono>
#include <thread>
#include <vector>

#include "golden.hpp"
#include "r2diff/predictor.hpp"

namespace r2diff {
namespace {

PredictorOptions options(std::uint64_t seed, Sampler sampler) {
  PredictorOptions o;
  o.threads = 2;
  o.seed = seed;
  o.sampler = sampler;
  o.ddim_steps = 3;
  o.top_k = 2;
  return o;
}

std::vector<std::vector<float>> predictions(Predictor<float>& predictor, const testing::GoldenScene& scene, int count) {
  std::vector<std::vector<float>> out;
  for (int i = 0; i < count; ++i) {
    const auto& result = predictor.predict(scene.rgb.data(), scene.depth.data(), scene.size, scene.size);
    EXPECT_EQ(result.status, Status::kOk) << to_string(result.status);
    out.push_back(result.normalised);
  }
  return out;
}

TEST(Concurrency, TwoPredictorsOnTwoThreadsMatchEachAlone) {
  const std::string path = std::string(R2DIFF_GOLDEN_DIR) + "/model.safetensors";
  const auto& scene = testing::golden_scene();
  constexpr int kCalls = 4;
  Predictor<float> alone_a(path, options(7, Sampler::kDdpm)), alone_b(path, options(8, Sampler::kDdim));
  const auto expected_a = predictions(alone_a, scene, kCalls), expected_b = predictions(alone_b, scene, kCalls);

  Predictor<float> a(path, options(7, Sampler::kDdpm)), b(path, options(8, Sampler::kDdim));
  std::vector<std::vector<float>> got_a, got_b;
  std::thread first([&] { got_a = predictions(a, scene, kCalls); });
  std::thread second([&] { got_b = predictions(b, scene, kCalls); });
  first.join();
  second.join();
  EXPECT_EQ(got_a, expected_a);
  EXPECT_EQ(got_b, expected_b);
  EXPECT_NE(got_a, got_b);
}

// The pool's hand-off: workers that spin between close regions and sleep between far ones must run
// every index of every region exactly once, whatever the count, and never touch a finished region.
TEST(Concurrency, PoolRunsEveryIndexOnceAcrossRegions) {
  ThreadPool pool(3);
  std::vector<int> hits(64);
  for (int region = 0; region < 20000; ++region) {
    const Index count = 1 + region % 11;
    std::fill(hits.begin(), hits.end(), 0);
    pool.parallel_for(count, [&](Index begin, Index end) {
      for (Index i = begin; i < end; ++i) ++hits[static_cast<std::size_t>(i)];
    });
    for (Index i = 0; i < 64; ++i) ASSERT_EQ(hits[static_cast<std::size_t>(i)], i < count ? 1 : 0) << "region " << region;
    // Now and then a pause longer than the spin, so that the workers go to sleep and are woken.
    if (region % 2000 == 0) std::this_thread::sleep_for(std::chrono::milliseconds(2));
  }
  std::atomic<int> calls{0};
  { ThreadPool short_lived(2); short_lived.parallel_for(2, [&](Index, Index) { ++calls; }); }
  EXPECT_EQ(calls.load(), 2);
}

TEST(Concurrency, TwoModelsLoadAtOnce) {
  const std::string path = std::string(R2DIFF_GOLDEN_DIR) + "/model.safetensors";
  std::vector<std::thread> loaders;
  for (int i = 0; i < 2; ++i) loaders.emplace_back([&] { Model<float> model(path); });
  for (auto& t : loaders) t.join();
}

}  // namespace
}  // namespace r2diff
