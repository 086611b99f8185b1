// The k smallest of a list of distances, best first: the serial selection every retrieval index ends with, and
// the distance both mean rules rank their codes by.
#pragma once

#include <limits>

#include "r2diff/tensor.hpp"
#include "r2diff/thread_pool.hpp"

namespace r2diff {

// indices[0..k) and distances[0..k) receive the k smallest of values[0..count), increasing, ties to the lower
// index; slots beyond count hold -1 and infinity. A NaN never ranks. Allocates nothing.
template <typename T>
void select_nearest(const T* values, Index count, Index k, Index* indices, T* distances) noexcept {
  for (Index i = 0; i < k; ++i) {
    indices[i] = -1;
    distances[i] = std::numeric_limits<T>::infinity();
  }
  for (Index j = 0; j < count; ++j) {
    const T d = values[j];
    if (!(d < distances[k - 1])) continue;
    Index slot = k - 1;  // insertion keeps the list sorted; equal distances stay behind earlier entries
    while (slot > 0 && d < distances[slot - 1]) {
      distances[slot] = distances[slot - 1];
      indices[slot] = indices[slot - 1];
      --slot;
    }
    distances[slot] = d;
    indices[slot] = j;
  }
}

// all[j] = the mean squared difference between query and codes[j], for the `count` codes of `values` values each
// (count x values, row-major), on the current thread pool. Each distance is the same instructions wherever it
// runs, so the result is bit-identical for any thread count. Allocates nothing.
template <typename T>
void mean_squared_differences(const T* codes, Index count, Index values, const T* query, T* all) noexcept {
  const ConstVectorMap<T> q(query, values);
  parallel_for(count, values, [&](Index first, Index last) {
    for (Index j = first; j < last; ++j) all[j] = (ConstVectorMap<T>(codes + j * values, values) - q).squaredNorm() / T(values);
  });
}

}  // namespace r2diff
