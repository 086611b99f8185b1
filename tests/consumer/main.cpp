#include <r2diff/r2diff.hpp>

#include <cstdio>
#include <cstring>

int main() {
  std::printf("r2diff %s\n", r2diff::kVersionString);
  return std::strlen(r2diff::kVersionString) > 0 ? 0 : 1;
}
