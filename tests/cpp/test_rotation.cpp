// 6-D rotations: both conventions against the matrix they come from (Eigen's AngleAxis as the reference).
#include <gtest/gtest.h>

#include <Eigen/Geometry>

#include "r2diff/rotation.hpp"

namespace {

Eigen::Matrix3d some_rotation() {
  return (Eigen::AngleAxisd(0.7, Eigen::Vector3d(1, 2, 3).normalized()) * Eigen::AngleAxisd(-1.9, Eigen::Vector3d::UnitZ()))
      .toRotationMatrix();
}

TEST(Rotation6d, ColumnsRoundTrip) {
  const Eigen::Matrix3d r = some_rotation();
  double r6d[6];
  r2diff::rotation_to_6d(r, r6d);
  EXPECT_EQ(r6d[1], r(1, 0));
  EXPECT_EQ(r6d[3], r(0, 1));
  EXPECT_LT((r2diff::rotation_from_6d(r6d) - r).cwiseAbs().maxCoeff(), 1e-12);
}

TEST(Rotation6d, TransposedIsTheFirstTwoRowsAndItsOwnInverse) {
  const Eigen::Matrix3d r = some_rotation();
  double columns[6], rows[6], back[6];
  r2diff::rotation_to_6d(r, columns);
  r2diff::rotation_6d_transposed(columns, rows);
  const double expected[6] = {r(0, 0), r(0, 1), r(0, 2), r(1, 0), r(1, 1), r(1, 2)};
  for (int i = 0; i < 6; ++i) EXPECT_NEAR(rows[i], expected[i], 1e-12) << i;
  r2diff::rotation_6d_transposed(rows, back);
  for (int i = 0; i < 6; ++i) EXPECT_NEAR(back[i], columns[i], 1e-12) << i;
  r2diff::rotation_6d_transposed(rows, rows);  // in place
  for (int i = 0; i < 6; ++i) EXPECT_NEAR(rows[i], columns[i], 1e-12) << i;
}

}  // namespace
