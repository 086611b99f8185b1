// The matrix products every layer goes through: C (m x n) = A (m x k) * B (+ bias per column), with B
// held in column panels of kPanel values (k x kPanel each, zero padded). Weights are packed once at load;
// activations (attention's K and V) are packed into caller-provided scratch. The kernel keeps a
// kRows x kPanel block of C in registers and streams one panel, so nothing is allocated per call
// (Eigen's general product would take heap blocks for these sizes).
#pragma once

#include <algorithm>

#include <Eigen/Core>

#include "r2diff/thread_pool.hpp"

namespace r2diff::ops {

inline constexpr Index kPanel = 16;
// Rows of C per block: enough independent accumulators to hide FMA latency, few enough to stay in
// registers (a row is 1 zmm, 2 ymm or 4 xmm registers wide).
#if defined(EIGEN_VECTORIZE_AVX512)
inline constexpr Index kRows = 8;
#elif defined(EIGEN_VECTORIZE_AVX)
inline constexpr Index kRows = 6;
#else
inline constexpr Index kRows = 3;
#endif

inline Index panel_count(Index n) { return (n + kPanel - 1) / kPanel; }
inline Index packed_size(Index n, Index k) { return panel_count(n) * k * kPanel; }

// B given as n x k rows (PyTorch's weight layout, C = A B^T), row stride ldb.
template <typename T>
void pack_transposed(const T* b, Index n, Index k, Index ldb, T* packed) {
  for (Index panel = 0; panel < panel_count(n); ++panel) {
    T* out = packed + panel * k * kPanel;
    for (Index p = 0; p < k; ++p)
      for (Index j = 0; j < kPanel; ++j) {
        const Index col = panel * kPanel + j;
        out[p * kPanel + j] = col < n ? b[col * ldb + p] : T(0);
      }
  }
}

// B given as k x n rows (C = A B), row stride ldb.
template <typename T>
void pack(const T* b, Index k, Index n, Index ldb, T* packed) {
  for (Index panel = 0; panel < panel_count(n); ++panel) {
    T* out = packed + panel * k * kPanel;
    const Index width = std::min(kPanel, n - panel * kPanel);
    for (Index p = 0; p < k; ++p) {
      const T* row = b + p * ldb + panel * kPanel;
      std::copy(row, row + width, out + p * kPanel);
      std::fill(out + p * kPanel + width, out + (p + 1) * kPanel, T(0));
    }
  }
}

// rows x cols block (rows <= kRows, cols <= kPanel) of C: A rows times one panel. Each accumulator row
// is a fixed-size Eigen array so that it vectorises across the panel at whatever SIMD width is enabled.
template <typename T, Index Rows>
inline void gemm_block(const T* a, Index lda, const T* panel, Index k, const T* bias, T* c, Index ldc, Index cols) {
  using Row = Eigen::Array<T, kPanel, 1>;
  Row acc[Rows];
  for (Index r = 0; r < Rows; ++r) acc[r].setZero();
  for (Index p = 0; p < k; ++p) {
    const Eigen::Map<const Row> b(panel + p * kPanel);
    for (Index r = 0; r < Rows; ++r) acc[r] += a[r * lda + p] * b;
  }
  for (Index r = 0; r < Rows; ++r) {
    if (bias != nullptr) acc[r].head(cols) += Eigen::Map<const Eigen::Array<T, Eigen::Dynamic, 1>>(bias, cols);
    Eigen::Map<Eigen::Array<T, Eigen::Dynamic, 1>>(c + r * ldc, cols) = acc[r].head(cols);
  }
}

// C = A * B (+ bias) over rows [row_begin, row_end) and panels [panel_begin, panel_end).
template <typename T>
void gemm_range(const T* a, Index lda, const T* packed, Index n, Index k, const T* bias, T* c, Index ldc,
                Index row_begin, Index row_end, Index panel_begin, Index panel_end) {
  for (Index panel = panel_begin; panel < panel_end; ++panel) {
    const T* bp = packed + panel * k * kPanel;
    const Index col = panel * kPanel, cols = std::min(kPanel, n - col);
    const T* bias_panel = bias != nullptr ? bias + col : nullptr;
    Index row = row_begin;
    for (; row + kRows <= row_end; row += kRows)
      gemm_block<T, kRows>(a + row * lda, lda, bp, k, bias_panel, c + row * ldc + col, ldc, cols);
    for (; row < row_end; ++row) gemm_block<T, 1>(a + row * lda, lda, bp, k, bias_panel, c + row * ldc + col, ldc, cols);
  }
}

// C = A * B (+ bias): A m x k (row stride lda), B packed (n columns, depth k), C m x n (row stride ldc).
// On the current thread pool the columns (or, for narrow products, the rows) are split between threads;
// each element is computed by the same instructions either way, so results do not depend on the count.
template <typename T>
void gemm_packed(const T* a, Index lda, const T* packed, Index m, Index n, Index k, const T* bias, T* c, Index ldc) {
  const Index panels = panel_count(n);
  ThreadPool* pool = ThreadPool::current();
  if (pool != nullptr && panels < 2 * pool->size() && m >= 2 * kRows * pool->size()) {
    const Index row_blocks = (m + kRows - 1) / kRows;
    parallel_for(row_blocks, panels * k * kPanel * kRows, [&](Index begin, Index end) {
      gemm_range(a, lda, packed, n, k, bias, c, ldc, begin * kRows, std::min(m, end * kRows), Index{0}, panels);
    });
  } else {
    parallel_for(panels, m * k * kPanel, [&](Index begin, Index end) {
      gemm_range(a, lda, packed, n, k, bias, c, ldc, Index{0}, m, begin, end);
    });
  }
}

// A weight matrix (out x in, PyTorch layout) packed once for C = X W^T.
template <typename T>
struct PackedWeight {
  Index out = 0;
  Index in = 0;
  Buffer<T> panels;

  static PackedWeight from_rows(const T* w, Index out, Index in) {
    PackedWeight packed;
    packed.out = out;
    packed.in = in;
    packed.panels.resize(static_cast<std::size_t>(packed_size(out, in)));
    pack_transposed(w, out, in, in, packed.panels.data());
    return packed;
  }

  // y (rows x out) = x (rows x in) W^T + bias.
  void multiply(const T* x, Index rows, const T* bias, T* y) const {
    gemm_packed(x, in, panels.data(), rows, out, in, bias, y, out);
  }
};

}  // namespace r2diff::ops
