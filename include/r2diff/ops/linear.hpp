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

  // PREFIX.weight and PREFIX.bias, as nn.Linear names them.
  static Linear load(const SafetensorsFile& file, const std::string& prefix, Index in, Index out,
                     bool with_bias = true) {
    return load_tensors(file, join(prefix, "weight"), with_bias ? join(prefix, "bias") : std::string(), in, out);
  }

  // The weight (out x in) and bias (out; empty name: none) by tensor name. row_scale (out entries, or null)
  // multiplies row o of both before packing: a per-output scale folded in at load (a layer scale,
  // attention's 1 / sqrt(d_head)) costs nothing per call and equals scaling the output up to rounding.
  static Linear load_tensors(const SafetensorsFile& file, const std::string& weight_name, const std::string& bias_name,
                             Index in, Index out, const T* row_scale = nullptr) {
    Linear layer;
    layer.in = in;
    layer.out = out;
    auto weight = load_parameter<T>(file, weight_name, {out, in});
    if (!bias_name.empty()) layer.bias = load_parameter<T>(file, bias_name, {out});
    if (row_scale != nullptr) {
      for (Index o = 0; o < out; ++o) {
        for (Index i = 0; i < in; ++i) weight[static_cast<std::size_t>(o * in + i)] *= row_scale[o];
        if (!layer.bias.empty()) layer.bias[static_cast<std::size_t>(o)] *= row_scale[o];
      }
    }
    layer.weight = PackedWeight<T>::from_rows(weight.data(), out, in);
    return layer;
  }

  // x: rows x in, y: rows x out with row stride ldy (default out; must not alias x), finished by the
  // epilogue (activations, or y +=).
  void operator()(const T* x, Index rows, T* y, const Epilogue& epilogue = {}, Index ldy = 0) const {
    weight.multiply(x, rows, bias.empty() ? nullptr : bias.data(), y, epilogue, ldy);
  }
};

}  // namespace r2diff::ops
