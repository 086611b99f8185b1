// Bilinear sampling of a channels-last map at normalised coordinates, with the semantics of
// torch.nn.functional.grid_sample(mode="bilinear", align_corners=True): x = -1 is the centre of the
// first column and x = +1 the centre of the last. Outside the map, "zeros" lets corners that fall off
// contribute nothing; "border" clamps the coordinate into the map first.
#pragma once

#include <algorithm>
#include <cmath>

#include "r2diff/tensor.hpp"

namespace r2diff::ops {

enum class Padding { kZeros, kBorder };

// map: h x w x c; (gx, gy) in [-1, 1] for the sample; out: c values.
template <typename T>
void grid_sample_point(const T* map, Index h, Index w, Index c, T gx, T gy, Padding padding, T* out) {
  T x = (gx + T(1)) / T(2) * T(w - 1);
  T y = (gy + T(1)) / T(2) * T(h - 1);
  if (padding == Padding::kBorder) {
    x = std::clamp(x, T(0), T(w - 1));
    y = std::clamp(y, T(0), T(h - 1));
  }
  std::fill(out, out + c, T(0));
  if (!std::isfinite(x) || !std::isfinite(y)) return;
  const T fx = std::floor(x), fy = std::floor(y);
  const Index x0 = static_cast<Index>(fx), y0 = static_cast<Index>(fy);
  const T ax = x - fx, ay = y - fy;
  const T weights[4] = {(T(1) - ax) * (T(1) - ay), ax * (T(1) - ay), (T(1) - ax) * ay, ax * ay};
  const Index xs[4] = {x0, x0 + 1, x0, x0 + 1};
  const Index ys[4] = {y0, y0, y0 + 1, y0 + 1};
  for (int corner = 0; corner < 4; ++corner) {
    if (xs[corner] < 0 || xs[corner] >= w || ys[corner] < 0 || ys[corner] >= h) continue;
    const T* src = map + (ys[corner] * w + xs[corner]) * c;
    const T weight = weights[corner];
    for (Index i = 0; i < c; ++i) out[i] += weight * src[i];
  }
}

}  // namespace r2diff::ops
