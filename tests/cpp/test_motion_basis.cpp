// The motion basis against independent references: the DCT-II formula for the noise spectrum's terms, and for
// the clamped cubic B-splines the properties that define them (orthonormal columns, the cubic polynomials in the
// span, four of them spanning exactly those, each Gram-Schmidt column as local as the splines before it).
#include <gtest/gtest.h>

#include <Eigen/Dense>
#include <cmath>
#include <vector>

#include "r2diff/motion_basis.hpp"

namespace r2diff {
namespace {

// State times (t + 1/2) / T and the T x 4 matrix of the monomials 1, x, x^2, x^3 at them.
Eigen::MatrixXd cubic_monomials(Index length) {
  Eigen::MatrixXd a(length, 4);
  for (Index t = 0; t < length; ++t) {
    const double x = (double(t) + 0.5) / double(length);
    for (Index p = 0; p < 4; ++p) a(t, p) = std::pow(x, double(p));
  }
  return a;
}

Eigen::MatrixXd basis_matrix(const MotionBasis<double>& basis, Index length) {
  Eigen::MatrixXd b(length, basis.terms());
  for (Index t = 0; t < length; ++t)
    for (Index k = 0; k < basis.terms(); ++k) b(t, k) = basis.at(t, k);
  return b;
}

TEST(MotionBasis, BsplineColumnsAreOrthonormal) {
  for (const auto& [length, terms] : {std::pair<Index, Index>{100, 24}, {100, 12}, {40, 9}, {8, 8}, {6, 4}}) {
    const MotionBasis<double> basis(MotionBasisKind::kBspline, length, terms, 1);
    const Eigen::MatrixXd b = basis_matrix(basis, length);
    EXPECT_LT((b.transpose() * b - Eigen::MatrixXd::Identity(terms, terms)).cwiseAbs().maxCoeff(), 1e-12)
        << "T = " << length << ", K = " << terms;
  }
}

// B-splines of degree 3 reproduce every cubic polynomial: projecting one leaves it as it is, where a faster
// function is changed.
TEST(MotionBasis, BsplineSpanHoldsTheCubicPolynomials) {
  const Index length = 50, terms = 10, dims = 2;
  MotionBasis<double> basis(MotionBasisKind::kBspline, length, terms, dims);
  std::vector<double> cubic(static_cast<std::size_t>(length * dims)), fast = cubic;
  for (Index t = 0; t < length; ++t) {
    const double x = (double(t) + 0.5) / double(length);
    cubic[static_cast<std::size_t>(t * dims)] = 0.3 - 2.0 * x + 5.0 * x * x - 4.0 * x * x * x;
    cubic[static_cast<std::size_t>(t * dims + 1)] = 1.5 * x * x * x;
    fast[static_cast<std::size_t>(t * dims)] = fast[static_cast<std::size_t>(t * dims + 1)] = std::sin(40.0 * x);
  }
  std::vector<double> projected = cubic;
  basis.project(projected.data(), 1);
  for (std::size_t i = 0; i < cubic.size(); ++i) EXPECT_NEAR(projected[i], cubic[i], 1e-12) << i;
  std::vector<double> projected_fast = fast;
  basis.project(projected_fast.data(), 1);
  double change = 0;
  for (std::size_t i = 0; i < fast.size(); ++i) change = std::max(change, std::abs(projected_fast[i] - fast[i]));
  EXPECT_GT(change, 0.1);
}

// Four clamped cubic B-splines have no interior knot: they are the Bernstein polynomials, so projecting onto
// them is the least-squares cubic fit.
TEST(MotionBasis, FourBsplinesProjectAsTheLeastSquaresCubic) {
  const Index length = 13;
  MotionBasis<double> basis(MotionBasisKind::kBspline, length, 4, 1);
  Eigen::VectorXd motion(length);
  for (Index t = 0; t < length; ++t) motion(t) = std::sin(1.3 * double(t)) + 0.1 * double(t % 3);
  const Eigen::MatrixXd a = cubic_monomials(length);
  const Eigen::VectorXd fit = a * a.colPivHouseholderQr().solve(motion);
  Eigen::VectorXd projected = motion;
  basis.project(projected.data(), 1);
  EXPECT_LT((projected - fit).cwiseAbs().maxCoeff(), 1e-12);
}

// Spline j lives on [k_j, k_{j+4}) of the knots 0, 0, 0, 0, 1/(K-3), ..., so column k of the Gram-Schmidt basis,
// a combination of splines 0..k, is zero from the time (k + 1) / (K - 3) on.
TEST(MotionBasis, BsplineColumnsAreAsLocalAsTheirSplines) {
  const Index length = 100, terms = 24;
  const MotionBasis<double> basis(MotionBasisKind::kBspline, length, terms, 1);
  for (Index k = 0; k + 4 < terms; ++k) {
    const double end = double(k + 1) / double(terms - 3);
    double inside = 0;
    for (Index t = 0; t < length; ++t) {
      const double x = (double(t) + 0.5) / double(length);
      if (x >= end) EXPECT_EQ(basis.at(t, k), 0.0) << "column " << k << ", state " << t;
      else inside = std::max(inside, std::abs(basis.at(t, k)));
    }
    EXPECT_GT(inside, 0.01) << "column " << k;
  }
}

// shape_noise scales each DCT coefficient of a draw by its term's scale: the coefficients of the result,
// computed here from the cosines, are the draw's times (1, 0.4, 0.05), and nothing is left outside the span.
TEST(MotionBasis, ShapeNoiseScalesEachTermsCoefficient) {
  const Index T_ = 8, K = 3, D = 2;
  const std::vector<double> spectrum{1.0, 0.4, 0.05};
  MotionBasis<double> basis(MotionBasisKind::kDct, T_, K, D, spectrum);
  std::vector<double> z(static_cast<std::size_t>(T_ * D));
  for (std::size_t i = 0; i < z.size(); ++i) z[i] = std::sin(1.7 * double(i) + 0.3);
  auto coefficient = [&](const std::vector<double>& x, Index k, Index d) {
    double sum = 0;
    for (Index t = 0; t < T_; ++t)
      sum += (k == 0 ? std::sqrt(1.0 / T_) : std::sqrt(2.0 / T_)) *
             std::cos(std::acos(-1.0) * (double(t) + 0.5) * double(k) / double(T_)) * x[static_cast<std::size_t>(t * D + d)];
    return sum;
  };
  std::vector<double> shaped = z;
  basis.shape_noise(shaped.data(), 1);
  for (Index d = 0; d < D; ++d) {
    for (Index k = 0; k < K; ++k) EXPECT_NEAR(coefficient(shaped, k, d), spectrum[k] * coefficient(z, k, d), 1e-12);
    for (Index k = K; k < T_; ++k) EXPECT_NEAR(coefficient(shaped, k, d), 0.0, 1e-12);
  }
  MotionBasis<double> flat(MotionBasisKind::kDct, T_, K, D);
  std::vector<double> unshaped = z;
  flat.shape_noise(unshaped.data(), 1);
  EXPECT_EQ(unshaped, z);  // without a spectrum the draw stays as drawn (each step's result is projected)
}

}  // namespace
}  // namespace r2diff
