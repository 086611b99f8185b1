// The k smallest of a list of distances, best first: the serial selection both retrieval indexes end with.
#pragma once

#include <limits>

#include "r2diff/tensor.hpp"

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

}  // namespace r2diff
