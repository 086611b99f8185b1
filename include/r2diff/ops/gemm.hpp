// The matrix products every layer goes through: C (m x n) = A (m x k) * B (+ bias per column), with B
// held in column panels (k x width each, zero padded). Weights are packed once at load; activations
// (attention's K and V) are packed into caller-provided scratch. The kernel keeps a rows x width block
// of C in registers and streams one panel, so nothing is allocated per call (Eigen's general product
// would take heap blocks for these sizes). An epilogue finishes each block while it is in registers:
// the bias, an activation, or adding into C (a residual), so those need no pass of their own.
#pragma once

#include <algorithm>
#include <optional>
#include <type_traits>

#include <Eigen/Core>

#include "r2diff/ops/activation.hpp"
#include "r2diff/thread_pool.hpp"

namespace r2diff::ops {

// Products at least kWidePanel wide use panels two SIMD registers wide: each depth step then loads two
// panel vectors for 2 x rows FMAs, where one vector per row would leave the kernel waiting on loads.
// Narrower products (attention's per-head values, the cpu preset's 8-wide heads) keep one-register
// panels, which waste less padding. Rows per block: enough independent accumulators to hide the FMA
// latency, few enough to stay in registers.
#if defined(EIGEN_VECTORIZE_AVX512)
inline constexpr Index kNarrowPanel = 16, kNarrowRows = 8, kWideRows = 8;
#elif defined(EIGEN_VECTORIZE_AVX)
inline constexpr Index kNarrowPanel = 8, kNarrowRows = 8, kWideRows = 6;
#else
inline constexpr Index kNarrowPanel = 4, kNarrowRows = 8, kWideRows = 4;
#endif
inline constexpr Index kWidePanel = 2 * kNarrowPanel;

// The panel width the products with n columns are packed in.
inline Index panel_width(Index n) { return n >= kWidePanel ? kWidePanel : kNarrowPanel; }
inline Index panel_count(Index n, Index width) { return (n + width - 1) / width; }
inline Index packed_size(Index n, Index k) {
  const Index width = panel_width(n);
  return panel_count(n, width) * k * width;
}

// What a block of C becomes: R = act(prelu(AB + bias)), each step optional, then C = R or C += R.
struct Epilogue {
  std::optional<Activation> activation;
  bool accumulate = false;
  std::optional<double> prelu_slope;  // PReLU with one slope, before the activation
};

// B given as n x k rows (PyTorch's weight layout, C = A B^T), row stride ldb, packed for n columns.
template <typename T>
void pack_transposed(const T* b, Index n, Index k, Index ldb, T* packed) {
  const Index width = panel_width(n);
  for (Index panel = 0; panel < panel_count(n, width); ++panel) {
    T* out = packed + panel * k * width;
    for (Index p = 0; p < k; ++p)
      for (Index j = 0; j < width; ++j) {
        const Index col = panel * width + j;
        out[p * width + j] = col < n ? b[col * ldb + p] : T(0);
      }
  }
}

// B given as k x n rows (C = A B), row stride ldb.
template <typename T>
void pack(const T* b, Index k, Index n, Index ldb, T* packed) {
  const Index width = panel_width(n);
  for (Index panel = 0; panel < panel_count(n, width); ++panel) {
    T* out = packed + panel * k * width;
    const Index used = std::min(width, n - panel * width);
    for (Index p = 0; p < k; ++p) {
      const T* row = b + p * ldb + panel * width;
      std::copy(row, row + used, out + p * width);
      std::fill(out + p * width + used, out + (p + 1) * width, T(0));
    }
  }
}

// One row of a finished block, `cols` values (Size of them when fixed): R = act(prelu(result + bias)), then
// out = R or out += R.
template <typename T, int Size>
inline void finish_row(T* result, const T* bias, T* out, Index cols, const Epilogue& epilogue) {
  using Values = Eigen::Array<T, Size, 1>;
  Eigen::Map<Values> r(result, cols);
  if (bias != nullptr) r += Eigen::Map<const Values>(bias, cols);
  if (epilogue.prelu_slope) prelu_values(r, static_cast<T>(*epilogue.prelu_slope));
  if (epilogue.activation) activate_values(*epilogue.activation, r);
  Eigen::Map<Values> o(out, cols);
  if (epilogue.accumulate)
    o += r;
  else
    o = r;
}

// rows x cols block (rows <= Rows, cols <= Width) of C: A rows times one panel. Each accumulator row
// is a fixed-size Eigen array so that it vectorises across the panel at whatever SIMD width is enabled.
template <typename T, Index Rows, Index Width>
inline void gemm_block(const T* a, Index lda, const T* panel, Index k, const T* bias, T* c, Index ldc, Index cols,
                       const Epilogue& epilogue) {
  using Row = Eigen::Array<T, Width, 1>;
  Row acc[Rows];
  for (Index r = 0; r < Rows; ++r) acc[r].setZero();
  for (Index p = 0; p < k; ++p) {
    const Eigen::Map<const Row> b(panel + p * Width);
    for (Index r = 0; r < Rows; ++r) acc[r] += a[r * lda + p] * b;
  }
  // A full-width block is finished on fixed-size rows (no tail handling: the feed-forward's GELU epilogue
  // costs a third less so), the last panel's narrower block on mapped ones.
  for (Index r = 0; r < Rows; ++r) {
    if (cols == Width)
      finish_row<T, static_cast<int>(Width)>(acc[r].data(), bias, c + r * ldc, cols, epilogue);
    else
      finish_row<T, Eigen::Dynamic>(acc[r].data(), bias, c + r * ldc, cols, epilogue);
  }
}

// C = A * B (+ bias) over rows [row_begin, row_end) and panels [panel_begin, panel_end).
template <typename T, Index Width, Index Rows>
void gemm_range(const T* a, Index lda, const T* packed, Index n, Index k, const T* bias, T* c, Index ldc,
                Index row_begin, Index row_end, Index panel_begin, Index panel_end, const Epilogue& epilogue) {
  for (Index panel = panel_begin; panel < panel_end; ++panel) {
    const T* bp = packed + panel * k * Width;
    const Index col = panel * Width, cols = std::min(Width, n - col);
    const T* bias_panel = bias != nullptr ? bias + col : nullptr;
    Index row = row_begin;
    for (; row + Rows <= row_end; row += Rows)
      gemm_block<T, Rows, Width>(a + row * lda, lda, bp, k, bias_panel, c + row * ldc + col, ldc, cols, epilogue);
    for (; row < row_end; ++row)
      gemm_block<T, 1, Width>(a + row * lda, lda, bp, k, bias_panel, c + row * ldc + col, ldc, cols, epilogue);
  }
}

// C = A * B (+ bias), finished by the epilogue: A m x k (row stride lda), B packed for n columns (depth
// k), C m x n (row stride ldc). On the current thread pool the columns (or, for narrow products, the
// rows) are split between threads; each element is computed by the same instructions either way, so
// results do not depend on the count.
template <typename T, Index Width, Index Rows>
void gemm_packed_as(const T* a, Index lda, const T* packed, Index m, Index n, Index k, const T* bias, T* c, Index ldc,
                    const Epilogue& epilogue) {
  const Index panels = panel_count(n, Width);
  ThreadPool* pool = ThreadPool::current();
  if (pool != nullptr && panels < 2 * pool->size() && m >= 2 * Rows * pool->size()) {
    const Index row_blocks = (m + Rows - 1) / Rows;
    parallel_for(row_blocks, panels * k * Width * Rows, [&](Index begin, Index end) {
      gemm_range<T, Width, Rows>(a, lda, packed, n, k, bias, c, ldc, begin * Rows, std::min(m, end * Rows), Index{0},
                                 panels, epilogue);
    });
  } else {
    parallel_for(panels, m * k * Width, [&](Index begin, Index end) {
      gemm_range<T, Width, Rows>(a, lda, packed, n, k, bias, c, ldc, Index{0}, m, begin, end, epilogue);
    });
  }
}

template <typename T>
void gemm_packed(const T* a, Index lda, const T* packed, Index m, Index n, Index k, const T* bias, T* c, Index ldc,
                 const Epilogue& epilogue = {}) {
  if (panel_width(n) == kWidePanel)
    gemm_packed_as<T, kWidePanel, kWideRows>(a, lda, packed, m, n, k, bias, c, ldc, epilogue);
  else
    gemm_packed_as<T, kNarrowPanel, kNarrowRows>(a, lda, packed, m, n, k, bias, c, ldc, epilogue);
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

  // y (rows x out, row stride ldy or out) = x (rows x in) W^T + bias, finished by the epilogue.
  void multiply(const T* x, Index rows, const T* bias, T* y, const Epilogue& epilogue = {}, Index ldy = 0) const {
    gemm_packed(x, in, panels.data(), rows, out, in, bias, y, ldy > 0 ? ldy : out, epilogue);
  }
};

}  // namespace r2diff::ops
