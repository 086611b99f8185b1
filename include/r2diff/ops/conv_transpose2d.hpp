// Transposed 2-D convolution on channels-last maps (the decoder's learned upsampling): one GEMM gives
// every input pixel's kernel-sized contribution, then col2im adds them into the output.
#pragma once

#include <algorithm>
#include <string>

#include "r2diff/ops/gemm.hpp"
#include "r2diff/ops/parameters.hpp"

namespace r2diff::ops {

struct ConvTranspose2dShape {
  Index in_channels = 0;
  Index out_channels = 0;
  Index kernel = 2;
  Index stride = 2;
  Index padding = 0;
  Index output_padding = 0;

  Index out_size(Index in) const { return (in - 1) * stride - 2 * padding + kernel + output_padding; }
};

template <typename T>
struct ConvTranspose2d {
  ConvTranspose2dShape shape;
  PackedWeight<T> weight;  // rows (ky, kx, out), columns in: packed for the GEMM
  Buffer<T> bias;

  static ConvTranspose2d load(const SafetensorsFile& file, const std::string& prefix,
                              const ConvTranspose2dShape& shape, bool with_bias = true) {
    const Index k = shape.kernel, cin = shape.in_channels, cout = shape.out_channels;
    ConvTranspose2d conv;
    conv.shape = shape;
    const auto torch_weight = load_parameter<T>(file, join(prefix, "weight"), {cin, cout, k, k});  // (in, out, ky, kx)
    Buffer<T> rows(torch_weight.size());
    for (Index i = 0; i < cin; ++i)
      for (Index o = 0; o < cout; ++o)
        for (Index ky = 0; ky < k; ++ky)
          for (Index kx = 0; kx < k; ++kx)
            rows[static_cast<std::size_t>(((ky * k + kx) * cout + o) * cin + i)] =
                torch_weight[static_cast<std::size_t>(((i * cout + o) * k + ky) * k + kx)];
    conv.weight = PackedWeight<T>::from_rows(rows.data(), k * k * cout, cin);
    if (with_bias) conv.bias = load_parameter<T>(file, join(prefix, "bias"), {cout});
    return conv;
  }

  Index workspace_size(Index h, Index w) const { return h * w * shape.kernel * shape.kernel * shape.out_channels; }

  // x: h x w x in, y: out_h x out_w x out.
  void operator()(const T* x, Index h, Index w, T* y, T* cols) const {
    const Index k = shape.kernel, cout = shape.out_channels;
    const Index oh = shape.out_size(h), ow = shape.out_size(w);
    weight.multiply(x, h * w, static_cast<const T*>(nullptr), cols);
    for (Index p = 0; p < oh * ow; ++p) {
      T* out = y + p * cout;
      if (bias.empty())
        std::fill(out, out + cout, T(0));
      else
        std::copy(bias.begin(), bias.end(), out);
    }
    for (Index iy = 0; iy < h; ++iy)
      for (Index ix = 0; ix < w; ++ix) {
        const T* contribution = cols + (iy * w + ix) * k * k * cout;
        for (Index ky = 0; ky < k; ++ky) {
          const Index oy = iy * shape.stride - shape.padding + ky;
          if (oy < 0 || oy >= oh) continue;
          for (Index kx = 0; kx < k; ++kx) {
            const Index ox = ix * shape.stride - shape.padding + kx;
            if (ox < 0 || ox >= ow) continue;
            T* out = y + (oy * ow + ox) * cout;
            const T* src = contribution + (ky * k + kx) * cout;
            for (Index o = 0; o < cout; ++o) out[o] += src[o];
          }
        }
      }
  }
};

}  // namespace r2diff::ops
