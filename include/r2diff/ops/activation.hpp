// Element-wise activations, in place. GELU is the exact erf form, PyTorch's default. `activate` runs on
// the calling thread (the GEMM epilogue finishes one block with it); `apply` and `gelu` split long
// arrays over the current pool.
#pragma once

#include <Eigen/Core>
#include <algorithm>
#include <cmath>
#include <type_traits>
#include <unsupported/Eigen/SpecialFunctions>

#include "r2diff/thread_pool.hpp"

namespace r2diff::ops {

enum class Activation { kGelu, kSilu, kRelu };

// On any Eigen array of T, fixed-size or mapped: the GEMM epilogue finishes full-width blocks with
// fixed-size rows, which need no tail handling.
template <typename Values>
void activate_values(Activation activation, Values&& v) {
  using T = typename std::decay_t<Values>::Scalar;
  switch (activation) {
    case Activation::kGelu:
      // Eigen's erf is vectorised for float (a rational approximation within a few ulp); double uses std::erf.
      v = T(0.5) * v * (T(1) + (v * T(0.70710678118654752440)).erf());
      break;
    case Activation::kSilu:
      v = v / (T(1) + (-v).exp());
      break;
    case Activation::kRelu:
      v = v.max(T(0));
      break;
  }
}

template <typename T>
void activate(Activation activation, T* x, Index n) {
  activate_values(activation, Eigen::Map<Eigen::Array<T, Eigen::Dynamic, 1>>(x, n));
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
template <typename Values>
void prelu_values(Values&& v, typename std::decay_t<Values>::Scalar slope) {
  v = (v >= 0).select(v, slope * v);
}

template <typename T>
void prelu(T* x, Index n, T slope) {
  prelu_values(Eigen::Map<Eigen::Array<T, Eigen::Dynamic, 1>>(x, n), slope);
}

}  // namespace r2diff::ops
