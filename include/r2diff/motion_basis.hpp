// The smooth motion basis of docs/architecture.md (Motion basis): the span of the first K orthonormal
// DCT-II vectors over a motion's T states. A model whose config has motion_basis = K > 0 diffuses inside
// that span, so the engine projects the network's output, the noised start and every step's result onto
// it, as python/r2diff/model/motion_basis.py does. Built from T and K at load; nothing is stored in the file.
// A noise spectrum s (ModelConfig::noise_spectrum) shapes each noise draw z to B diag(s) B^T z.
#pragma once

#include <cmath>
#include <vector>

#include "r2diff/tensor.hpp"

namespace r2diff {

template <typename T>
class MotionBasis {
 public:
  MotionBasis() = default;
  // length T, terms K (0: no basis, project() is the identity), dims: values per state; spectrum: empty, or K
  // noise scales (the config checks them).
  MotionBasis(Index length, Index terms, Index dims, const std::vector<double>& spectrum = {})
      : length_(length), terms_(terms), dims_(dims) {
    if (terms == 0) return;
    for (const double s : spectrum) spectrum_.push_back(static_cast<T>(s));
    // Column k: c_k cos(pi (t + 1/2) k / T), c_0 = sqrt(1/T), c_k = sqrt(2/T); double, rounded once to T.
    basis_.resize(static_cast<std::size_t>(length * terms));
    const double pi = std::acos(-1.0);
    for (Index t = 0; t < length; ++t)
      for (Index k = 0; k < terms; ++k) {
        const double scale = k == 0 ? std::sqrt(1.0 / double(length)) : std::sqrt(2.0 / double(length));
        basis_[static_cast<std::size_t>(t * terms + k)] =
            static_cast<T>(scale * std::cos(pi * (double(t) + 0.5) * double(k) / double(length)));
      }
    coefficients_.resize(static_cast<std::size_t>(terms * dims));
  }

  Index terms() const { return terms_; }

  // x <- B (B^T x) for `batch` motions of T x dims values, in place; no allocation.
  void project(T* x, Index batch) noexcept {
    if (terms_ == 0) return;
    const ConstMatrixMap<T> basis(basis_.data(), length_, terms_);
    MatrixMap<T> c(coefficients_.data(), terms_, dims_);
    for (Index b = 0; b < batch; ++b) {
      MatrixMap<T> motion(x + b * length_ * dims_, length_, dims_);
      c.noalias() = basis.transpose() * motion;
      motion.noalias() = basis * c;
    }
  }

  // z <- B diag(s) B^T z for `batch` noise draws of T x dims values, in place, with the noise spectrum s; z is left
  // as drawn without one (each step's result is projected). No allocation.
  void shape_noise(T* z, Index batch) noexcept {
    if (spectrum_.empty()) return;
    const ConstMatrixMap<T> basis(basis_.data(), length_, terms_);
    const Eigen::Map<const Eigen::Array<T, Eigen::Dynamic, 1>> scales(spectrum_.data(), terms_);
    MatrixMap<T> c(coefficients_.data(), terms_, dims_);
    for (Index b = 0; b < batch; ++b) {
      MatrixMap<T> draw(z + b * length_ * dims_, length_, dims_);
      c.noalias() = basis.transpose() * draw;
      c.array().colwise() *= scales;
      draw.noalias() = basis * c;
    }
  }

 private:
  Index length_ = 0, terms_ = 0, dims_ = 0;
  Buffer<T> basis_, coefficients_;
  std::vector<T> spectrum_;
};

}  // namespace r2diff
