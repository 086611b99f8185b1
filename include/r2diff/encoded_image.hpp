// The encoder's output for one image: the S x S x C feature map (channels-last, r2diff/tensor.hpp) that
// retrieval, STE sampling and refinement read, and, for a model under the pixels-mean rule, the image's pixel
// code (r2diff/pixel_index.hpp) that its retrieval reads. The caller owns it and passes it to each stage, so which image a
// stage works on is an argument, never the model's memory of its last call; Model::make_encoded_image sizes
// one once, and any number of them (one per camera, say) serve one model.
#pragma once

#include <cstddef>

#include "r2diff/tensor.hpp"

namespace r2diff {

template <typename T>
class EncodedImage {
 public:
  EncodedImage() = default;
  EncodedImage(Index side, Index channels, Index code_values = 0)
      : side_(side), channels_(channels), values_(static_cast<std::size_t>(side * side * channels)),
        code_(static_cast<std::size_t>(code_values)) {}

  Index side() const noexcept { return side_; }
  Index channels() const noexcept { return channels_; }
  // Whether it holds a map of this shape and a pixel code of this size: a model writes only into one of its own.
  bool fits(Index side, Index channels, Index code_values) const noexcept {
    return side_ == side && channels_ == channels && static_cast<Index>(code_.size()) == code_values;
  }
  const T* data() const noexcept { return values_.data(); }
  T* data() noexcept { return values_.data(); }
  const T* pixel_code() const noexcept { return code_.data(); }
  T* pixel_code() noexcept { return code_.data(); }

 private:
  Index side_ = 0, channels_ = 0;
  Buffer<T> values_;
  Buffer<T> code_;  // empty unless the model retrieves by pixels
};

}  // namespace r2diff
