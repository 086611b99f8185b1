// The pixels-mean rule's index (docs/model-format.md, retrieval): each training image as the network reads it
// (RGB / 255 and depth clipped at config.depth_clip, before any centring) averaged over pool x pool windows to
// P x P x C cells, P = S / pool, each cell standardised by its mean and standard deviation over the training
// images, which the file stores. A query is coded the same way, and an entry's distance is the mean squared
// difference of the two codes. The rule learns nothing, so it finds the demonstrations of scenes that look alike
// even where a learned encoder does not (docs/results/hard16).
#pragma once

#include <cmath>
#include <string>

#include "r2diff/nearest.hpp"
#include "r2diff/ops/avg_pool2d.hpp"
#include "r2diff/ops/parameters.hpp"

namespace r2diff {

template <typename T>
class PixelIndex {
 public:
  Index count = 0;     // J
  Index cells = 0;     // P: a code is P x P x channels
  Index channels = 0;  // C: the network's input channels (RGB-D or RGB)
  Index pool = 0;      // window side: P = S / pool

  PixelIndex() = default;

  // `codes`: J x P x P x C standardised codes; `mean`, `std`: P x P x C, each std positive.
  static PixelIndex load(const SafetensorsFile& file, const std::string& codes, const std::string& mean,
                         const std::string& std, Index count, Index image_size, Index channels, Index pool) {
    if (pool < 1 || image_size % pool != 0)
      throw Error(file.path() + ": retrieval.pool " + std::to_string(pool) + " does not divide the network image size " +
                  std::to_string(image_size));
    PixelIndex index(count, image_size / pool, channels, pool);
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
                                Index pool) {
    PixelIndex index(count, cells, channels, pool);
    const Index n = index.code_values();
    index.codes_.assign(codes, codes + count * n);
    index.mean_.assign(mean, mean + n);
    index.std_.assign(std, std + n);
    return index;
  }

  Index code_values() const { return cells * cells * channels; }  // of one code

  // image: the network input before centring (S x S x C, RGB in [0, 1], depth in metres, clipped by
  // ImageEncoder::clip_depth) -> code: its standardised P x P x C cells. No allocation.
  void encode(const T* image, T* code) const noexcept {
    ops::avg_pool2d(image, cells * pool, channels, pool, code);
    for (Index i = 0; i < code_values(); ++i)
      code[i] = (code[i] - mean_[static_cast<std::size_t>(i)]) / std_[static_cast<std::size_t>(i)];
  }

  // The k entries nearest the code, best first, ties to the lower index; `all` (J values) receives every entry's
  // distance. Bit-identical for any thread count (mean_squared_differences).
  void search(const T* code, Index k, Index* indices, T* distances, T* all) const noexcept {
    mean_squared_differences(codes_.data(), count, code_values(), code, all);
    select_nearest(all, count, k, indices, distances);
  }

 private:
  PixelIndex(Index count_, Index cells_, Index channels_, Index pool_)
      : count(count_), cells(cells_), channels(channels_), pool(pool_) {}

  Buffer<T> codes_;  // J x P x P x C
  Buffer<T> mean_, std_;  // P x P x C
};

}  // namespace r2diff
