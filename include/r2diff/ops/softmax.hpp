// Numerically stable softmax over each row, in place.
#pragma once

#include <algorithm>
#include <cmath>

#include "r2diff/thread_pool.hpp"

namespace r2diff::ops {

template <typename T>
void softmax_rows(T* x, Index rows, Index cols) {
  parallel_for(rows, cols * 16, [&](Index begin, Index end) {
    for (Index r = begin; r < end; ++r) {
      T* row = x + r * cols;
      const T peak = *std::max_element(row, row + cols);
      T sum = 0;
      for (Index i = 0; i < cols; ++i) {
        row[i] = std::exp(row[i] - peak);
        sum += row[i];
      }
      const T inv = T(1) / sum;
      for (Index i = 0; i < cols; ++i) row[i] *= inv;
    }
  });
}

}  // namespace r2diff::ops
