// Reading a layer's parameters out of a model file under a name prefix, with the shapes checked.
#pragma once

#include <cstdint>
#include <string>
#include <vector>

#include "r2diff/safetensors.hpp"
#include "r2diff/tensor.hpp"

namespace r2diff::ops {

// Weights are floating point; an integer tensor under a weight's name is a corrupt or foreign file.
template <typename T>
Buffer<T> load_parameter(const SafetensorsFile& file, const std::string& name, std::vector<std::int64_t> shape) {
  const DType dtype = file.tensor(name).dtype;
  if (dtype != DType::kF32 && dtype != DType::kF64 && dtype != DType::kF16 && dtype != DType::kBF16)
    throw Error(file.path() + ": tensor '" + name + "' has dtype " + dtype_name(dtype) + ", expected F32, F64, F16 or BF16");
  return file.read<T>(name, shape);
}

inline std::string join(const std::string& prefix, const std::string& name) {
  return prefix.empty() ? name : prefix + "." + name;
}

}  // namespace r2diff::ops
