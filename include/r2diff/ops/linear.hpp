// Fully connected layer y = x W^T + b over the rows of x, weights in PyTorch's (out, in) layout.
#pragma once

#include <string>

#include "r2diff/ops/gemm.hpp"
#include "r2diff/ops/parameters.hpp"

namespace r2diff::ops {

template <typename T>
struct Linear {
  Index in = 0;
  Index out = 0;
  Buffer<T> weight;  // out x in
  Buffer<T> bias;    // out, or empty

  static Linear load(const SafetensorsFile& file, const std::string& prefix, Index in, Index out,
                     bool with_bias = true) {
    Linear layer;
    layer.in = in;
    layer.out = out;
    layer.weight = load_parameter<T>(file, join(prefix, "weight"), {out, in});
    if (with_bias) layer.bias = load_parameter<T>(file, join(prefix, "bias"), {out});
    return layer;
  }

  // x: rows x in, y: rows x out (must not alias x).
  void operator()(const T* x, Index rows, T* y) const {
    matmul_nt(x, weight.data(), bias.empty() ? nullptr : bias.data(), y, rows, out, in);
  }
};

}  // namespace r2diff::ops
