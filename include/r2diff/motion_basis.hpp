// The smooth motion basis of docs/architecture.md (Motion basis): an orthonormal basis of K smooth functions over
// a motion's T states. A model whose config has motion_basis = K > 0 diffuses inside that span, so the engine
// projects the network's output, the noised start and every step's result onto it, as
// python/r2diff/model/motion_basis.py does. Two kinds: the first K DCT-II vectors, or K clamped uniform cubic
// B-splines orthonormalised in their order (Gram-Schmidt). Built from the kind, T and K at load, in double and
// rounded once to T; nothing is stored in the file.
// A noise spectrum s (ModelConfig::noise_spectrum) shapes each noise draw z to B diag(s) B^T z.
#pragma once

#include <cmath>
#include <string>
#include <vector>

#include "r2diff/error.hpp"
#include "r2diff/tensor.hpp"

namespace r2diff {

enum class MotionBasisKind { kDct, kBspline };

inline MotionBasisKind motion_basis_kind_from_string(const std::string& name) {
  if (name == "dct") return MotionBasisKind::kDct;
  if (name == "bspline") return MotionBasisKind::kBspline;
  throw Error("config: motion_basis_kind must be 'dct' or 'bspline', got '" + name + "'");
}

// Degree of the B-spline kind: cubic, the lowest with a continuous acceleration.
inline constexpr Index kBsplineDegree = 3;

namespace detail {

// (T x K, row-major) column k = c_k cos(pi (t + 1/2) k / T), c_0 = sqrt(1/T), c_k = sqrt(2/T).
inline std::vector<double> dct_basis(Index length, Index terms) {
  std::vector<double> basis(static_cast<std::size_t>(length * terms));
  const double pi = std::acos(-1.0);
  for (Index t = 0; t < length; ++t)
    for (Index k = 0; k < terms; ++k) {
      const double scale = k == 0 ? std::sqrt(1.0 / double(length)) : std::sqrt(2.0 / double(length));
      basis[static_cast<std::size_t>(t * terms + k)] = scale * std::cos(pi * (double(t) + 0.5) * double(k) / double(length));
    }
  return basis;
}

// (T x K, row-major) the K clamped uniform cubic B-splines at the state times (t + 1/2) / T (Cox-de Boor), each
// column then orthogonalised against the ones before it and normalised (Gram-Schmidt, twice for round-off).
inline std::vector<double> bspline_basis(Index length, Index terms) {
  const Index p = kBsplineDegree;
  std::vector<double> knots(static_cast<std::size_t>(terms + p + 1));
  for (Index j = 0; j < terms + p + 1; ++j)
    knots[static_cast<std::size_t>(j)] =
        j <= p ? 0.0 : j >= terms ? 1.0 : double(j - p) / double(terms - p);
  std::vector<double> basis(static_cast<std::size_t>(length * terms), 0.0);
  std::vector<double> values(knots.size() - 1);
  for (Index t = 0; t < length; ++t) {
    const double x = (double(t) + 0.5) / double(length);
    for (std::size_t j = 0; j + 1 < knots.size(); ++j) values[j] = knots[j] <= x && x < knots[j + 1] ? 1.0 : 0.0;
    for (Index d = 1; d <= p; ++d)
      for (std::size_t j = 0; j + static_cast<std::size_t>(d) + 1 < knots.size(); ++j) {
        const std::size_t e = j + static_cast<std::size_t>(d);
        const double left = knots[e] - knots[j], right = knots[e + 1] - knots[j + 1];
        double v = 0;
        if (left > 0) v += (x - knots[j]) / left * values[j];
        if (right > 0) v += (knots[e + 1] - x) / right * values[j + 1];
        values[j] = v;  // values[j + 1] is still of degree d - 1 for the next j
      }
    for (Index k = 0; k < terms; ++k)
      basis[static_cast<std::size_t>(t * terms + k)] = values[static_cast<std::size_t>(k)];
  }
  auto at = [&](Index t, Index k) -> double& { return basis[static_cast<std::size_t>(t * terms + k)]; };
  for (Index k = 0; k < terms; ++k) {
    for (int pass = 0; pass < 2; ++pass)
      for (Index j = 0; j < k; ++j) {
        double dot = 0;
        for (Index t = 0; t < length; ++t) dot += at(t, j) * at(t, k);
        for (Index t = 0; t < length; ++t) at(t, k) -= dot * at(t, j);
      }
    double norm = 0;
    for (Index t = 0; t < length; ++t) norm += at(t, k) * at(t, k);
    norm = std::sqrt(norm);
    if (!(norm > 1e-8)) throw Error("motion basis: the B-splines are not independent over the motion's states");
    for (Index t = 0; t < length; ++t) at(t, k) /= norm;
  }
  return basis;
}

}  // namespace detail

template <typename T>
class MotionBasis {
 public:
  MotionBasis() = default;
  // kind, length T, terms K (0: no basis, project() is the identity), dims: values per state; spectrum: empty, or
  // K noise scales (the config checks them and that K suits the kind).
  MotionBasis(MotionBasisKind kind, Index length, Index terms, Index dims, const std::vector<double>& spectrum = {})
      : length_(length), terms_(terms), dims_(dims) {
    if (terms == 0) return;
    for (const double s : spectrum) spectrum_.push_back(static_cast<T>(s));
    const std::vector<double> basis =
        kind == MotionBasisKind::kDct ? detail::dct_basis(length, terms) : detail::bspline_basis(length, terms);
    basis_.resize(basis.size());
    for (std::size_t i = 0; i < basis.size(); ++i) basis_[i] = static_cast<T>(basis[i]);
    coefficients_.resize(static_cast<std::size_t>(terms * dims));
  }

  Index terms() const { return terms_; }
  // Value of basis function k at state t.
  T at(Index t, Index k) const { return basis_[static_cast<std::size_t>(t * terms_ + k)]; }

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
