// Element-wise activations, in place. GELU is the exact erf form, PyTorch's default.
#pragma once

#include <algorithm>
#include <cmath>

#include "r2diff/thread_pool.hpp"

namespace r2diff::ops {

template <typename T>
void gelu(T* x, Index n) {
  const T inv_sqrt2 = T(0.70710678118654752440);
  parallel_for(n, 16, [&](Index begin, Index end) {
    for (Index i = begin; i < end; ++i) x[i] = T(0.5) * x[i] * (T(1) + std::erf(x[i] * inv_sqrt2));
  });
}

template <typename T>
void silu(T* x, Index n) {
  for (Index i = 0; i < n; ++i) x[i] = x[i] / (T(1) + std::exp(-x[i]));
}

template <typename T>
void relu(T* x, Index n) {
  for (Index i = 0; i < n; ++i) x[i] = std::max(x[i], T(0));
}

// PReLU with one learned slope for all channels (PyTorch's default num_parameters = 1).
template <typename T>
void prelu(T* x, Index n, T slope) {
  for (Index i = 0; i < n; ++i) x[i] = x[i] >= T(0) ? x[i] : slope * x[i];
}

enum class Activation { kGelu, kSilu, kRelu };

template <typename T>
void apply(Activation activation, T* x, Index n) {
  switch (activation) {
    case Activation::kGelu: gelu(x, n); break;
    case Activation::kSilu: silu(x, n); break;
    case Activation::kRelu: relu(x, n); break;
  }
}

}  // namespace r2diff::ops
