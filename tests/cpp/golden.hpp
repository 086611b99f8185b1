// Access to the golden vectors written by the PyTorch reference, and the error measures of the parity tests.
#pragma once

#include <gtest/gtest.h>

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <map>
#include <memory>
#include <nlohmann/json.hpp>
#include <string>
#include <vector>

#include "r2diff/safetensors.hpp"

namespace r2diff::testing {

inline const SafetensorsFile& golden_file(const std::string& name) {
  static std::map<std::string, std::unique_ptr<SafetensorsFile>> cache;
  auto& slot = cache[name];
  if (!slot) slot = std::make_unique<SafetensorsFile>(std::string(R2DIFF_GOLDEN_DIR) + "/" + name);
  return *slot;
}

// The golden scene (the stored RGB-D image every predictor test feeds), read once.
struct GoldenScene {
  Buffer<std::uint8_t> rgb;
  Buffer<float> depth;
  Index size = 0;
};

inline const GoldenScene& golden_scene() {
  static const GoldenScene scene = [] {
    const auto& g = golden_file("layers_f32.safetensors");
    return GoldenScene{g.read<std::uint8_t>("input.rgb"), g.read<float>("input.depth"), g.tensor("input.depth").shape[0]};
  }();
  return scene;
}

inline nlohmann::json case_params(const SafetensorsFile& file, const std::string& name) {
  return nlohmann::json::parse(file.metadata_value(name));
}

struct ErrorStats {
  double max_abs = 0;
  double normalised_mse = 0;  // mean squared error / mean squared reference
};

template <typename Got, typename Want>
ErrorStats compare(const Got& got, const Want& want) {
  EXPECT_EQ(got.size(), want.size());
  ErrorStats stats;
  double se = 0, ref = 0;
  for (std::size_t i = 0; i < std::min(got.size(), want.size()); ++i) {
    const double d = static_cast<double>(got[i]) - want[i];
    stats.max_abs = std::max(stats.max_abs, std::abs(d));
    se += d * d;
    ref += want[i] * want[i];
  }
  stats.normalised_mse = ref > 0 ? se / ref : se;
  return stats;
}

// Tolerances of the parity tests: float32 against a float64 reference, and float64 against it.
template <typename T>
struct Tolerance;
template <>
struct Tolerance<float> {
  static constexpr double max_abs = 1e-4;
  static constexpr double normalised_mse = 1e-10;
};
template <>
struct Tolerance<double> {
  static constexpr double max_abs = 1e-9;
  static constexpr double normalised_mse = 1e-20;
};

template <typename Got, typename Want>
void expect_close(const std::string& what, const Got& got, const Want& want) {
  using T = typename Got::value_type;
  const ErrorStats stats = compare(got, want);
  ::testing::Test::RecordProperty(what + ".max_abs", std::to_string(stats.max_abs));
  std::printf("  parity %-28s %-6s max_abs %.3e  nmse %.3e\n", what.c_str(), sizeof(T) == 4 ? "float" : "double",
              stats.max_abs, stats.normalised_mse);
  EXPECT_LE(stats.max_abs, Tolerance<T>::max_abs) << what;
  EXPECT_LE(stats.normalised_mse, Tolerance<T>::normalised_mse) << what;
}

}  // namespace r2diff::testing
