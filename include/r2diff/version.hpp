// r2diff engine version. Kept equal to CMake's project version and the Python package's by a test.
#pragma once

#define R2DIFF_VERSION_MAJOR 0
#define R2DIFF_VERSION_MINOR 1
#define R2DIFF_VERSION_PATCH 0

namespace r2diff {

inline constexpr int kVersionMajor = R2DIFF_VERSION_MAJOR;
inline constexpr int kVersionMinor = R2DIFF_VERSION_MINOR;
inline constexpr int kVersionPatch = R2DIFF_VERSION_PATCH;
inline constexpr const char* kVersionString = "0.1.0";

}  // namespace r2diff
