// LayerNorm over the last (contiguous) dimension. On channels-last maps this is also ConvNeXt's
// "channels_first" LayerNorm, which normalises the C values of each pixel.
#pragma once

#include <cmath>
#include <string>
#include <type_traits>

#include "r2diff/ops/parameters.hpp"

namespace r2diff::ops {

// Statistics of float maps are summed in double: large maps (GroupNorm over H*W*C) lose digits otherwise.
template <typename T>
using Accumulator = std::conditional_t<(sizeof(T) < sizeof(double)), double, T>;

template <typename T>
struct LayerNorm {
  using Accumulator = ops::Accumulator<T>;
  Index channels = 0;
  T eps = T(1e-5);
  Buffer<T> weight;
  Buffer<T> bias;

  static LayerNorm load(const SafetensorsFile& file, const std::string& prefix, Index channels, double eps) {
    LayerNorm norm;
    norm.channels = channels;
    norm.eps = static_cast<T>(eps);
    norm.weight = load_parameter<T>(file, join(prefix, "weight"), {channels});
    norm.bias = load_parameter<T>(file, join(prefix, "bias"), {channels});
    return norm;
  }

  // x, y: rows x channels; y may alias x.
  void operator()(const T* x, Index rows, T* y) const {
    const Index c = channels;
    for (Index r = 0; r < rows; ++r) {
      const T* xr = x + r * c;
      T* yr = y + r * c;
      Accumulator mean = 0;
      for (Index i = 0; i < c; ++i) mean += xr[i];
      mean /= Accumulator(c);
      Accumulator var = 0;
      for (Index i = 0; i < c; ++i) var += (xr[i] - mean) * (xr[i] - mean);
      var /= Accumulator(c);
      const T m = static_cast<T>(mean);
      const T inv = static_cast<T>(1 / std::sqrt(var + eps));
      for (Index i = 0; i < c; ++i) yr[i] = (xr[i] - m) * inv * weight[i] + bias[i];
    }
  }
};

}  // namespace r2diff::ops
