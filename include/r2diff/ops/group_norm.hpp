// GroupNorm with one group: mean and biased variance over all H*W*C values of the map, then a
// per-channel affine. (Not ConvNeXt's per-pixel LayerNorm: the authors' down/up-sampling layers use this.)
#pragma once

#include <cmath>
#include <string>

#include "r2diff/ops/layer_norm.hpp"

namespace r2diff::ops {

template <typename T>
struct GroupNorm1 {
  Index channels = 0;
  T eps = T(1e-5);
  Buffer<T> weight;
  Buffer<T> bias;

  static GroupNorm1 load(const SafetensorsFile& file, const std::string& prefix, Index channels, double eps) {
    GroupNorm1 norm;
    norm.channels = channels;
    norm.eps = static_cast<T>(eps);
    norm.weight = load_parameter<T>(file, join(prefix, "weight"), {channels});
    norm.bias = load_parameter<T>(file, join(prefix, "bias"), {channels});
    return norm;
  }

  // x, y: pixels x channels; y may alias x.
  void operator()(const T* x, Index pixels, T* y) const {
    // One sum, in a fixed order. (Not a structured binding: C++17 lambdas cannot capture those.)
    const std::pair<T, T> stats = normalisation(x, pixels * channels, eps);
    const T mean = stats.first, inv = stats.second;
    parallel_for(pixels, 2 * channels, [&](Index first, Index last) {
      for (Index p = first; p < last; ++p)
        for (Index c = 0; c < channels; ++c) {
          const Index i = p * channels + c;
          y[i] = (x[i] - mean) * inv * weight[c] + bias[c];
        }
    });
  }
};

}  // namespace r2diff::ops
