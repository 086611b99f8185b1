// Multi-head self-attention with PyTorch nn.MultiheadAttention's parameters: a packed in-projection
// (3d x d, rows q | k | v), softmax(q k^T / sqrt(d_head)) v per head, then the out-projection.
#pragma once

#include <cmath>
#include <string>

#include "r2diff/ops/linear.hpp"
#include "r2diff/ops/softmax.hpp"

namespace r2diff::ops {

template <typename T>
struct SelfAttention {
  Index dim = 0;
  Index heads = 1;
  Linear<T> in_proj;   // d -> 3d
  Linear<T> out_proj;  // d -> d

  static SelfAttention load(const SafetensorsFile& file, const std::string& prefix, Index dim, Index heads) {
    if (heads <= 0 || dim % heads != 0)
      throw Error(prefix + ": model dimension " + std::to_string(dim) + " is not divisible by " +
                  std::to_string(heads) + " heads");
    SelfAttention attention;
    attention.dim = dim;
    attention.heads = heads;
    attention.in_proj.in = dim;
    attention.in_proj.out = 3 * dim;
    attention.in_proj.weight = load_parameter<T>(file, join(prefix, "in_proj_weight"), {3 * dim, dim});
    attention.in_proj.bias = load_parameter<T>(file, join(prefix, "in_proj_bias"), {3 * dim});
    attention.out_proj = Linear<T>::load(file, join(prefix, "out_proj"), dim, dim);
    return attention;
  }

  // Scratch for one call on `batch` sequences of `length` tokens.
  Index workspace_size(Index batch, Index length) const {
    return batch * length * 3 * dim + length * length + batch * length * dim;
  }

  // x, y: (batch * length) x dim, sequence-major; y must not alias x.
  void operator()(const T* x, Index batch, Index length, T* y, T* workspace) const {
    const Index d = dim, dh = dim / heads;
    T* qkv = workspace;                               // (batch*length) x 3d
    T* scores = qkv + batch * length * 3 * d;         // length x length
    T* context = scores + length * length;            // (batch*length) x d
    in_proj(x, batch * length, qkv);
    const T scale = T(1) / std::sqrt(T(dh));
    using Strided = Eigen::Map<const RowMatrix<T>, 0, Eigen::OuterStride<>>;
    using StridedOut = Eigen::Map<RowMatrix<T>, 0, Eigen::OuterStride<>>;
    for (Index b = 0; b < batch; ++b) {
      const T* base = qkv + b * length * 3 * d;
      for (Index h = 0; h < heads; ++h) {
        Strided q(base + h * dh, length, dh, Eigen::OuterStride<>(3 * d));
        Strided k(base + d + h * dh, length, dh, Eigen::OuterStride<>(3 * d));
        Strided v(base + 2 * d + h * dh, length, dh, Eigen::OuterStride<>(3 * d));
        MatrixMap<T> s(scores, length, length);
        s.noalias() = (q * scale) * k.transpose();
        softmax_rows(scores, length, length);
        StridedOut out(context + b * length * d + h * dh, length, dh, Eigen::OuterStride<>(d));
        out.noalias() = s * v;
      }
    }
    out_proj(context, batch * length, y);
  }
};

}  // namespace r2diff::ops
