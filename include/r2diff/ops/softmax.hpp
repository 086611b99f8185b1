// Numerically stable softmax over rows: the exponentials less each row's maximum, and 1 / their sums.
#pragma once

#include <Eigen/Core>
#include <algorithm>
#include <limits>
#include <type_traits>

#include "r2diff/thread_pool.hpp"

namespace r2diff::ops {

namespace detail {

// Eigen's SIMD packet types carry vector attributes that GCC warns about as template arguments.
#pragma GCC diagnostic push
#pragma GCC diagnostic ignored "-Wignored-attributes"
using FloatPacket = Eigen::internal::packet_traits<float>::type;
constexpr Index kFloatLanes = Eigen::internal::unpacket_traits<FloatPacket>::size;

// exp(x) for x <= 0, the only inputs a softmax gives it (scores minus their row's maximum), as 2^n e^r
// with n = round(x log2(e)) and |r| <= ln(2) / 2: r = x - n ln(2) with ln(2) in two parts (the first
// exact in n ln(2), so the reduction needs no FMA), e^r by a degree-5 polynomial fitted for relative
// error with e^0 = 1, 2^n from its exponent bits. Relative error 1.8e-7 at most over every 61st float of
// [-87, 0], with or without FMA (the test sweeps it against std::exp). About half of the instructions of
// Eigen's exp, which handles any x (degree 7 and a four-product ldexp) and took 39 % of the cpu preset's
// denoising step on AVX2. x is clamped at -87 so that 2^n stays a normal float: terms below 1.6e-38 of
// their row's largest read 1.6e-38. A NaN stays NaN; n's rounding does not depend on the rounding mode.
inline FloatPacket exp_of_nonpositive(const FloatPacket& input) {
  using namespace Eigen::internal;
  using IntPacket = unpacket_traits<FloatPacket>::integer_packet;
  const FloatPacket x = pmax(input, pset1<FloatPacket>(-87.0f));
  const FloatPacket n = pfloor(pmadd(x, pset1<FloatPacket>(1.44269504088896341f), pset1<FloatPacket>(0.5f)));
  FloatPacket r = pmadd(n, pset1<FloatPacket>(-0.693359375f), x);
  r = pmadd(n, pset1<FloatPacket>(2.12194440e-4f), r);
  FloatPacket p = pset1<FloatPacket>(8.2903141156e-3f);
  p = pmadd(p, r, pset1<FloatPacket>(4.1897930205e-2f));
  p = pmadd(p, r, pset1<FloatPacket>(1.6667635739e-1f));
  p = pmadd(p, r, pset1<FloatPacket>(4.9999150634e-1f));
  p = pmadd(p, r, pset1<FloatPacket>(9.9999970198e-1f));
  p = pmadd(p, r, pset1<FloatPacket>(1.0f));
  const IntPacket biased = pcast<FloatPacket, IntPacket>(padd(n, pset1<FloatPacket>(127.0f)));
  return pmul(p, preinterpret<FloatPacket>(plogical_shift_left<23>(biased)));
}

// Rows consecutive rows' exponentials through exp_of_nonpositive, and 1 / each row's sum: each row is a
// chain of dependent steps (its maximum, the exponentials, their sum), so two rows interleaved keep the
// pipelines busier at each step's end (4 spill the sums to the stack). A row's last partial packet is
// padded with -inf, whose exponential is 0, so that every value takes one path.
template <int Rows>
void exp_rows_packets(float* x, Index cols, float* inverse_sums) {
  using namespace Eigen::internal;
  constexpr Index lanes = kFloatLanes;
  FloatPacket max[Rows], sum[Rows];
  for (int r = 0; r < Rows; ++r) {
    max[r] = pset1<FloatPacket>(Eigen::Map<const Eigen::ArrayXf>(x + r * cols, cols).maxCoeff());
    sum[r] = pzero(max[r]);
  }
  Index i = 0;
  for (; i + lanes <= cols; i += lanes) {
    for (int r = 0; r < Rows; ++r) {
      float* at = x + r * cols + i;
      const FloatPacket e = exp_of_nonpositive(psub(ploadu<FloatPacket>(at), max[r]));
      pstoreu(at, e);
      sum[r] = padd(sum[r], e);
    }
  }
  if (i < cols) {
    const Index count = cols - i;
    for (int r = 0; r < Rows; ++r) {
      alignas(64) float part[lanes];
      std::fill(part, part + lanes, -std::numeric_limits<float>::infinity());
      std::copy(x + r * cols + i, x + r * cols + cols, part);
      const FloatPacket e = exp_of_nonpositive(psub(pload<FloatPacket>(part), max[r]));
      pstore(part, e);
      std::copy(part, part + count, x + r * cols + i);
      sum[r] = padd(sum[r], e);
    }
  }
  for (int r = 0; r < Rows; ++r) inverse_sums[r] = 1.0f / predux(sum[r]);
}

#pragma GCC diagnostic pop

template <typename T>
void exp_rows_serial(T* x, Index first, Index last, Index cols, T* inverse_sums) {
  if constexpr (std::is_same_v<T, float> && kFloatLanes > 1) {
    Index r = first;
    for (; r + 2 <= last; r += 2) exp_rows_packets<2>(x + r * cols, cols, inverse_sums + r);
    for (; r < last; ++r) exp_rows_packets<1>(x + r * cols, cols, inverse_sums + r);
  } else {
    for (Index r = first; r < last; ++r) {
      Eigen::Map<Eigen::Array<T, Eigen::Dynamic, 1>> values(x + r * cols, cols);
      values = (values - values.maxCoeff()).exp();
      inverse_sums[r] = T(1) / values.sum();
    }
  }
}

}  // namespace detail

// Each row of x (rows x cols) becomes exp(x - its maximum), not yet normalised, and inverse_sums[r] = 1 / the
// row's sum: a softmax whose scaling is left to the caller. Attention scales the rows of P V instead (d_head
// values a row instead of one per token).
template <typename T>
void exp_rows(T* x, Index rows, Index cols, T* inverse_sums) {
  parallel_for(rows, cols * 16,
               [&](Index begin, Index end) { detail::exp_rows_serial(x, begin, end, cols, inverse_sums); });
}

}  // namespace r2diff::ops
