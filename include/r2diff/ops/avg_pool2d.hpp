// Average pooling over non-overlapping window x window blocks of a channels-last map (torch's avg_pool2d with
// stride = kernel): what both mean rules' retrieval indexes code an image by.
#pragma once

#include "r2diff/tensor.hpp"

namespace r2diff::ops {

// in: side x side x channels, side a multiple of window -> out: (side / window)^2 x channels, each value its
// block's mean (summed, then scaled once). No allocation.
template <typename T>
void avg_pool2d(const T* in, Index side, Index channels, Index window, T* out) noexcept {
  const Index cells = side / window, values = cells * cells * channels;
  for (Index i = 0; i < values; ++i) out[i] = T(0);
  for (Index y = 0; y < side; ++y)
    for (Index x = 0; x < side; ++x) {
      const T* pixel = in + (y * side + x) * channels;
      T* cell = out + ((y / window) * cells + x / window) * channels;
      for (Index c = 0; c < channels; ++c) cell[c] += pixel[c];
    }
  const T scale = T(1) / T(window * window);
  for (Index i = 0; i < values; ++i) out[i] *= scale;
}

}  // namespace r2diff::ops
