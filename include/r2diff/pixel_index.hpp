// The pixels-mean rule's index (docs/model-format.md, retrieval): each training image as the network reads it
// (RGB / 255 and depth clipped at config.depth_clip, before any centring) averaged over pool x pool windows to
// P x P x C cells, P = S / pool, each cell standardised by its mean and standard deviation over the training
// images, which the file stores. A query is coded the same way, and an entry's distance is the mean squared
// difference of the two codes. The rule learns nothing, so it finds the demonstrations of scenes that look alike
// even where a learned encoder does not (docs/results/hard16).
#pragma once

#include <algorithm>
#include <cmath>
#include <string>

#include "r2diff/nearest.hpp"
#include "r2diff/ops/parameters.hpp"
#include "r2diff/preprocess.hpp"

namespace r2diff {

template <typename T>
class PixelIndex {
 public:
  Index count = 0;     // J
  Index cells = 0;     // P: a code is P x P x channels
  Index channels = 0;  // C: the network's input channels (RGB-D or RGB)
  Index pool = 0;      // window side: P = S / pool
  double depth_clip = 0;  // metres; 0 keeps the depth as it is

  PixelIndex() = default;

  // `codes`: J x P x P x C standardised codes; `mean`, `std`: P x P x C, each std positive.
  static PixelIndex load(const SafetensorsFile& file, const std::string& codes, const std::string& mean,
                         const std::string& std, Index count, Index image_size, Index channels, Index pool,
                         double depth_clip) {
    if (pool < 1 || image_size % pool != 0)
      throw Error(file.path() + ": retrieval.pool " + std::to_string(pool) + " does not divide the network image size " +
                  std::to_string(image_size));
    PixelIndex index(count, image_size / pool, channels, pool, depth_clip);
    const Index P = index.cells;
    index.codes_ = ops::load_parameter<T>(file, codes, {count, P, P, channels});
    index.mean_ = ops::load_parameter<T>(file, mean, {P, P, channels});
    index.std_ = ops::load_parameter<T>(file, std, {P, P, channels});
    auto check_finite = [&](const Buffer<T>& values, const std::string& name) {
      for (std::size_t i = 0; i < values.size(); ++i)
        if (!std::isfinite(double(values[i])))
          throw Error(file.path() + ": tensor '" + name + "' holds a non-finite value at element " + std::to_string(i));
    };
    check_finite(index.codes_, codes);
    check_finite(index.mean_, mean);
    for (std::size_t i = 0; i < index.std_.size(); ++i)
      if (!(index.std_[i] > T(0)) || !std::isfinite(double(index.std_[i])))
        throw Error(file.path() + ": tensor '" + std + "' holds " + std::to_string(double(index.std_[i])) + " at element " +
                    std::to_string(i) + ", a standard deviation must be positive and finite");
    return index;
  }

  // An index over copies of caller-owned arrays (J x P x P x C codes, P x P x C mean and std): benchmarks, tests.
  static PixelIndex from_arrays(const T* codes, const T* mean, const T* std, Index count, Index cells, Index channels,
                                Index pool, double depth_clip = 0) {
    PixelIndex index(count, cells, channels, pool, depth_clip);
    const Index n = index.code_values();
    index.codes_.assign(codes, codes + count * n);
    index.mean_.assign(mean, mean + n);
    index.std_.assign(std, std + n);
    return index;
  }

  Index code_values() const { return cells * cells * channels; }  // of one code

  // image: the preprocessed network input (S x S x C, RGB in [0, 1], depth in metres, not centred) -> code: its
  // standardised P x P x C cells. No allocation.
  void encode(const T* image, T* code) const noexcept {
    const Index side = cells * pool, C = channels, n = code_values();
    const bool clip = depth_clip > 0 && C == kRgbdChannels;
    for (Index i = 0; i < n; ++i) code[i] = T(0);
    for (Index y = 0; y < side; ++y)
      for (Index x = 0; x < side; ++x) {
        const T* in = image + (y * side + x) * C;
        T* out = code + ((y / pool) * cells + x / pool) * C;
        for (Index c = 0; c < C; ++c) out[c] += clip && c == kRgbChannels ? std::min(in[c], T(depth_clip)) : in[c];
      }
    const T scale = T(1) / T(pool * pool);
    for (Index i = 0; i < n; ++i) code[i] = (code[i] * scale - mean_[static_cast<std::size_t>(i)]) / std_[static_cast<std::size_t>(i)];
  }

  // The k entries nearest the code, best first, ties to the lower index; `all` (J values) receives every entry's
  // distance. Bit-identical for any thread count (mean_squared_differences).
  void search(const T* code, Index k, Index* indices, T* distances, T* all) const noexcept {
    mean_squared_differences(codes_.data(), count, code_values(), code, all);
    select_nearest(all, count, k, indices, distances);
  }

 private:
  PixelIndex(Index count_, Index cells_, Index channels_, Index pool_, double depth_clip_)
      : count(count_), cells(cells_), channels(channels_), pool(pool_), depth_clip(depth_clip_) {}

  Buffer<T> codes_;  // J x P x P x C
  Buffer<T> mean_, std_;  // P x P x C
};

}  // namespace r2diff
