// Spatially-aligned Temporal Encoding: the feature map F sampled bilinearly at the image position of
// every state of a normalised motion. (u, v) reach grid_sample coordinates by the affine map the model
// file stores (grid_scale, grid_offset: normaliser and down-sampling folded in).
#pragma once

#include <string>

#include "r2diff/ops/grid_sample.hpp"
#include "r2diff/ops/parameters.hpp"

namespace r2diff {

template <typename T>
struct SteEncoding {
  Index map_size = 0;  // F is map_size x map_size x channels
  Index channels = 0;
  T scale[2] = {T(1), T(1)};
  T offset[2] = {T(0), T(0)};

  static SteEncoding load(const SafetensorsFile& file, const std::string& prefix, Index map_size, Index channels) {
    SteEncoding ste;
    ste.map_size = map_size;
    ste.channels = channels;
    const auto scale = ops::load_parameter<T>(file, ops::join(prefix, "grid_scale"), {2});
    const auto offset = ops::load_parameter<T>(file, ops::join(prefix, "grid_offset"), {2});
    for (int i = 0; i < 2; ++i) {
      ste.scale[i] = scale[static_cast<std::size_t>(i)];
      ste.offset[i] = offset[static_cast<std::size_t>(i)];
    }
    return ste;
  }

  // motion: states x 10 (normalised; u, v first), features: states x channels.
  void operator()(const T* feature_map, const T* motion, Index states, Index state_dim, T* features) const {
    for (Index t = 0; t < states; ++t) {
      const T gx = scale[0] * motion[t * state_dim] + offset[0];
      const T gy = scale[1] * motion[t * state_dim + 1] + offset[1];
      ops::grid_sample_point(feature_map, map_size, map_size, channels, gx, gy, ops::Padding::kZeros,
                             features + t * channels);
    }
  }
};

}  // namespace r2diff
