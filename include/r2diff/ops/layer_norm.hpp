// LayerNorm over the last (contiguous) dimension. On channels-last maps this is also ConvNeXt's
// "channels_first" LayerNorm, which normalises the C values of each pixel.
#pragma once

#include <algorithm>
#include <cmath>
#include <string>
#include <type_traits>
#include <utility>

#include <Eigen/Core>

#include "r2diff/ops/parameters.hpp"
#include "r2diff/thread_pool.hpp"

namespace r2diff::ops {

// Statistics of float maps are accumulated in double: large maps (GroupNorm over H*W*C) lose digits otherwise.
template <typename T>
using Accumulator = std::conditional_t<(sizeof(T) < sizeof(double)), double, T>;

// Mean and 1 / sqrt(biased variance + eps) of n values. Sums run in T over chunks of kChunk values, which
// vectorise, and in the accumulator across chunks: a double sum of each value (scalar: the compiler may not
// reorder it) cost 10x as much per transformer LayerNorm row. The variance is taken around the mean rounded
// to T, corrected by the rounding's square.
template <typename T>
std::pair<T, T> normalisation(const T* x, Index n, T eps) {
  using Acc = Accumulator<T>;
  using Chunk = Eigen::Map<const Eigen::Array<T, Eigen::Dynamic, 1>>;
  constexpr Index kChunk = 256;
  Acc sum = 0;
  for (Index i = 0; i < n; i += kChunk) sum += Chunk(x + i, std::min(kChunk, n - i)).sum();
  const Acc mean = sum / Acc(n);
  const T centre = static_cast<T>(mean);
  Acc squares = 0;
  for (Index i = 0; i < n; i += kChunk) squares += (Chunk(x + i, std::min(kChunk, n - i)) - centre).square().sum();
  const Acc offset = mean - Acc(centre);
  const Acc var = squares / Acc(n) - offset * offset;
  return {centre, static_cast<T>(1 / std::sqrt(var + eps))};
}

template <typename T>
struct LayerNorm {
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

  // x, y: rows x channels; y may alias x. Rows split over the current pool (the encoder's maps have
  // thousands); each row is normalised by the same instructions either way. The affine is a plain loop:
  // for rows of 8-64 channels an Eigen map per row measured 10 % slower over the cpu preset's encoder.
  void operator()(const T* x, Index rows, T* y) const {
    const Index c = channels;
    parallel_for(rows, 4 * c, [&](Index first, Index last) {
      for (Index r = first; r < last; ++r) {
        const T* xr = x + r * c;
        T* yr = y + r * c;
        const auto [mean, inv] = normalisation(xr, c, eps);
        for (Index i = 0; i < c; ++i) yr[i] = (xr[i] - mean) * inv * weight[i] + bias[i];
      }
    });
  }
};

}  // namespace r2diff::ops
