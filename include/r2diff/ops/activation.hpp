// Element-wise activations, in place. GELU is the exact erf form, PyTorch's default. `activate` runs on
// the calling thread (the GEMM epilogue finishes one block with it); `apply` and `gelu` split long
// arrays over the current pool.
#pragma once

#include <Eigen/Core>
#include <algorithm>
#include <cmath>
#include <unsupported/Eigen/SpecialFunctions>

#include "r2diff/thread_pool.hpp"

namespace r2diff::ops {

enum class Activation { kGelu, kSilu, kRelu };

template <typename T>
void activate(Activation activation, T* x, Index n) {
  Eigen::Map<Eigen::Array<T, Eigen::Dynamic, 1>> v(x, n);
  switch (activation) {
    case Activation::kGelu:
      // Eigen's erf is vectorised for float (a rational approximation within a few ulp); double uses std::erf.
      v = T(0.5) * v * (T(1) + (v * T(0.70710678118654752440)).erf());
      break;
    case Activation::kSilu:
      for (Index i = 0; i < n; ++i) x[i] = x[i] / (T(1) + std::exp(-x[i]));
      break;
    case Activation::kRelu:
      for (Index i = 0; i < n; ++i) x[i] = std::max(x[i], T(0));
      break;
  }
}

template <typename T>
void apply(Activation activation, T* x, Index n) {
  parallel_for(n, 16, [&](Index begin, Index end) { activate(activation, x + begin, end - begin); });
}

template <typename T>
void gelu(T* x, Index n) {
  apply(Activation::kGelu, x, n);
}

// PReLU with one learned slope for all channels (PyTorch's default num_parameters = 1).
template <typename T>
void prelu(T* x, Index n, T slope) {
  for (Index i = 0; i < n; ++i) x[i] = x[i] >= T(0) ? x[i] : slope * x[i];
}

}  // namespace r2diff::ops
