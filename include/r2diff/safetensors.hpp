// Reader of the safetensors layout: u64 little-endian header length N, N bytes of JSON
// {name: {dtype, shape, data_offsets: [begin, end]}, "__metadata__": {str: str}}, then the data bytes.
// Everything is validated before a single tensor byte is read; errors name the tensor and the problem.
#pragma once

#include <algorithm>
#include <cmath>
#include <cstddef>
#include <cstdint>
#include <cstring>
#include <map>
#include <set>
#include <nlohmann/json.hpp>
#include <string>
#include <type_traits>
#include <vector>

#include "r2diff/error.hpp"
#include "r2diff/mapped_file.hpp"
#include "r2diff/tensor.hpp"

namespace r2diff {

enum class DType { kF64, kF32, kF16, kBF16, kI64, kI32, kI16, kI8, kU8, kBool };

inline std::size_t dtype_size(DType dtype) {
  switch (dtype) {
    case DType::kF64:
    case DType::kI64: return 8;
    case DType::kF32:
    case DType::kI32: return 4;
    case DType::kF16:
    case DType::kBF16:
    case DType::kI16: return 2;
    default: return 1;
  }
}

inline const char* dtype_name(DType dtype) {
  switch (dtype) {
    case DType::kF64: return "F64";
    case DType::kF32: return "F32";
    case DType::kF16: return "F16";
    case DType::kBF16: return "BF16";
    case DType::kI64: return "I64";
    case DType::kI32: return "I32";
    case DType::kI16: return "I16";
    case DType::kI8: return "I8";
    case DType::kU8: return "U8";
    default: return "BOOL";
  }
}

inline DType parse_dtype(const std::string& name, const std::string& tensor) {
  static const std::map<std::string, DType> kNames = {
      {"F64", DType::kF64}, {"F32", DType::kF32}, {"F16", DType::kF16}, {"BF16", DType::kBF16},
      {"I64", DType::kI64}, {"I32", DType::kI32}, {"I16", DType::kI16}, {"I8", DType::kI8},
      {"U8", DType::kU8},   {"BOOL", DType::kBool}};
  const auto it = kNames.find(name);
  if (it == kNames.end()) throw Error("tensor '" + tensor + "': unknown dtype '" + name + "'");
  return it->second;
}

struct TensorEntry {
  std::string name;
  DType dtype = DType::kF32;
  std::vector<std::int64_t> shape;
  std::size_t begin = 0;  // byte offsets inside the data section
  std::size_t end = 0;
  const std::byte* data = nullptr;

  std::int64_t numel() const {
    std::int64_t n = 1;
    for (const auto d : shape) n *= d;
    return n;
  }
};

inline std::string shape_string(const std::vector<std::int64_t>& shape) {
  std::string out = "[";
  for (std::size_t i = 0; i < shape.size(); ++i) out += (i ? ", " : "") + std::to_string(shape[i]);
  return out + "]";
}

class SafetensorsFile {
 public:
  // The safetensors project caps the header at 100 MB; a larger length means a corrupt file.
  static constexpr std::uint64_t kMaxHeaderBytes = 100u << 20;

  explicit SafetensorsFile(const std::string& path) : path_(path), file_(path) { parse(); }

  const std::string& path() const { return path_; }
  const std::map<std::string, std::string>& metadata() const { return metadata_; }
  const std::map<std::string, TensorEntry>& tensors() const { return tensors_; }
  bool contains(const std::string& name) const { return tensors_.count(name) != 0; }

  const TensorEntry& tensor(const std::string& name) const {
    const auto it = tensors_.find(name);
    if (it == tensors_.end()) throw Error(path_ + ": missing tensor '" + name + "'");
    return it->second;
  }

  // Whether read() was called for the tensor: lets a loader find tensors its architecture never asked for.
  bool was_read(const std::string& name) const { return read_.count(name) != 0; }

  const std::string& metadata_value(const std::string& key) const {
    const auto it = metadata_.find(key);
    if (it == metadata_.end()) throw Error(path_ + ": missing metadata field '" + key + "'");
    return it->second;
  }

  // The tensor converted to Scalar, after checking its shape. Integer and float dtypes both convert.
  template <typename Scalar>
  Buffer<Scalar> read(const std::string& name, const std::vector<std::int64_t>& expected_shape) const {
    check_shape(name, expected_shape);
    return read<Scalar>(name);
  }

  // The tensor in place inside the mapping, validated like read() (shape, finite values), when it is
  // stored as Scalar at an address aligned for Scalar; otherwise null (then read() copies and converts).
  // The pointer lives as long as this object: no copy, and no fresh pages to fault in.
  template <typename Scalar>
  const Scalar* view(const std::string& name, const std::vector<std::int64_t>& expected_shape) const {
    check_shape(name, expected_shape);
    const TensorEntry& entry = tensor(name);
    if (!same_type<Scalar>(entry) || reinterpret_cast<std::uintptr_t>(entry.data) % alignof(Scalar) != 0) return nullptr;
    read_.insert(name);
    check_finite<Scalar>(entry);
    return reinterpret_cast<const Scalar*>(entry.data);
  }

  template <typename Scalar>
  Buffer<Scalar> read(const std::string& name) const {
    const TensorEntry& entry = tensor(name);
    read_.insert(name);
    Buffer<Scalar> out(static_cast<std::size_t>(entry.numel()));
    if (same_type<Scalar>(entry)) {  // the common case, a plain copy
      check_finite<Scalar>(entry);
      if (!out.empty()) std::memcpy(out.data(), entry.data, out.size() * sizeof(Scalar));
      return out;
    }
    for (std::size_t i = 0; i < out.size(); ++i) {
      const double value = element(entry, i);
      if (!std::isfinite(value)) throw non_finite(name, i);
      out[i] = static_cast<Scalar>(value);
    }
    return out;
  }

 private:
  void check_shape(const std::string& name, const std::vector<std::int64_t>& expected_shape) const {
    const TensorEntry& entry = tensor(name);
    if (entry.shape != expected_shape)
      throw Error(path_ + ": tensor '" + name + "' has shape " + shape_string(entry.shape) + ", expected " +
                  shape_string(expected_shape));
  }

  template <typename Scalar>
  static bool same_type(const TensorEntry& entry) {
    return (std::is_same_v<Scalar, float> && entry.dtype == DType::kF32) ||
           (std::is_same_v<Scalar, double> && entry.dtype == DType::kF64);
  }

  // A NaN or inf anywhere in a model poisons every prediction: refuse it at load, by name.
  Error non_finite(const std::string& name, std::size_t i) const {
    return Error(path_ + ": tensor '" + name + "' holds a non-finite value at element " + std::to_string(i));
  }

  // Throws non_finite for the first NaN or inf of a float tensor stored as Scalar. NaN and inf are the
  // values whose magnitude bits reach the all-ones exponent, so one branch-free max over the magnitudes
  // decides (a reduction the compiler vectorises); the element is searched for only on failure.
  template <typename Scalar>
  void check_finite(const TensorEntry& entry) const {
    using Bits = std::conditional_t<sizeof(Scalar) == 4, std::uint32_t, std::uint64_t>;
    constexpr Bits kMagnitude = ~Bits{0} >> 1;
    constexpr Bits kInfinity = static_cast<Bits>(sizeof(Scalar) == 4 ? 0x7f800000u : 0x7ff0000000000000u);
    const std::size_t n = static_cast<std::size_t>(entry.numel());
    Bits largest = 0;
    for (std::size_t i = 0; i < n; ++i) {
      Bits bits;
      std::memcpy(&bits, entry.data + i * sizeof(Bits), sizeof(Bits));
      largest = std::max<Bits>(largest, bits & kMagnitude);
    }
    if (largest < kInfinity) return;
    for (std::size_t i = 0; i < n; ++i)
      if (!std::isfinite(load<Scalar>(entry.data + i * sizeof(Scalar)))) throw non_finite(entry.name, i);
  }

  static double element(const TensorEntry& e, std::size_t i) {
    const std::byte* p = e.data + i * dtype_size(e.dtype);
    switch (e.dtype) {
      case DType::kF64: return load<double>(p);
      case DType::kF32: return load<float>(p);
      case DType::kF16: return half_to_float(load<std::uint16_t>(p));
      case DType::kBF16: {
        const std::uint32_t bits = std::uint32_t{load<std::uint16_t>(p)} << 16;
        float f;
        std::memcpy(&f, &bits, 4);
        return f;
      }
      case DType::kI64: return static_cast<double>(load<std::int64_t>(p));
      case DType::kI32: return load<std::int32_t>(p);
      case DType::kI16: return load<std::int16_t>(p);
      case DType::kI8: return load<std::int8_t>(p);
      default: return load<std::uint8_t>(p);
    }
  }

  template <typename T>
  static T load(const std::byte* p) {
    T value;
    std::memcpy(&value, p, sizeof(T));  // tensors need not be aligned for T inside the file
    return value;
  }

  static float half_to_float(std::uint16_t h) {
    const std::uint32_t sign = std::uint32_t{h & 0x8000u} << 16;
    std::uint32_t exponent = (h >> 10) & 0x1fu;
    std::uint32_t mantissa = h & 0x3ffu;
    std::uint32_t bits;
    if (exponent == 0x1f) {
      bits = sign | 0x7f800000u | (mantissa << 13);
    } else if (exponent == 0) {
      if (mantissa == 0) {
        bits = sign;
      } else {  // subnormal: renormalise
        int shift = 0;
        while ((mantissa & 0x400u) == 0) {
          mantissa <<= 1;
          ++shift;
        }
        mantissa &= 0x3ffu;
        bits = sign | (static_cast<std::uint32_t>(113 - shift) << 23) | (mantissa << 13);
      }
    } else {
      bits = sign | ((exponent + 112) << 23) | (mantissa << 13);
    }
    float f;
    std::memcpy(&f, &bits, 4);
    return f;
  }

  void parse() {
    const std::size_t size = file_.size();
    if (size < 8) throw Error(path_ + ": truncated file (" + std::to_string(size) + " bytes, no header length)");
    std::uint64_t header_length = 0;
    for (int i = 7; i >= 0; --i) header_length = (header_length << 8) | static_cast<std::uint8_t>(file_.data()[i]);
    if (header_length > kMaxHeaderBytes)
      throw Error(path_ + ": header length " + std::to_string(header_length) + " exceeds the cap of " +
                  std::to_string(kMaxHeaderBytes) + " bytes");
    if (header_length > size - 8)
      throw Error(path_ + ": header length " + std::to_string(header_length) + " runs past the end of the file (" +
                  std::to_string(size) + " bytes)");
    const char* header = reinterpret_cast<const char*>(file_.data() + 8);
    nlohmann::json json = nlohmann::json::parse(header, header + header_length, nullptr, false);
    if (json.is_discarded()) throw Error(path_ + ": header is not valid JSON");
    if (!json.is_object()) throw Error(path_ + ": header JSON is not an object");

    const std::byte* data = file_.data() + 8 + header_length;
    const std::size_t data_size = size - 8 - static_cast<std::size_t>(header_length);
    for (auto it = json.begin(); it != json.end(); ++it) {
      if (it.key() == "__metadata__") {
        parse_metadata(it.value());
      } else {
        tensors_.emplace(it.key(), parse_entry(it.key(), it.value(), data, data_size));
      }
    }
    check_no_overlaps();
  }

  void parse_metadata(const nlohmann::json& value) {
    if (!value.is_object()) throw Error(path_ + ": __metadata__ is not an object");
    for (auto it = value.begin(); it != value.end(); ++it) {
      if (!it.value().is_string()) throw Error(path_ + ": __metadata__ field '" + it.key() + "' is not a string");
      metadata_[it.key()] = it.value().get<std::string>();
    }
  }

  TensorEntry parse_entry(const std::string& name, const nlohmann::json& value, const std::byte* data,
                          std::size_t data_size) const {
    const std::string where = path_ + ": tensor '" + name + "'";
    if (!value.is_object() || !value.contains("dtype") || !value.contains("shape") ||
        !value.contains("data_offsets"))
      throw Error(where + ": entry needs dtype, shape and data_offsets");
    if (!value["dtype"].is_string()) throw Error(where + ": dtype is not a string");
    TensorEntry entry;
    entry.name = name;
    entry.dtype = parse_dtype(value["dtype"].get<std::string>(), name);
    const auto& shape = value["shape"];
    if (!shape.is_array()) throw Error(where + ": shape is not an array");
    std::uint64_t numel = 1;
    for (const auto& dim : shape) {
      if (!dim.is_number_unsigned()) throw Error(where + ": shape holds a non-integer or negative dimension");
      const std::uint64_t d = dim.get<std::uint64_t>();
      if (d != 0 && numel > (std::uint64_t{1} << 48) / d) throw Error(where + ": shape is implausibly large");
      numel *= d;
      entry.shape.push_back(static_cast<std::int64_t>(d));
    }
    const auto& offsets = value["data_offsets"];
    if (!offsets.is_array() || offsets.size() != 2 || !offsets[0].is_number_unsigned() ||
        !offsets[1].is_number_unsigned())
      throw Error(where + ": data_offsets must be two non-negative integers");
    const std::uint64_t begin = offsets[0].get<std::uint64_t>();
    const std::uint64_t end = offsets[1].get<std::uint64_t>();
    if (begin > end) throw Error(where + ": data_offsets begin after they end");
    if (end > data_size)
      throw Error(where + ": data_offsets end at byte " + std::to_string(end) + " past the data section (" +
                  std::to_string(data_size) + " bytes): the file is truncated or corrupt");
    if (end - begin != numel * dtype_size(entry.dtype))
      throw Error(where + ": holds " + std::to_string(end - begin) + " bytes but shape " + shape_string(entry.shape) +
                  " of " + dtype_name(entry.dtype) + " needs " + std::to_string(numel * dtype_size(entry.dtype)));
    entry.begin = static_cast<std::size_t>(begin);
    entry.end = static_cast<std::size_t>(end);
    entry.data = data + begin;
    return entry;
  }

  void check_no_overlaps() const {
    std::vector<const TensorEntry*> sorted;
    for (const auto& item : tensors_)
      if (item.second.end > item.second.begin) sorted.push_back(&item.second);
    std::sort(sorted.begin(), sorted.end(), [](auto* a, auto* b) { return a->begin < b->begin; });
    for (std::size_t i = 1; i < sorted.size(); ++i)
      if (sorted[i]->begin < sorted[i - 1]->end)
        throw Error(path_ + ": tensors '" + sorted[i - 1]->name + "' and '" + sorted[i]->name + "' overlap");
  }

  std::string path_;
  MappedFile file_;
  std::map<std::string, TensorEntry> tensors_;
  std::map<std::string, std::string> metadata_;
  mutable std::set<std::string> read_;
};

}  // namespace r2diff
