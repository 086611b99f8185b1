// The model file's own check (docs/model-format.md, selftest): its recorded image preprocessed and encoded, the
// recorded start retrieved, refined with the recorded noise, and compared with the exporter's PyTorch result.
// Model runs it at load (LoadOptions::run_self_test); it uses only the model's public stages.
#pragma once

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <string>
#include <vector>

#include "r2diff/model.hpp"

namespace r2diff {

struct SelfTestResult {
  bool retrieved_match = false;  // the recorded entries (STE: the nearest; a mean rule: the k neighbours)
  double max_abs_error = 0;      // against selftest.expected, normalised units
  double tolerance = 0;
};

namespace self_test_detail {

// The STE rule's retrieval: the nearest entry, or the recorded one when a float16 index swapped two entries
// within its rounding bound of each other (then refine what the exporter refined).
template <typename T>
Index nearest(Model<T>& model, const EncodedImage<T>& image, bool& match) {
  Index best = -1;
  T distance = 0;
  model.retrieve(image, 1, &best, &distance);
  const Index expected = metadata_field(model.raw_metadata(), model.path(), "selftest", "retrieved_index", Index{-2});
  const RetrievalIndex<T>& index = model.index();
  match = best == expected;
  if (!match && best >= 0 && expected >= 0 && expected < index.count) {
    std::vector<T> samples(static_cast<std::size_t>(model.config().motion_length * model.config().feature_dim));
    model.sample(image, index.motion(expected), samples.data());
    const double d_expected = double(index.distance(expected, samples.data()));
    match = d_expected - double(distance) <= index.rounding_bound(expected, d_expected) + index.rounding_bound(best, distance);
    if (match) best = expected;
  }
  return std::max<Index>(best, 0);
}

// A mean rule's: the k nearest entries against selftest.neighbours, the recorded k entries. A recorded entry the
// engine ranks just outside the k (its distance within a relative 1e-5 of the k-th: float32 pooling sums in
// another order than PyTorch's) still matches, and the recorded entries are averaged.
template <typename T>
std::vector<Index> neighbours(Model<T>& model, const EncodedImage<T>& image, bool& match) {
  const auto& section = model.metadata("selftest");
  const Index k = model.neighbours(), count = model.index().count;
  if (!section.contains("neighbours") || !section.at("neighbours").is_array() ||
      static_cast<Index>(section.at("neighbours").size()) != k)
    throw Error(model.path() + ": selftest.neighbours must list the " + std::to_string(k) + " entries the self-test averages");
  std::vector<Index> expected;
  for (const auto& entry : section.at("neighbours")) {
    if (!entry.is_number_integer() || entry.template get<Index>() < 0 || entry.template get<Index>() >= count)
      throw Error(model.path() + ": selftest.neighbours holds an entry outside 0..J-1");
    expected.push_back(entry.template get<Index>());
  }
  std::vector<Index> found(static_cast<std::size_t>(k));
  std::vector<T> distances(static_cast<std::size_t>(k)), every(static_cast<std::size_t>(count));
  model.retrieve_neighbours(image, k, found.data(), distances.data(), every.data());
  const double kth = double(distances.back());
  match = true;
  for (Index entry : expected)
    if (std::find(found.begin(), found.end(), entry) == found.end())
      match = match && double(every[static_cast<std::size_t>(entry)]) <= kth * (1 + 1e-5);
  return match ? expected : found;
}

}  // namespace self_test_detail

// Runs the check on `model`: encodes the file's self-test image, retrieves and refines from it.
template <typename T>
SelfTestResult self_test(Model<T>& model) {
  const SafetensorsFile& file = model.file();
  const std::string& path = model.path();
  const ModelConfig& config = model.config();
  const Index S = model.preprocessor().stored_size, states = config.motion_length * config.state_dim;
  const int n = metadata_field(model.raw_metadata(), path, "selftest", "refine_step", model.refine_step());
  if (n < 0 || n > model.schedule().steps()) throw Error(path + ": selftest.refine_step outside 0..N");
  const bool reads_depth = model.preprocessor().reads_depth();
  const auto rgb = file.template read<std::uint8_t>("selftest.rgb", {S, S, 3});
  const auto depth = reads_depth ? file.template read<float>("selftest.depth", {S, S}) : Buffer<float>{};
  const auto noise = file.template read<T>("selftest.noise", {n + 1, config.motion_length, config.state_dim});
  const auto expected = file.template read<double>("selftest.expected", {config.motion_length, config.state_dim});
  SelfTestResult result;
  result.tolerance = metadata_field(model.raw_metadata(), path, "selftest", "tolerance", 1e-4);
  EncodedImage<T> image = model.make_encoded_image();
  if (model.encode(rgb.data(), reads_depth ? depth.data() : nullptr, S, S, image, DepthRange{-1e30, 1e30}) != Status::kOk)
    throw Error(path + ": selftest image is not usable");
  const std::string mode = metadata_string(model.raw_metadata(), path, "selftest", "mode", "ste");
  const bool by_mean = model.averages();
  if (mode != rule_name(model.retrieval_rule()))
    throw Error(path + ": the self-test retrieves by '" + mode + "', the file's retrieval.rule by '" +
                rule_name(model.retrieval_rule()) + "'");
  std::vector<T> x(static_cast<std::size_t>(states));
  if (by_mean) {
    const std::vector<Index> entries = self_test_detail::neighbours(model, image, result.retrieved_match);
    model.mean_motion(entries.data(), model.neighbours(), x.data());
  } else {
    const Index best = self_test_detail::nearest(model, image, result.retrieved_match);
    std::copy_n(model.index().motion(best), states, x.data());
  }
  model.refine(image, x.data(), 1, n, Start::kRetrieved, Sampler::kDdpm, 0,
               [&](int j, T* out) { std::copy_n(noise.data() + j * states, states, out); });
  for (Index i = 0; i < states; ++i) {  // std::max would drop a NaN: a NaN error is kept, and fails the check
    const double error = std::abs(static_cast<double>(x[i]) - expected[i]);
    if (std::isnan(error)) {
      result.max_abs_error = error;
      break;
    }
    result.max_abs_error = std::max(result.max_abs_error, error);
  }
  return result;
}

// Model's load-time check: throws naming the file when the self-test fails.
template <typename T>
void check_self_test(Model<T>& model) {
  const SelfTestResult result = self_test(model);
  if (!result.retrieved_match || !(result.max_abs_error <= result.tolerance))
    throw Error(model.path() + ": self-test failed: " +
                (result.retrieved_match ? "" : std::string("retrieved a different motion; ")) + "max abs error " +
                std::to_string(result.max_abs_error) + " (tolerance " + std::to_string(result.tolerance) + ")");
}

}  // namespace r2diff
