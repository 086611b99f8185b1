// Stored RGB-D image -> network input (docs/model-format.md, Preprocessing): RGB / 255 and depth in
// metres, each averaged over f x f blocks (f = stored side / network side), channels-last S x S x 4; an
// RGB-only model's input is the RGB alone, S x S x 3, and no depth is read.
#pragma once

#include <cmath>
#include <cstdint>

#include "r2diff/status.hpp"
#include "r2diff/tensor.hpp"

namespace r2diff {

// Channels of the network image: RGB and depth, or an RGB-only model's colour (python/r2diff/model/config.py).
constexpr Index kRgbChannels = 3, kRgbdChannels = 4;

struct DepthRange {
  double min = 0.0;   // metres, inclusive
  double max = 1000.0;  // metres, inclusive: simulators put the background at the far plane (80 m in Meta-World)
};

template <typename T>
struct Preprocessor {
  Index stored_size = 0;   // side of the image the caller passes
  Index network_size = 0;  // S
  Index channels = kRgbdChannels;  // or kRgbChannels: RGB only

  Index factor() const { return stored_size / network_size; }
  bool reads_depth() const { return channels == kRgbdChannels; }

  // rgb: stored x stored x 3 (uint8), depth: stored x stored (metres; not read, and may be null, for RGB only).
  // Checks every pixel.
  Status validate(const std::uint8_t* rgb, const float* depth, Index height, Index width, DepthRange range) const {
    if (rgb == nullptr || (reads_depth() && depth == nullptr)) return Status::kInvalidArgument;
    if (height != stored_size || width != stored_size) return Status::kWrongImageSize;
    for (Index i = 0; reads_depth() && i < height * width; ++i) {
      if (!std::isfinite(depth[i])) return Status::kNonFinitePixel;
      if (depth[i] < range.min || depth[i] > range.max) return Status::kDepthOutOfRange;
    }
    return Status::kOk;
  }

  // out: network_size x network_size x channels. The caller validated the input.
  void operator()(const std::uint8_t* rgb, const float* depth, T* out) const {
    const Index f = factor(), S = network_size, W = stored_size, C = channels;
    const T inv_area = T(1) / T(f * f);
    for (Index y = 0; y < S; ++y)
      for (Index x = 0; x < S; ++x) {
        T sum[kRgbdChannels] = {0, 0, 0, 0};
        for (Index dy = 0; dy < f; ++dy)
          for (Index dx = 0; dx < f; ++dx) {
            const Index p = (y * f + dy) * W + (x * f + dx);
            for (Index c = 0; c < kRgbChannels; ++c) sum[c] += T(rgb[p * kRgbChannels + c]) / T(255);
            if (C == kRgbdChannels) sum[kRgbChannels] += T(depth[p]);
          }
        for (Index c = 0; c < C; ++c) out[(y * S + x) * C + c] = sum[c] * inv_area;
      }
  }
};

}  // namespace r2diff
