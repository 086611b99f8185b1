// Numerically stable softmax over each row, in place.
#pragma once

#include <Eigen/Core>

#include "r2diff/thread_pool.hpp"

namespace r2diff::ops {

// The exponentials go through Eigen's vectorised exp: scalar std::exp dominated the attention.
template <typename T>
void softmax_rows(T* x, Index rows, Index cols) {
  parallel_for(rows, cols * 16, [&](Index begin, Index end) {
    for (Index r = begin; r < end; ++r) {
      Eigen::Map<Eigen::Array<T, Eigen::Dynamic, 1>> row(x + r * cols, cols);
      row = (row - row.maxCoeff()).exp();
      row *= T(1) / row.sum();
    }
  });
}

}  // namespace r2diff::ops
