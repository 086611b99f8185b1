// The denoiser's architecture, read from the model file's `config` metadata (docs/architecture.md).
#pragma once

#include <cmath>
#include <nlohmann/json.hpp>
#include <string>
#include <type_traits>
#include <vector>

#include "r2diff/error.hpp"
#include "r2diff/motion_basis.hpp"
#include "r2diff/motion_state.hpp"
#include "r2diff/preprocess.hpp"
#include "r2diff/scheduler.hpp"
#include "r2diff/tensor.hpp"

namespace r2diff {

namespace detail {
template <typename T>
struct is_vector : std::false_type {};
template <typename T>
struct is_vector<std::vector<T>> : std::true_type {};
}  // namespace detail

// Whether `value` may be read as a T: nlohmann turns a JSON float into an integer by a plain cast, undefined
// beyond the integer's range (found by the fuzzer: 4.4e102 as an Index), so integer fields take integers only.
template <typename T>
bool json_holds_integers_for(const nlohmann::json& value) {
  if constexpr (std::is_integral_v<T> && !std::is_same_v<T, bool>) {
    return !value.is_number() || value.is_number_integer();
  } else if constexpr (detail::is_vector<T>::value) {
    if (!value.is_array()) return true;  // get_to reports the wrong type itself
    for (const auto& element : value)
      if (!json_holds_integers_for<typename T::value_type>(element)) return false;
    return true;
  } else {
    return true;
  }
}

struct ModelConfig {
  std::string preset;
  Index image_size = 0;  // the network's square input side S
  Index in_channels = kRgbdChannels;  // or kRgbChannels: an RGB-only model, which reads no depth
  std::vector<Index> dims, enc_depths, dec_depths;
  Index feature_dim = 0;  // C, also the transformer width d
  Index num_layers = 0;
  Index num_heads = 0;
  Index ff_dim = 0;
  Index motion_length = 0;  // T
  Index state_dim = kStateDim;
  double step_max_period = 5000;
  double pos_max_period = 10000;
  double block_norm_eps = 1e-6;
  double group_norm_eps = 1e-5;
  double transformer_norm_eps = 1e-5;
  PredictionType prediction_type = PredictionType::kEpsilon;  // what the network outputs (scheduler.hpp)
  bool center_image = false;  // subtract the training images' per-pixel mean (denoiser.image_mean) first
  // > 0: depth is clipped at depth_clip metres before centring, so a far background does not swamp the workspace;
  // 0: depth as preprocessed (files written before the option).
  double depth_clip = 0;
  Index motion_conv_kernel = 0;  // K > 0 (odd): a 1-D convolution over neighbouring states added to the motion tokens
  Index motion_basis = 0;  // K > 0: diffusion within K smooth functions over the T states (motion_basis.hpp)
  MotionBasisKind motion_basis_kind = MotionBasisKind::kDct;  // which functions: DCT-II vectors or cubic B-splines
  std::vector<double> noise_spectrum;  // empty, or K scales in (0, 1] of the noise per basis term (motion_basis.hpp)
  // K' > 0: a refinement from a given motion keeps the first K' DCT terms of its correction to that motion
  // (Model::refine); 0: the refined motion itself.
  Index correction_terms = 0;
  Rotation6d rotation_6d = Rotation6d::kColumns;  // how the network reads the 6-D rotation (motion_state.hpp)

  Index levels() const { return static_cast<Index>(dims.size()); }
  Index head_hidden() const { return feature_dim / 2; }
  Index tokens() const { return 2 * motion_length + 1; }
  // Side of encoder level i: S / 4 / 2^i.
  Index level_size(Index i) const { return image_size / 4 >> i; }

  static ModelConfig from_json(const std::string& text) {
    const nlohmann::json json = nlohmann::json::parse(text, nullptr, false);
    if (json.is_discarded() || !json.is_object()) throw Error("config: metadata is not a JSON object");
    // A field this engine does not know is an option it would ignore and so predict wrongly with.
    for (const auto& item : json.items())
      if (!known_field(item.key()))
        throw Error("config: unknown field '" + item.key() + "' (an option of a newer r2diff than this engine?)");
    ModelConfig c;
    auto get = [&](const char* key, auto& value) {
      if (!json.contains(key)) throw Error(std::string("config: missing field '") + key + "'");
      if (!json_holds_integers_for<std::decay_t<decltype(value)>>(json.at(key)))
        throw Error(std::string("config: field '") + key + "' has the wrong type (an integer is expected)");
      try {
        json.at(key).get_to(value);
      } catch (const nlohmann::json::exception&) {
        throw Error(std::string("config: field '") + key + "' has the wrong type");
      }
    };
    get("preset", c.preset);
    get("image_size", c.image_size);
    get("in_channels", c.in_channels);
    get("dims", c.dims);
    get("enc_depths", c.enc_depths);
    get("dec_depths", c.dec_depths);
    get("feature_dim", c.feature_dim);
    get("num_layers", c.num_layers);
    get("num_heads", c.num_heads);
    get("ff_dim", c.ff_dim);
    get("motion_length", c.motion_length);
    get("state_dim", c.state_dim);
    get("step_max_period", c.step_max_period);
    get("pos_max_period", c.pos_max_period);
    get("block_norm_eps", c.block_norm_eps);
    get("group_norm_eps", c.group_norm_eps);
    get("transformer_norm_eps", c.transformer_norm_eps);
    // Absent in files written before the options: raw states, no convolution, epsilon, the image as it is.
    if (json.contains("motion_basis")) get("motion_basis", c.motion_basis);
    if (json.contains("motion_conv_kernel")) get("motion_conv_kernel", c.motion_conv_kernel);
    if (json.contains("noise_spectrum")) get("noise_spectrum", c.noise_spectrum);
    if (json.contains("correction_terms")) get("correction_terms", c.correction_terms);
    if (json.contains("motion_basis_kind")) {
      std::string name;
      get("motion_basis_kind", name);
      c.motion_basis_kind = motion_basis_kind_from_string(name);
    }
    if (json.contains("center_image")) get("center_image", c.center_image);
    if (json.contains("depth_clip")) get("depth_clip", c.depth_clip);
    if (json.contains("rotation_6d")) {
      std::string name;
      get("rotation_6d", name);
      if (name == "columns") c.rotation_6d = Rotation6d::kColumns;
      else if (name == "rows") c.rotation_6d = Rotation6d::kRows;
      else throw Error("config: rotation_6d must be 'columns' or 'rows', got '" + name + "'");
    }
    if (json.contains("prediction_type")) {
      std::string name;
      get("prediction_type", name);
      c.prediction_type = prediction_type_from_string(name);
    }
    c.validate();
    return c;
  }

  // The fields python/r2diff/model/config.py writes; drop_path_rate, layer_scale_init and notes are for training
  // and people only.
  static bool known_field(const std::string& key) {
    static const char* const kFields[] = {
        "preset", "image_size", "in_channels", "dims", "enc_depths", "dec_depths", "drop_path_rate",
        "layer_scale_init", "feature_dim", "num_layers", "num_heads", "ff_dim", "motion_length", "state_dim",
        "step_max_period", "pos_max_period", "block_norm_eps", "group_norm_eps", "transformer_norm_eps",
        "motion_basis", "motion_basis_kind", "noise_spectrum", "correction_terms", "motion_conv_kernel", "prediction_type",
        "center_image", "depth_clip", "rotation_6d", "notes"};
    for (const char* field : kFields)
      if (key == field) return true;
    return false;
  }

  void validate() const {
    auto fail = [](const std::string& what) { throw Error("config: " + what); };
    if (state_dim != kStateDim) fail("state_dim must be " + std::to_string(kStateDim) + " ([u, v, z, r6d, g]), got " + std::to_string(state_dim));
    if (in_channels != kRgbChannels && in_channels != kRgbdChannels)
      fail("in_channels must be 4 (RGB + depth) or 3 (RGB only), got " + std::to_string(in_channels));
    if (dims.empty() || dims.size() != enc_depths.size() || dec_depths.size() + 1 != dims.size())
      fail("dims, enc_depths and dec_depths must have n, n and n - 1 entries");
    for (const Index d : dims)
      if (d <= 0 || d % 2) fail("every entry of dims must be positive and even");
    const Index reduction = Index{4} << (levels() - 1);
    if (image_size <= 0 || image_size % reduction)
      fail("image_size " + std::to_string(image_size) + " must be a positive multiple of " + std::to_string(reduction));
    if (feature_dim <= 0 || feature_dim % 4 || num_heads <= 0 || feature_dim % num_heads)
      fail("feature_dim must be a multiple of 4 and of num_heads");
    if (num_layers < 0 || ff_dim <= 0) fail("num_layers must be >= 0 and ff_dim > 0");
    if (motion_length < 2) fail("motion_length must be at least 2");
    if (motion_conv_kernel < 0 || (motion_conv_kernel > 0 && motion_conv_kernel % 2 == 0))
      fail("motion_conv_kernel must be 0 or a positive odd number, got " + std::to_string(motion_conv_kernel));
    if (motion_basis < 0 || motion_basis > motion_length)
      fail("motion_basis must lie in 0..motion_length, got " + std::to_string(motion_basis));
    if (correction_terms < 0 || correction_terms > motion_length)
      fail("correction_terms must lie in 0..motion_length, got " + std::to_string(correction_terms));
    if (motion_basis_kind == MotionBasisKind::kBspline && motion_basis > 0 && motion_basis <= kBsplineDegree)
      fail("a bspline motion basis needs motion_basis > " + std::to_string(kBsplineDegree) + " (cubic B-splines), got " +
           std::to_string(motion_basis));
    if (motion_basis_kind != MotionBasisKind::kDct && !noise_spectrum.empty())
      fail("noise_spectrum scales the terms of a dct motion basis, not of a bspline one");
    if (!noise_spectrum.empty() && static_cast<Index>(noise_spectrum.size()) != motion_basis)
      fail("noise_spectrum needs one scale per term of the motion basis (" + std::to_string(motion_basis) + "), got " +
           std::to_string(noise_spectrum.size()));
    for (const double s : noise_spectrum)
      if (!(s > 0 && s <= 1)) fail("noise_spectrum scales must lie in (0, 1], got " + std::to_string(s));
    if (!(depth_clip >= 0 && std::isfinite(depth_clip)))
      fail("depth_clip must be a finite number of metres >= 0 (0: no clip), got " + std::to_string(depth_clip));
  }
};

}  // namespace r2diff
