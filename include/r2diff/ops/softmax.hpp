// Numerically stable softmax over each row, in place.
#pragma once

#include <Eigen/Core>

#include "r2diff/thread_pool.hpp"

namespace r2diff::ops {

// The exponentials go through Eigen's vectorised exp (scalar std::exp dominated the attention), 16 at a
// time with their sum in the same pass.
template <typename T>
void softmax_row(T* x, Index n) {
  using Values = Eigen::Map<Eigen::Array<T, Eigen::Dynamic, 1>>;
  constexpr Index kLanes = 16;
  using Chunk = Eigen::Array<T, kLanes, 1>;
  const T max = Values(x, n).maxCoeff();
  Chunk partial = Chunk::Zero();
  Index i = 0;
  for (; i + kLanes <= n; i += kLanes) {
    Eigen::Map<Chunk> v(x + i);
    v = (v - max).exp();
    partial += v;
  }
  Values tail(x + i, n - i);
  tail = (tail - max).exp();
  Values(x, n) *= T(1) / (partial.sum() + tail.sum());
}

template <typename T>
void softmax_rows(T* x, Index rows, Index cols) {
  parallel_for(rows, cols * 16, [&](Index begin, Index end) {
    for (Index r = begin; r < end; ++r) softmax_row(x + r * cols, cols);
  });
}

}  // namespace r2diff::ops
