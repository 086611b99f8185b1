// Element-wise activations, in place. GELU is the exact erf form, PyTorch's default.
#pragma once

#include <Eigen/Core>
#include <algorithm>
#include <cmath>
#include <unsupported/Eigen/SpecialFunctions>

#include "r2diff/thread_pool.hpp"

namespace r2diff::ops {

template <typename T>
void gelu(T* x, Index n) {
  const T inv_sqrt2 = T(0.70710678118654752440);
  // Eigen's erf is vectorised for float (a rational approximation within a few ulp); double uses std::erf.
  parallel_for(n, 16, [&](Index begin, Index end) {
    Eigen::Map<Eigen::Array<T, Eigen::Dynamic, 1>> v(x + begin, end - begin);
    v = T(0.5) * v * (T(1) + (v * inv_sqrt2).erf());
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
