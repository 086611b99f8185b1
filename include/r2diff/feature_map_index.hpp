// Whole-feature-map retrieval (the paper's MSE retrieval) on average-pooled maps: each training image's
// feature map F (S x S x C) pooled over pool x pool windows to P x P x C cells, P = S / pool, and a query's
// map pooled the same way; an entry's distance is the mean squared difference over the P x P x C values.
// The model file's retrieval rule "feature-map-mean" refines the mean of the k nearest entries' motions
// (docs/model-format.md). Pooling keeps the index small (J x 8 x 8 x C instead of J x S x S x C) and ranks the
// training images as the full maps do (docs/results/retrieval-mean).
#pragma once

#include <string>
#include <vector>

#include "r2diff/nearest.hpp"
#include "r2diff/ops/avg_pool2d.hpp"
#include "r2diff/ops/parameters.hpp"

namespace r2diff {

template <typename T>
class FeatureMapIndex {
 public:
  Index count = 0;     // J
  Index cells = 0;     // P: the pooled map is P x P x channels
  Index channels = 0;  // C
  Index pool = 0;      // window side: P = S / pool

  FeatureMapIndex() = default;

  // `name` holds J x P x P x C float values (channels-last, as the engine's feature map).
  static FeatureMapIndex load(const SafetensorsFile& file, const std::string& name, Index count, Index map_size,
                              Index channels, Index pool) {
    if (pool < 1 || map_size % pool != 0)
      throw Error(file.path() + ": retrieval.pool " + std::to_string(pool) + " does not divide the feature map size " +
                  std::to_string(map_size));
    FeatureMapIndex index(count, map_size / pool, channels, pool);
    index.maps_ = ops::load_parameter<T>(file, name, {count, index.cells, index.cells, channels});
    return index;
  }

  // An index over a copy of caller-owned pooled maps (J x P x P x C): benchmarks, tests.
  static FeatureMapIndex from_arrays(const T* maps, Index count, Index cells, Index channels, Index pool) {
    FeatureMapIndex index(count, cells, channels, pool);
    index.maps_.assign(maps, maps + count * cells * cells * channels);
    return index;
  }

  Index map_values() const { return cells * cells * channels; }  // of one pooled map

  // feature_map: (P pool) x (P pool) x C -> pooled: P x P x C, each cell the mean of its window.
  void pool_map(const T* feature_map, T* pooled) const noexcept {
    ops::avg_pool2d(feature_map, cells * pool, channels, pool, pooled);
  }

  // The k entries nearest the pooled query, best first, ties to the lower index; `all` (J values) receives
  // every entry's distance. Each distance is the same instructions wherever it runs, so the result is
  // bit-identical for any thread count.
  void search(const T* pooled_query, Index k, Index* indices, T* distances, T* all) const noexcept {
    mean_squared_differences(maps_.data(), count, map_values(), pooled_query, all);
    select_nearest(all, count, k, indices, distances);
  }

 private:
  FeatureMapIndex(Index count_, Index cells_, Index channels_, Index pool_)
      : count(count_), cells(cells_), channels(channels_), pool(pool_) {}

  Buffer<T> maps_;  // J x P x P x C
};

}  // namespace r2diff
