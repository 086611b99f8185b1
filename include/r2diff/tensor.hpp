// Buffers and matrix views the engine computes on. Feature maps are channels-last (H, W, C) so that a
// pixel's C channels are contiguous: convolutions become GEMMs and the STE gather reads one run.
#pragma once

#include <Eigen/Core>
#include <cstddef>
#include <vector>

namespace r2diff {

using Index = Eigen::Index;

template <typename T>
using RowMatrix = Eigen::Matrix<T, Eigen::Dynamic, Eigen::Dynamic, Eigen::RowMajor>;
template <typename T>
using MatrixMap = Eigen::Map<RowMatrix<T>>;
template <typename T>
using ConstMatrixMap = Eigen::Map<const RowMatrix<T>>;
template <typename T>
using VectorMap = Eigen::Map<Eigen::Matrix<T, Eigen::Dynamic, 1>>;
template <typename T>
using ConstVectorMap = Eigen::Map<const Eigen::Matrix<T, Eigen::Dynamic, 1>>;

// Heap storage sized once, at load or construction; the hot path only writes into it.
template <typename T>
using Buffer = std::vector<T, Eigen::aligned_allocator<T>>;

}  // namespace r2diff
