#include <gtest/gtest.h>

#include <string>

#include "r2diff/r2diff.hpp"

TEST(Version, HeaderMatchesCMakeProject) {
  const std::string from_numbers = std::to_string(r2diff::kVersionMajor) + "." +
                                   std::to_string(r2diff::kVersionMinor) + "." +
                                   std::to_string(r2diff::kVersionPatch);
  EXPECT_EQ(from_numbers, R2DIFF_CMAKE_VERSION);
  EXPECT_EQ(std::string(r2diff::kVersionString), R2DIFF_CMAKE_VERSION);
}
