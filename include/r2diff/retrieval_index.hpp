// STE retrieval (paper §STE retrieval): the training motions and their STE features; a query image's
// feature map is sampled along every stored motion and compared with that motion's own features.
// Cost is linear in the number of entries J. The features are stored in the scalar type T or, on request,
// as IEEE half (half the memory and the memory traffic of float32), converted back in the distance loop.
#pragma once

#include <Eigen/Core>
#include <algorithm>
#include <cmath>
#include <cstdint>
#include <string>
#include <type_traits>
#include <vector>

#if defined(__F16C__) && defined(__AVX__)
#include <immintrin.h>
#endif

#include "r2diff/motion_state.hpp"
#include "r2diff/nearest.hpp"
#include "r2diff/ste.hpp"
#include "r2diff/thread_pool.hpp"

namespace r2diff {

// How the index stores its STE features. kFloat16 rounds each value to 11 significant bits, so an entry's
// distance moves by at most 2^-11 ||f_j|| + 2^-25 sqrt(T C) (docs/engine.md); values beyond the half range
// (65504) refuse to load.
enum class IndexPrecision { kScalar, kFloat16 };

// What one search writes besides its results, sized once by RetrievalIndex::workspace.
template <typename T>
struct RetrievalWorkspace {
  Index blocks = 1;     // contiguous slices of the J entries, searched in parallel
  Buffer<T> samples;    // blocks x T x C: the query's STE features along the entry being compared
  Buffer<T> distances;  // J: every entry's distance, before the serial top-k
};

template <typename T>
class RetrievalIndex {
 public:
  using Half = Eigen::half;

  Index count = 0;     // J
  Index states = 0;    // T
  Index channels = 0;  // C

  RetrievalIndex() = default;
  RetrievalIndex(RetrievalIndex&&) noexcept = default;
  RetrievalIndex& operator=(RetrievalIndex&&) noexcept = default;
  RetrievalIndex(const RetrievalIndex&) = delete;  // the views below point into this object's buffers
  RetrievalIndex& operator=(const RetrievalIndex&) = delete;

  // in_place: read float32 motions and features straight from the file's mapping when the file stores T
  // (no copy; the index then lives only as long as `file`), else copy them out of it.
  static RetrievalIndex load(const SafetensorsFile& file, Index count, Index states, Index channels,
                             IndexPrecision precision = IndexPrecision::kScalar, bool in_place = true) {
    if (count < 1) throw Error(file.path() + ": the retrieval index is empty");
    RetrievalIndex index(count, states, channels);
    const std::vector<std::int64_t> motion_shape{count, states, kStateDim}, feature_shape{count, states, channels};
    index.motions_ = in_place ? file.view<T>("retrieval.motions", motion_shape) : nullptr;
    if (index.motions_ == nullptr) {
      index.own_motions_ = ops::load_parameter<T>(file, "retrieval.motions", motion_shape);
      index.motions_ = index.own_motions_.data();
    }
    // A float16 index converts straight from the mapping, so it never holds a float32 copy.
    const T* features = in_place || precision == IndexPrecision::kFloat16 ? file.view<T>("retrieval.features", feature_shape)
                                                                          : nullptr;
    if (features == nullptr) {
      index.own_features_ = ops::load_parameter<T>(file, "retrieval.features", feature_shape);
      features = index.own_features_.data();
    }
    index.finish(precision, features, file.path() + ": tensor 'retrieval.features'");
    return index;
  }

  // An index over copies of caller-owned arrays (J x T x 10 motions, J x T x C features): benchmarks, tests.
  static RetrievalIndex from_arrays(const T* motions, const T* features, Index count, Index states, Index channels,
                                    IndexPrecision precision = IndexPrecision::kScalar) {
    if (count < 1) throw Error("retrieval index: no entries");
    RetrievalIndex index(count, states, channels);
    index.own_motions_.assign(motions, motions + count * states * kStateDim);
    index.motions_ = index.own_motions_.data();
    if (precision == IndexPrecision::kScalar) {
      index.own_features_.assign(features, features + count * states * channels);
      features = index.own_features_.data();
    }
    index.finish(precision, features, "retrieval index features");
    return index;
  }

  IndexPrecision precision() const { return half_ != nullptr ? IndexPrecision::kFloat16 : IndexPrecision::kScalar; }
  const T* motion(Index j) const { return motions_ + j * states * kStateDim; }

  RetrievalWorkspace<T> workspace(Index blocks) const {
    RetrievalWorkspace<T> w;
    w.blocks = std::max<Index>(1, std::min(blocks, count));
    w.samples.resize(static_cast<std::size_t>(w.blocks * states * channels));
    w.distances.resize(static_cast<std::size_t>(count));
    return w;
  }

  // The k nearest entries, best first, ties to the lower index. Each block of entries computes its
  // distances on whichever thread of the current pool takes it; an entry's distance is the same
  // instructions on the same data wherever it runs, and the top-k is picked serially afterwards, so the
  // result is bit-identical for any thread count and any block count.
  void search(const SteEncoding<T>& ste, const T* feature_map, Index k, Index* indices, T* distances,
              RetrievalWorkspace<T>& w) const noexcept {
    const Index n = states * channels, blocks = w.blocks;
    parallel_for(blocks, (count / blocks + 1) * n, [&](Index first, Index last) {
      for (Index b = first; b < last; ++b) {
        T* sample = w.samples.data() + b * n;
        for (Index j = count * b / blocks; j < count * (b + 1) / blocks; ++j) {
          ste(feature_map, motion(j), states, kStateDim, sample);
          w.distances[static_cast<std::size_t>(j)] = distance(j, sample);
        }
      }
    });
    select_nearest(w.distances.data(), count, k, indices, distances);
  }

  // How far float16 storage can move entry j's distance d from its float32 value (0 in full precision):
  // each value moves by at most 2^-11 |f| (normal) or 2^-25 (subnormal), so by the triangle inequality the
  // distance by 2^-11 ||f_j|| + 2^-25 sqrt(T C); n 2^-24 d covers the rounding of the float32 sums.
  double rounding_bound(Index j, double d) const noexcept {
    if (half_ == nullptr) return 0;
    const double n = double(states * channels);
    return std::ldexp(norms_[static_cast<std::size_t>(j)], -11) + std::ldexp(std::sqrt(n), -25) + n * std::ldexp(d, -24);
  }

  // Euclidean distance between entry j's stored features and the query's sample (T x C); a float16 entry
  // overwrites the sample with the difference.
  T distance(Index j, T* sample) const noexcept {
    const Index n = states * channels;
    if (half_ == nullptr) return std::sqrt((ConstVectorMap<T>(features_ + j * n, n) - ConstVectorMap<T>(sample, n)).squaredNorm());
    const Half* stored = half_ + j * n;
    Index i = 0;
#if defined(__F16C__) && defined(__AVX__)
    // Eigen 3.4 converts half to float one value at a time; F16C converts eight per instruction.
    if constexpr (std::is_same_v<T, float>)
      for (; i + 8 <= n; i += 8) {
        const __m256 f = _mm256_cvtph_ps(_mm_loadu_si128(reinterpret_cast<const __m128i*>(stored + i)));
        _mm256_storeu_ps(sample + i, _mm256_sub_ps(f, _mm256_loadu_ps(sample + i)));
      }
#endif
    for (; i < n; ++i) sample[i] = T(static_cast<float>(stored[i])) - sample[i];
    return std::sqrt(ConstVectorMap<T>(sample, n).squaredNorm());
  }

 private:
  RetrievalIndex(Index count_, Index states_, Index channels_) : count(count_), states(states_), channels(channels_) {}

  // Points the feature view at `features` (the mapping or own_features_), or for kFloat16 converts them into
  // own_half_ and drops any T copy.
  void finish(IndexPrecision precision, const T* features, const std::string& what) {
    if (precision == IndexPrecision::kScalar) {
      features_ = features;
      return;
    }
    const Index n = states * channels;
    norms_.resize(static_cast<std::size_t>(count));
    for (Index j = 0; j < count; ++j)
      norms_[static_cast<std::size_t>(j)] = ConstVectorMap<T>(features + j * n, n).template cast<double>().norm();
    own_half_.resize(static_cast<std::size_t>(count * n));
    for (std::size_t i = 0; i < own_half_.size(); ++i) {
      own_half_[i] = Half(static_cast<float>(features[i]));
      if (!Eigen::numext::isfinite(own_half_[i]))
        throw Error(what + ": value " + std::to_string(double(features[i])) + " at element " + std::to_string(i) +
                    " is outside the float16 range; load the index in full precision");
    }
    own_features_ = Buffer<T>();
    half_ = own_half_.data();
  }

  const T* motions_ = nullptr;    // J x T x 10, in the file's mapping or own_motions_
  const T* features_ = nullptr;  // J x T x C in T (mapping or own_features_), or null when half_ holds them
  const Half* half_ = nullptr;
  Buffer<T> own_motions_, own_features_;
  Buffer<Half> own_half_;
  Buffer<double> norms_;  // ||f_j|| of the float32 features, for rounding_bound (float16 only)
};

}  // namespace r2diff
