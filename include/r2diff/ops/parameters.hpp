// Reading a layer's parameters out of a model file under a name prefix, with the shapes checked.
#pragma once

#include <cstdint>
#include <string>
#include <vector>

#include "r2diff/safetensors.hpp"
#include "r2diff/tensor.hpp"

namespace r2diff::ops {

template <typename T>
Buffer<T> load_parameter(const SafetensorsFile& file, const std::string& name, std::vector<std::int64_t> shape) {
  return to_buffer(file.read<T>(name, shape));
}

inline std::string join(const std::string& prefix, const std::string& name) {
  return prefix.empty() ? name : prefix + "." + name;
}

}  // namespace r2diff::ops
