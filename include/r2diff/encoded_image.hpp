// The encoder's output for one image: the S x S x C feature map (channels-last, r2diff/tensor.hpp) that
// retrieval, STE sampling and refinement read. The caller owns it and passes it to each stage, so which image a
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
  EncodedImage(Index side, Index channels)
      : side_(side), channels_(channels), values_(static_cast<std::size_t>(side * side * channels)) {}

  Index side() const noexcept { return side_; }
  Index channels() const noexcept { return channels_; }
  // Whether it holds a map of this shape: a model writes only into one of its own.
  bool fits(Index side, Index channels) const noexcept { return side_ == side && channels_ == channels; }
  const T* data() const noexcept { return values_.data(); }
  T* data() noexcept { return values_.data(); }

 private:
  Index side_ = 0, channels_ = 0;
  Buffer<T> values_;
};

}  // namespace r2diff
