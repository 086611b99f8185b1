// 2-D convolution on channels-last maps with zero padding: dense (groups = 1) by im2col + GEMM, and
// depthwise (groups = channels) by a direct loop whose inner run is the contiguous channel vector.
#pragma once

#include <Eigen/Core>
#include <algorithm>
#include <cassert>
#include <string>

#include "r2diff/error.hpp"
#include "r2diff/ops/gemm.hpp"
#include "r2diff/ops/parameters.hpp"

namespace r2diff::ops {

struct Conv2dShape {
  Index in_channels = 0;
  Index out_channels = 0;
  Index kernel = 1;
  Index stride = 1;
  Index padding = 0;
  Index groups = 1;

  Index out_size(Index in) const { return (in + 2 * padding - kernel) / stride + 1; }
  bool depthwise() const { return groups > 1; }
  // A 1x1 stride-1 convolution needs no im2col: the map already is the matrix.
  bool pointwise() const { return kernel == 1 && stride == 1 && padding == 0; }
};

template <typename T>
struct Conv2d {
  Conv2dShape shape;
  // Dense: out x (kernel * kernel * in), columns ordered (ky, kx, ci) like the im2col rows.
  // Depthwise: (kernel * kernel) x channels, so the channel run is contiguous.
  Buffer<T> weight;         // depthwise only
  PackedWeight<T> packed;   // dense only: the rows above, packed for the GEMM
  Buffer<T> bias;

  static Conv2d load(const SafetensorsFile& file, const std::string& prefix, const Conv2dShape& shape,
                     bool with_bias = true) {
    const Index k = shape.kernel;
    if (shape.groups != 1 && !(shape.groups == shape.in_channels && shape.groups == shape.out_channels))
      throw Error(prefix + ": only dense (groups = 1) and depthwise convolutions are supported");
    Conv2d conv;
    conv.shape = shape;
    const Index cin_per_group = shape.in_channels / shape.groups;
    const auto torch_weight =
        load_parameter<T>(file, join(prefix, "weight"), {shape.out_channels, cin_per_group, k, k});  // (out, in/g, ky, kx)
    conv.weight.resize(torch_weight.size());
    for (Index o = 0; o < shape.out_channels; ++o)
      for (Index c = 0; c < cin_per_group; ++c)
        for (Index ky = 0; ky < k; ++ky)
          for (Index kx = 0; kx < k; ++kx) {
            const T w = torch_weight[static_cast<std::size_t>(((o * cin_per_group + c) * k + ky) * k + kx)];
            const Index dst = shape.depthwise() ? (ky * k + kx) * shape.out_channels + o
                                                : o * (k * k * cin_per_group) + (ky * k + kx) * cin_per_group + c;
            conv.weight[static_cast<std::size_t>(dst)] = w;
          }
    if (!shape.depthwise()) {
      conv.packed = PackedWeight<T>::from_rows(conv.weight.data(), shape.out_channels, k * k * cin_per_group);
      conv.weight = Buffer<T>();
    }
    if (with_bias) conv.bias = load_parameter<T>(file, join(prefix, "bias"), {shape.out_channels});
    return conv;
  }

  // Scratch the dense path needs for an h x w input (the im2col matrix); zero for depthwise.
  Index workspace_size(Index h, Index w) const {
    if (shape.depthwise() || shape.pointwise()) return 0;
    return shape.out_size(h) * shape.out_size(w) * shape.kernel * shape.kernel * shape.in_channels;
  }

  // x: h x w x in, y: out_h x out_w x out (must not alias x). A dense convolution finishes its output in the
  // GEMM's epilogue (e.g. the stem's GELU, without a pass of its own); a depthwise one takes none.
  void operator()(const T* x, Index h, Index w, T* y, T* workspace, const Epilogue& epilogue = {}) const {
    if (shape.depthwise()) {
      assert(!epilogue.activation && !epilogue.accumulate && !epilogue.prelu_slope);
      depthwise(x, h, w, y);
    } else {
      dense(x, h, w, y, workspace, epilogue);
    }
  }

 private:
  void dense(const T* x, Index h, Index w, T* y, T* cols, const Epilogue& epilogue) const {
    const Index k = shape.kernel, cin = shape.in_channels;
    const Index oh = shape.out_size(h), ow = shape.out_size(w);
    const Index row_len = k * k * cin;
    if (shape.pointwise()) {
      packed.multiply(x, oh * ow, bias.empty() ? nullptr : bias.data(), y, epilogue);
      return;
    }
    parallel_for(oh, ow * row_len, [&](Index first, Index last) {
      for (Index oy = first; oy < last; ++oy)
        for (Index ox = 0; ox < ow; ++ox) {
          T* row = cols + (oy * ow + ox) * row_len;
          for (Index ky = 0; ky < k; ++ky) {
            const Index iy = oy * shape.stride - shape.padding + ky;
            for (Index kx = 0; kx < k; ++kx) {
              const Index ix = ox * shape.stride - shape.padding + kx;
              T* dst = row + (ky * k + kx) * cin;
              if (iy < 0 || iy >= h || ix < 0 || ix >= w)
                std::fill(dst, dst + cin, T(0));
              else
                std::copy(x + (iy * w + ix) * cin, x + (iy * w + ix + 1) * cin, dst);
            }
          }
        }
    });
    packed.multiply(cols, oh * ow, bias.empty() ? nullptr : bias.data(), y, epilogue);
  }

  // Output rows are split over the pool. Each output's channels are summed in registers over the k x k taps,
  // kChunk channels at a time; away from the left and right borders kBlock outputs of a row are summed
  // together, so that a weight vector is loaded once per kBlock outputs. An output is stored once (a plain
  // loop over the channels re-read and re-wrote it at every tap, and the compiler vectorised that only 128
  // bits wide on some CPUs' tuning).
  static constexpr Index kChunk = 8, kBlock = 4;
  using Chunk = Eigen::Array<T, kChunk, 1>;

  void depthwise(const T* x, Index h, Index w, T* y) const {
    const Index k = shape.kernel, c = shape.out_channels, stride = shape.stride, pad = shape.padding;
    const Index oh = shape.out_size(h), ow = shape.out_size(w);
    // Outputs [inner_begin, inner_end) read no column outside the map.
    const Index inner_begin = std::min(ow, (pad + stride - 1) / stride);
    const Index inner_end = std::max(inner_begin, std::min(ow, (w - k + pad) / stride + 1));
    parallel_for(oh, ow * k * k * c, [&](Index first, Index last) {
      for (Index oy = first; oy < last; ++oy) {
        T* row = y + oy * ow * c;
        Index ox = 0;
        for (; ox < inner_begin; ++ox) depthwise_output(x, h, w, oy, ox, row + ox * c);
        for (; ox + kBlock <= inner_end; ox += kBlock) depthwise_block(x, h, w, oy, ox, row + ox * c);
        for (; ox < ow; ++ox) depthwise_output(x, h, w, oy, ox, row + ox * c);
      }
    });
  }

  // kBlock outputs (oy, ox..ox + kBlock - 1), none of which reads a column outside the map.
  void depthwise_block(const T* x, Index h, Index w, Index oy, Index ox, T* out) const {
    const Index k = shape.kernel, c = shape.out_channels, stride = shape.stride;
    const Index full = c / kChunk * kChunk;
    for (Index ch = 0; ch < full; ch += kChunk) {
      const Chunk start = bias.empty() ? Chunk::Zero() : Chunk(Eigen::Map<const Chunk>(bias.data() + ch));
      Chunk acc[kBlock];
      for (Index j = 0; j < kBlock; ++j) acc[j] = start;
      for (Index ky = 0; ky < k; ++ky) {
        const Index iy = oy * stride - shape.padding + ky;
        if (iy < 0 || iy >= h) continue;
        const T* in = x + (iy * w + ox * stride - shape.padding) * c + ch;
        const T* wk = weight.data() + ky * k * c + ch;
        for (Index kx = 0; kx < k; ++kx) {
          const Chunk wv = Eigen::Map<const Chunk>(wk + kx * c);
          for (Index j = 0; j < kBlock; ++j) acc[j] += Eigen::Map<const Chunk>(in + (j * stride + kx) * c) * wv;
        }
      }
      for (Index j = 0; j < kBlock; ++j) Eigen::Map<Chunk>(out + j * c + ch) = acc[j];
    }
    if (full < c)
      for (Index j = 0; j < kBlock; ++j) depthwise_channels(x, h, w, oy, ox + j, full, out + j * c);
  }

  // f(input pixel, its tap's weights) for each tap of the output at (oy, ox) that lies inside the map.
  template <typename F>
  void for_each_tap(const T* x, Index h, Index w, Index oy, Index ox, F&& f) const {
    const Index k = shape.kernel, c = shape.out_channels;
    for (Index ky = 0; ky < k; ++ky) {
      const Index iy = oy * shape.stride - shape.padding + ky;
      if (iy < 0 || iy >= h) continue;
      for (Index kx = 0; kx < k; ++kx) {
        const Index ix = ox * shape.stride - shape.padding + kx;
        if (ix >= 0 && ix < w) f(x + (iy * w + ix) * c, weight.data() + (ky * k + kx) * c);
      }
    }
  }

  // The output at (oy, ox), skipping the taps outside the map.
  void depthwise_output(const T* x, Index h, Index w, Index oy, Index ox, T* out) const {
    const Index full = shape.out_channels / kChunk * kChunk;
    for (Index ch = 0; ch < full; ch += kChunk) {
      Chunk acc = bias.empty() ? Chunk::Zero() : Chunk(Eigen::Map<const Chunk>(bias.data() + ch));
      for_each_tap(x, h, w, oy, ox, [&](const T* in, const T* wk) {
        acc += Eigen::Map<const Chunk>(in + ch) * Eigen::Map<const Chunk>(wk + ch);
      });
      Eigen::Map<Chunk>(out + ch) = acc;
    }
    depthwise_channels(x, h, w, oy, ox, full, out);
  }

  // Channels [first, c) of the output at (oy, ox), one at a time.
  void depthwise_channels(const T* x, Index h, Index w, Index oy, Index ox, Index first, T* out) const {
    const Index c = shape.out_channels;
    for (Index i = first; i < c; ++i) out[i] = bias.empty() ? T(0) : bias[static_cast<std::size_t>(i)];
    for_each_tap(x, h, w, oy, ox, [&](const T* in, const T* wk) {
      for (Index i = first; i < c; ++i) out[i] += in[i] * wk[i];
    });
  }
};

}  // namespace r2diff::ops
