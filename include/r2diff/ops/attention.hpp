// Multi-head self-attention with PyTorch nn.MultiheadAttention's parameters: a packed in-projection
// (3d x d, rows q | k | v), softmax(q k^T / sqrt(d_head)) v per head, then the out-projection.
#pragma once

#include <algorithm>
#include <cmath>
#include <string>
#include <vector>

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
    // The scores' 1 / sqrt(d_head) is folded into the q rows (the same product up to rounding), so no
    // pass over q is needed per call.
    std::vector<T> q_scale(static_cast<std::size_t>(3 * dim), T(1));
    std::fill_n(q_scale.begin(), dim, T(1) / std::sqrt(T(dim / heads)));
    attention.in_proj = Linear<T>::load_tensors(file, join(prefix, "in_proj_weight"), join(prefix, "in_proj_bias"), dim,
                                                3 * dim, q_scale.data());
    attention.out_proj = Linear<T>::load(file, join(prefix, "out_proj"), dim, dim);
    return attention;
  }

  // Scratch of one (sequence, head) pair: its scores, its packed K and V and its row sums, rounded up to
  // 64 bytes so that every pair's scores start equally aligned.
  Index head_scratch(Index length) const {
    const Index dh = dim / heads;
    return (length * length + packed_size(length, dh) + packed_size(dh, length) + length + 15) / 16 * 16;
  }

  // Scratch for one call on `batch` sequences of `length` tokens.
  Index workspace_size(Index batch, Index length) const {
    return batch * length * 3 * dim + batch * length * dim + batch * heads * head_scratch(length);
  }

  // x, y: (batch * length) x dim, sequence-major; y = SA(x), or y += SA(x) with an accumulating
  // epilogue. y may alias x: x is read only by the in-projection, before y is written.
  void operator()(const T* x, Index batch, Index length, T* y, T* workspace, const Epilogue& output = {}) const {
    const Index d = dim, dh = dim / heads;
    T* qkv = workspace;                        // (batch*length) x 3d
    T* context = qkv + batch * length * 3 * d;  // (batch*length) x d
    T* pairs = context + batch * length * d;    // batch * heads x head_scratch
    in_proj(x, batch * length, qkv);  // q comes out scaled by 1 / sqrt(d_head): folded in at load
    // The (sequence, head) pairs are independent: the pool splits them, one fork-join per call instead of
    // three per head (a fork-join costs about as much as a whole pair here). Each pair runs its products
    // serially, with the same instructions as when they were split, so results do not change.
    parallel_for(batch * heads, length * length * dh * 4, [&](Index first, Index last) {
      ThreadPool::Scope serial(nullptr);
      for (Index pair = first; pair < last; ++pair) {
        const Index b = pair / heads, h = pair % heads;
        const T* base = qkv + b * length * 3 * d;
        T* scores = pairs + pair * head_scratch(length);  // length x length
        T* keys = scores + length * length;                // K_h packed as the B of q K^T
        T* values = keys + packed_size(length, dh);        // V_h packed as the B of P V
        T* inverse_sums = values + packed_size(dh, length);  // 1 / each row's sum of exponentials
        pack_transposed(base + d + h * dh, length, dh, 3 * d, keys);
        pack(base + 2 * d + h * dh, length, dh, 3 * d, values);
        gemm_packed(base + h * dh, 3 * d, keys, length, length, dh, static_cast<const T*>(nullptr), scores, length);
        // softmax(S) V as diag(1 / row sums) (exp(S - row max) V): the scaling of dh values a row instead of
        // length.
        exp_rows(scores, length, length, inverse_sums);
        T* out = context + b * length * d + h * dh;
        gemm_packed(scores, length, values, length, dh, length, static_cast<const T*>(nullptr), out, d);
        for (Index t = 0; t < length; ++t)
          Eigen::Map<Eigen::Array<T, Eigen::Dynamic, 1>>(out + t * d, dh) *= inverse_sums[t];
      }
    });
    out_proj(context, batch * length, y, output);
  }
};

}  // namespace r2diff::ops
