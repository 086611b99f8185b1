// STE retrieval (paper §STE retrieval): the training motions and their STE features; a query image's
// feature map is sampled along every stored motion and compared with that motion's own features.
// Cost is linear in the number of entries J; one T x C scratch row is all it needs.
#pragma once

#include <cmath>
#include <limits>
#include <string>

#include "r2diff/ste_sampler.hpp"

namespace r2diff {

template <typename T>
struct RetrievalIndex {
  Index count = 0;    // J
  Index states = 0;   // T
  Index channels = 0; // C
  Buffer<T> motions;  // J x T x 10, normalised
  Buffer<T> features; // J x T x C

  static RetrievalIndex load(const SafetensorsFile& file, Index count, Index states, Index channels) {
    RetrievalIndex index;
    index.count = count;
    index.states = states;
    index.channels = channels;
    if (count < 1) throw Error(file.path() + ": the retrieval index is empty");
    index.motions = ops::load_parameter<T>(file, "retrieval.motions", {count, states, 10});
    index.features = ops::load_parameter<T>(file, "retrieval.features", {count, states, channels});
    return index;
  }

  const T* motion(Index j) const { return motions.data() + j * states * 10; }

  // The k nearest entries, best first (ties to the lower index). scratch: T x C.
  void search(const SteSampler<T>& sampler, const T* feature_map, Index k, Index* indices, T* distances,
              T* scratch) const {
    for (Index i = 0; i < k; ++i) {
      indices[i] = -1;
      distances[i] = std::numeric_limits<T>::infinity();
    }
    const Index n = states * channels;
    for (Index j = 0; j < count; ++j) {
      sampler(feature_map, motion(j), states, 10, scratch);
      const T* stored = features.data() + j * n;
      T sum = 0;
      for (Index i = 0; i < n; ++i) sum += (stored[i] - scratch[i]) * (stored[i] - scratch[i]);
      const T distance = std::sqrt(sum);
      if (!(distance < distances[k - 1])) continue;
      Index slot = k - 1;  // insertion keeps the list sorted; equal distances stay behind earlier entries
      while (slot > 0 && distance < distances[slot - 1]) {
        distances[slot] = distances[slot - 1];
        indices[slot] = indices[slot - 1];
        --slot;
      }
      distances[slot] = distance;
      indices[slot] = j;
    }
  }
};

}  // namespace r2diff
