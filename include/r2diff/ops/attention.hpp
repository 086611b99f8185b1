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
    attention.in_proj.weight = PackedWeight<T>::from_rows(
        load_parameter<T>(file, join(prefix, "in_proj_weight"), {3 * dim, dim}).data(), 3 * dim, dim);
    attention.in_proj.bias = load_parameter<T>(file, join(prefix, "in_proj_bias"), {3 * dim});
    attention.out_proj = Linear<T>::load(file, join(prefix, "out_proj"), dim, dim);
    return attention;
  }

  // Scratch for one call on `batch` sequences of `length` tokens.
  Index workspace_size(Index batch, Index length) const {
    const Index dh = dim / heads;
    return batch * length * 3 * dim + length * length + batch * length * dim + packed_size(length, dh) +
           packed_size(dh, length);
  }

  // x, y: (batch * length) x dim, sequence-major; y must not alias x.
  void operator()(const T* x, Index batch, Index length, T* y, T* workspace) const {
    const Index d = dim, dh = dim / heads;
    T* qkv = workspace;                        // (batch*length) x 3d
    T* scores = qkv + batch * length * 3 * d;  // length x length
    T* context = scores + length * length;     // (batch*length) x d
    T* keys = context + batch * length * d;    // K_h packed as the B of q K^T
    T* values = keys + packed_size(length, dh);  // V_h packed as the B of P V
    in_proj(x, batch * length, qkv);
    const T scale = T(1) / std::sqrt(T(dh));
    for (Index b = 0; b < batch; ++b) {
      T* base = qkv + b * length * 3 * d;
      for (Index r = 0; r < length; ++r)
        for (Index i = 0; i < d; ++i) base[r * 3 * d + i] *= scale;
      for (Index h = 0; h < heads; ++h) {
        const T* q = base + h * dh;
        pack_transposed(base + d + h * dh, length, dh, 3 * d, keys);
        pack(base + 2 * d + h * dh, length, dh, 3 * d, values);
        gemm_packed(q, 3 * d, keys, length, length, dh, static_cast<const T*>(nullptr), scores, length);
        softmax_rows(scores, length, length);
        gemm_packed(scores, length, values, length, dh, length, static_cast<const T*>(nullptr),
                    context + b * length * d + h * dh, d);
      }
    }
    out_proj(context, batch * length, y);
  }
};

}  // namespace r2diff::ops
