// 1-D convolution along a sequence, zero padded to keep its length (nn.Conv1d(in, out, k, padding=k // 2) with
// an odd k), over sequences held as rows (length x in channels, the engine's token layout). The k neighbouring
// rows of each position are gathered into one row of k x in values (im2col) and multiplied by the weights in
// one product, so the epilogue can add the result into existing rows.
#pragma once

#include <algorithm>
#include <string>

#include "r2diff/ops/linear.hpp"

namespace r2diff::ops {

template <typename T>
struct Conv1d {
  Index in = 0;
  Index out = 0;
  Index kernel = 0;
  Linear<T> product;  // out x (kernel * in); column j * in + c holds tap j of input channel c

  // PREFIX.weight (out, in, kernel) and PREFIX.bias (out), as nn.Conv1d names them.
  static Conv1d load(const SafetensorsFile& file, const std::string& prefix, Index in, Index out, Index kernel) {
    if (kernel <= 0 || kernel % 2 == 0)
      throw Error(prefix + ": a length-preserving 1-D convolution needs an odd kernel, got " + std::to_string(kernel));
    Conv1d conv;
    conv.in = in;
    conv.out = out;
    conv.kernel = kernel;
    const auto weight = load_parameter<T>(file, join(prefix, "weight"), {out, in, kernel});
    Buffer<T> rows(static_cast<std::size_t>(out * kernel * in));
    for (Index o = 0; o < out; ++o)
      for (Index c = 0; c < in; ++c)
        for (Index j = 0; j < kernel; ++j)
          rows[static_cast<std::size_t>((o * kernel + j) * in + c)] = weight[static_cast<std::size_t>((o * in + c) * kernel + j)];
    conv.product.in = kernel * in;
    conv.product.out = out;
    conv.product.weight = PackedWeight<T>::from_rows(rows.data(), out, kernel * in);
    conv.product.bias = load_parameter<T>(file, join(prefix, "bias"), {out});
    return conv;
  }

  // Scratch entries for `batch` sequences of `length` positions.
  Index workspace_size(Index batch, Index length) const { return batch * length * kernel * in; }

  // x: batch sequences of length x in; y: batch * length rows of out, finished by the epilogue (y += with
  // accumulate). y must not alias x or the workspace.
  void operator()(const T* x, Index batch, Index length, T* y, T* workspace, const Epilogue& epilogue = {}) const {
    const Index half = kernel / 2, width = kernel * in;
    for (Index b = 0; b < batch; ++b) {
      const T* sequence = x + b * length * in;
      for (Index t = 0; t < length; ++t) {
        T* column = workspace + (b * length + t) * width;
        for (Index j = 0; j < kernel; ++j) {
          const Index source = t + j - half;
          if (source < 0 || source >= length)
            std::fill(column + j * in, column + (j + 1) * in, T(0));
          else
            std::copy(sequence + source * in, sequence + (source + 1) * in, column + j * in);
        }
      }
    }
    product(workspace, batch * length, y, epilogue);
  }
};

}  // namespace r2diff::ops
