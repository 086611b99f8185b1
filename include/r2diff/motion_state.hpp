// The state of one motion waypoint, the dataset contract shared with the Python toolchain
// (python/r2diff/motion_state.py): [u, v, z, r6d (6), g] — pixel position and camera depth of the hand,
// its camera-frame rotation as the first two columns of the rotation matrix, and the grasp (1 = open).
#pragma once

namespace r2diff {

inline constexpr int kStateDim = 10;
inline constexpr int kStateU = 0, kStateV = 1, kStateZ = 2, kStateRotation = 3, kStateGrasp = 9;

// How a network reads the 6-D rotation: our datasets store the first two columns of the matrix; a network
// trained by the authors' code (r2diff import-checkpoint) the first two rows. The model file's config names
// it; Model::denormalise always returns columns.
enum class Rotation6d { kColumns, kRows };

}  // namespace r2diff
