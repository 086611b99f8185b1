// 6-D rotations (Zhou et al.: the first two columns of the matrix), back to a matrix by Gram-Schmidt,
// and to a unit quaternion.
#pragma once

#include <Eigen/Geometry>

namespace r2diff {

// r6d = [R00, R10, R20, R01, R11, R21] (column-major first two columns).
template <typename T>
Eigen::Matrix<T, 3, 3> rotation_from_6d(const T* r6d) {
  const Eigen::Matrix<T, 3, 1> a1(r6d[0], r6d[1], r6d[2]), a2(r6d[3], r6d[4], r6d[5]);
  const Eigen::Matrix<T, 3, 1> b1 = a1.normalized();
  const Eigen::Matrix<T, 3, 1> b2 = (a2 - b1.dot(a2) * b1).normalized();
  Eigen::Matrix<T, 3, 3> r;
  r.col(0) = b1;
  r.col(1) = b2;
  r.col(2) = b1.cross(b2);
  return r;
}

template <typename T>
void rotation_to_6d(const Eigen::Matrix<T, 3, 3>& r, T* r6d) {
  for (int i = 0; i < 3; ++i) {
    r6d[i] = r(i, 0);
    r6d[3 + i] = r(i, 1);
  }
}

// The 6-D form of the transposed rotation (rows <-> columns), after Gram-Schmidt; `in` may equal `out`.
template <typename T>
void rotation_6d_transposed(const T* in, T* out) {
  const Eigen::Matrix<T, 3, 3> transposed = rotation_from_6d(in).transpose();
  rotation_to_6d(transposed, out);
}

// Unit quaternion (w, x, y, z) with w >= 0.
template <typename T>
Eigen::Quaternion<T> quaternion_from_rotation(const Eigen::Matrix<T, 3, 3>& r) {
  Eigen::Quaternion<T> q(r);
  q.normalize();
  if (q.w() < T(0)) q.coeffs() *= T(-1);
  return q;
}

}  // namespace r2diff
