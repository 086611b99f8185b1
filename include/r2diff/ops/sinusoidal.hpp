// The two sinusoid tables of the denoiser, computed in double and rounded once, as the reference does
// (in float, n * w loses up to 6e-5 at n = 1000).
#pragma once

#include <cmath>

#include "r2diff/tensor.hpp"

namespace r2diff::ops {

// Step embedding of noise step n, d values: [sin(n w_0) .. sin(n w_{h-1}), cos(n w_0) .. cos(n w_{h-1})],
// h = d / 2, w_i = exp(-i ln(max_period) / (h - 1)).
template <typename T>
void step_embedding(double n, Index d, double max_period, T* out) {
  const Index half = d / 2;
  for (Index i = 0; i < half; ++i) {
    const double w = std::exp(-static_cast<double>(i) * std::log(max_period) / static_cast<double>(half - 1));
    out[i] = static_cast<T>(std::sin(n * w));
    out[half + i] = static_cast<T>(std::cos(n * w));
  }
}

// The step embeddings of steps 0..count-1 as count rows of d, each equal to step_embedding(n, ...); the
// frequencies are computed once instead of once per step.
template <typename T>
void step_embeddings(Index count, Index d, double max_period, T* out) {
  const Index half = d / 2;
  for (Index i = 0; i < half; ++i) {
    const double w = std::exp(-static_cast<double>(i) * std::log(max_period) / static_cast<double>(half - 1));
    for (Index n = 0; n < count; ++n) {
      out[n * d + i] = static_cast<T>(std::sin(static_cast<double>(n) * w));
      out[n * d + half + i] = static_cast<T>(std::cos(static_cast<double>(n) * w));
    }
  }
}

// Position encoding of position p, d values, interleaved: pe[2i] = sin(p v_i), pe[2i+1] = cos(p v_i),
// v_i = exp(-2i ln(max_period) / d).
template <typename T>
void position_encoding(double p, Index d, double max_period, T* out) {
  for (Index i = 0; i < d / 2; ++i) {
    const double v = std::exp(-2.0 * static_cast<double>(i) * std::log(max_period) / static_cast<double>(d));
    out[2 * i] = static_cast<T>(std::sin(p * v));
    out[2 * i + 1] = static_cast<T>(std::cos(p * v));
  }
}

}  // namespace r2diff::ops
