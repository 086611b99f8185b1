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
  PackedWeight<T> weight;  // out x in, packed for the GEMM
  Buffer<T> bias;          // out, or empty

  static Linear load(const SafetensorsFile& file, const std::string& prefix, Index in, Index out,
                     bool with_bias = true) {
    Linear layer;
    layer.in = in;
    layer.out = out;
    layer.weight = PackedWeight<T>::from_rows(load_parameter<T>(file, join(prefix, "weight"), {out, in}).data(), out, in);
    if (with_bias) layer.bias = load_parameter<T>(file, join(prefix, "bias"), {out});
    return layer;
  }

  // x: rows x in, y: rows x out with row stride ldy (default out; must not alias x), finished by the
  // epilogue (activations, or y +=).
  void operator()(const T* x, Index rows, T* y, const Epilogue& epilogue = {}, Index ldy = 0) const {
    weight.multiply(x, rows, bias.empty() ? nullptr : bias.data(), y, epilogue, ldy);
  }
};

}  // namespace r2diff::ops
