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

  // x: h x w x in, y: out_h x out_w x out. col2im gathers per output pixel (the input pixels and taps
  // that land on it, in increasing input order), so output rows split over the pool with no races.
  void operator()(const T* x, Index h, Index w, T* y, T* cols) const {
    const Index k = shape.kernel, s = shape.stride, cout = shape.out_channels;
    const Index oh = shape.out_size(h), ow = shape.out_size(w);
    weight.multiply(x, h * w, static_cast<const T*>(nullptr), cols);
    using Run = Eigen::Array<T, Eigen::Dynamic, 1>;
    parallel_for(oh, ow * k * k * cout / (s * s) + ow * cout, [&](Index first, Index last) {
      for (Index oy = first; oy < last; ++oy)
        for (Index ox = 0; ox < ow; ++ox) {
          Eigen::Map<Run> out(y + (oy * ow + ox) * cout, cout);
          if (bias.empty())
            out.setZero();
          else
            out = Eigen::Map<const Run>(bias.data(), cout);
          if (k == s && shape.padding == 0) {  // the decoder's 2x2 / stride 2: exactly one tap lands here
            if (oy / s < h && ox / s < w)
              out += Eigen::Map<const Run>(cols + (((oy / s) * w + ox / s) * k * k + (oy % s) * k + ox % s) * cout, cout);
            continue;
          }
          // Input row iy reaches oy through tap ky = oy + padding - iy * stride, when 0 <= ky < k.
          for (Index iy = std::max<Index>(0, (oy + shape.padding - k + s) / s); iy < h; ++iy) {
            const Index ky = oy + shape.padding - iy * s;
            if (ky < 0) break;
            if (ky >= k) continue;
            for (Index ix = std::max<Index>(0, (ox + shape.padding - k + s) / s); ix < w; ++ix) {
              const Index kx = ox + shape.padding - ix * s;
              if (kx < 0) break;
              if (kx >= k) continue;
              out += Eigen::Map<const Run>(cols + ((iy * w + ix) * k * k + ky * k + kx) * cout, cout);
            }
          }
        }
    });
  }
};

}  // namespace r2diff::ops
