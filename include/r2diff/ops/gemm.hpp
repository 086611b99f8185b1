// C = A * B^T (+ bias per column): the one matrix product every layer goes through, so that the
// kernel behind it can be changed in one place. A is m x k, B is n x k (PyTorch's weight layout), C m x n.
#pragma once

#include "r2diff/tensor.hpp"

namespace r2diff::ops {

template <typename T>
void matmul_nt(const T* a, const T* b, const T* bias, T* c, Index m, Index n, Index k) {
  ConstMatrixMap<T> A(a, m, k);
  ConstMatrixMap<T> B(b, n, k);
  MatrixMap<T> C(c, m, n);
  C.noalias() = A * B.transpose();
  if (bias != nullptr) C.rowwise() += ConstVectorMap<T>(bias, n).transpose();
}

}  // namespace r2diff::ops
