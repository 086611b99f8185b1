// ConvNeXt block on a channels-last map, in place:
//   x += gamma * pwconv2(GELU(pwconv1(LayerNorm(dwconv7x7(x)))))
// gamma is folded into pwconv2's rows at load, and the GELU and the residual add run in the products'
// epilogues, so neither takes a pass over the map.
#pragma once

#include <string>

#include "r2diff/ops/activation.hpp"
#include "r2diff/ops/conv2d.hpp"
#include "r2diff/ops/layer_norm.hpp"
#include "r2diff/ops/linear.hpp"

namespace r2diff {

template <typename T>
struct ConvNeXtBlock {
  Index channels = 0;
  ops::Conv2d<T> dwconv;
  ops::LayerNorm<T> norm;
  ops::Linear<T> pwconv1, pwconv2;  // pwconv2 scaled by the layer scale gamma

  static ConvNeXtBlock load(const SafetensorsFile& file, const std::string& prefix, Index channels, double eps) {
    ConvNeXtBlock block;
    block.channels = channels;
    block.dwconv = ops::Conv2d<T>::load(file, ops::join(prefix, "dwconv"), {channels, channels, 7, 1, 3, channels});
    block.norm = ops::LayerNorm<T>::load(file, ops::join(prefix, "norm"), channels, eps);
    block.pwconv1 = ops::Linear<T>::load(file, ops::join(prefix, "pwconv1"), channels, 4 * channels);
    const auto gamma = ops::load_parameter<T>(file, ops::join(prefix, "gamma"), {channels});
    block.pwconv2 = ops::Linear<T>::load_tensors(file, ops::join(prefix, "pwconv2.weight"), ops::join(prefix, "pwconv2.bias"),
                                                 4 * channels, channels, gamma.data());
    return block;
  }

  // Scratch for an h x w map: the depthwise output and the 4c-wide hidden layer.
  static Index workspace_size(Index h, Index w, Index channels) { return h * w * channels * 5; }

  void operator()(T* x, Index h, Index w, T* workspace) const {
    const Index pixels = h * w, c = channels;
    T* branch = workspace;               // pixels x c
    T* hidden = workspace + pixels * c;  // pixels x 4c
    dwconv(x, h, w, branch, nullptr);
    norm(branch, pixels, branch);
    pwconv1(branch, pixels, hidden, {ops::Activation::kGelu, false, std::nullopt});
    pwconv2(hidden, pixels, x, {std::nullopt, true, std::nullopt});
  }
};

}  // namespace r2diff
