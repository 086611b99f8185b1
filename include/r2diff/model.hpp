// A model file loaded for inference: every tensor validated against the config, the encoder, the
// denoiser, the schedule, normaliser, camera and retrieval indexes, and the embedded self-test run.
// All buffers are sized here; the pipeline steps below neither allocate nor throw.
#pragma once

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <nlohmann/json.hpp>
#include <string>
#include <vector>

#include "r2diff/camera.hpp"
#include "r2diff/denoiser.hpp"
#include "r2diff/encoded_image.hpp"
#include "r2diff/feature_map_index.hpp"
#include "r2diff/image_encoder.hpp"
#include "r2diff/pixel_index.hpp"
#include "r2diff/preprocess.hpp"
#include "r2diff/motion_basis.hpp"
#include "r2diff/motion_timing.hpp"
#include "r2diff/retrieval_index.hpp"
#include "r2diff/rotation.hpp"
#include "r2diff/refinement.hpp"
#include "r2diff/schedule.hpp"
#include "r2diff/scheduler.hpp"

namespace r2diff {

inline constexpr int kModelFormatVersion = 1;

// How a file's prediction picks the motion it refines (metadata retrieval.rule, docs/model-format.md).
enum class RetrievalRule {
  kSte,             // "ste" (the paper's; files without a rule): the nearest entry by STE distance
  kFeatureMapMean,  // "feature-map-mean": the mean motion of the k entries of nearest pooled feature maps
  kPixelsMean,      // "pixels-mean": the mean motion of the k entries of nearest standardised pooled pixels
};

// The rule's name in the file (retrieval.rule).
inline const char* rule_name(RetrievalRule rule) {
  switch (rule) {
    case RetrievalRule::kFeatureMapMean: return "feature-map-mean";
    case RetrievalRule::kPixelsMean: return "pixels-mean";
    case RetrievalRule::kSte: break;
  }
  return "ste";
}

enum class Start {
  kRetrieved,  // R2-Diff: refine the retrieved motions from step n
  kRandom,     // Basic diffusion: denoise pure noise from step N
};

// metadata[section][key] as V, or fallback when the key is absent; a value of the wrong type is an Error
// that names the field.
template <typename V>
V metadata_field(const nlohmann::json& meta, const std::string& path, const char* section, const char* key, V fallback) {
  const auto& object = meta.at(section);
  if (!object.is_object()) throw Error(path + ": metadata field '" + section + "' is not a JSON object");
  if (!object.contains(key)) return fallback;
  if (!json_holds_integers_for<V>(object.at(key)))
    throw Error(path + ": metadata field '" + section + "." + key + "' has the wrong type (an integer is expected)");
  try {
    return object.at(key).get<V>();
  } catch (const nlohmann::json::exception&) {
    throw Error(path + ": metadata field '" + section + "." + key + "' has the wrong type");
  }
}

// metadata[section][key] as a string, or fallback when the key is absent; any other JSON type is an Error that
// names the field.
inline std::string metadata_string(const nlohmann::json& meta, const std::string& path, const char* section,
                                   const char* key, const char* fallback) {
  const auto& object = meta.at(section);
  if (!object.is_object()) throw Error(path + ": metadata field '" + section + "' is not a JSON object");
  if (!object.contains(key)) return fallback;
  if (!object.at(key).is_string()) throw Error(path + ": metadata field '" + section + "." + key + "' is not a string");
  return object.at(key).get<std::string>();
}

struct LoadOptions {
  Index max_batch = 1;        // most motions refined together (top-k candidates)
  bool run_self_test = true;  // run the file's own prediction check at load
  int threads = 1;            // threads of the pool retrieve() runs on: the index is searched in this many blocks
  IndexPrecision index_precision = IndexPrecision::kScalar;  // storage of the retrieval index features
  // Read a float32 index straight from the file's mapping (fast load) instead of copying it: then predict
  // reads file-backed pages, which the kernel may evict under memory pressure (docs/engine.md).
  bool index_in_place = true;
};

template <typename T>
class Model;
template <typename T>
void check_self_test(Model<T>& model);  // r2diff/self_test.hpp

template <typename T>
class Model {
 public:
  explicit Model(const std::string& path, LoadOptions options = {})
      : file_(path),
        meta_(parse_metadata(file_)),
        config_(read_config(file_)),
        schedule_(read_betas(file_, meta_)),
        scheduler_(schedule_, config_.prediction_type),
        encoder_(file_, "denoiser", config_),
        denoiser_(file_, "denoiser", config_, scheduler_.residual_scales(), checked_batch(options.max_batch)),
        correction_(MotionBasisKind::kDct, config_.motion_length, config_.correction_terms, config_.state_dim) {
    const std::string& where = file_.path();
    refine_step_ = metadata_field(meta_, where, "schedule", "refine_step", schedule_.steps() / 2);
    if (refine_step_ < 0 || refine_step_ > schedule_.steps())
      throw Error(where + ": schedule.refine_step " + std::to_string(refine_step_) + " outside 0..N");
    norm_min_ = file_.read<double>("normaliser.min", {config_.state_dim});
    norm_max_ = file_.read<double>("normaliser.max", {config_.state_dim});
    for (Index i = 0; i < config_.state_dim; ++i)
      if (norm_max_[i] < norm_min_[i]) throw Error(where + ": normaliser.max < normaliser.min in dimension " + std::to_string(i));
    const auto K = file_.read<double>("camera.intrinsics", {3, 3});
    const auto E = file_.read<double>("camera.extrinsics", {4, 4});
    for (int r = 0; r < 3; ++r)
      for (int c = 0; c < 3; ++c) camera_.intrinsics(r, c) = K[static_cast<std::size_t>(r * 3 + c)];
    for (int r = 0; r < 4; ++r)
      for (int c = 0; c < 4; ++c) camera_.world_to_camera(r, c) = E[static_cast<std::size_t>(r * 4 + c)];
    preprocessor_.stored_size = metadata_field(meta_, where, "preprocess", "stored_image_size", Index{0});
    preprocessor_.network_size = config_.image_size;
    preprocessor_.channels = config_.in_channels;
    if (preprocessor_.stored_size < config_.image_size || preprocessor_.stored_size % config_.image_size)
      throw Error(where + ": preprocess.stored_image_size " + std::to_string(preprocessor_.stored_size) +
                  " is not a positive multiple of the network image size " + std::to_string(config_.image_size));
    index_ = RetrievalIndex<T>::load(file_, metadata_field(meta_, where, "retrieval", "count", Index{0}), config_.motion_length,
                                     config_.feature_dim, options.index_precision, options.index_in_place);
    read_retrieval_rule();
    timing_ = MotionTiming::load(file_, meta_.contains("motion") ? meta_["motion"] : nlohmann::json(), index_.count,
                                 config_.motion_length);
    check_every_weight_used();

    const Index S = config_.image_size, states = config_.motion_length * config_.state_dim;
    image_.resize(static_cast<std::size_t>(S * S * config_.in_channels));
    retrieval_ = index_.workspace(std::max(options.threads, 1));
    pooled_query_.resize(static_cast<std::size_t>(feature_maps_.map_values()));
    neighbour_distances_.resize(static_cast<std::size_t>(averages() ? index_.count : 0));
    work_.output.resize(static_cast<std::size_t>(denoiser_.max_batch() * states));
    work_.noise.resize(static_cast<std::size_t>(denoiser_.max_batch() * states));
    work_.taus.resize(static_cast<std::size_t>(schedule_.steps() + 1));
    if (config_.correction_terms > 0) start_.resize(static_cast<std::size_t>(denoiser_.max_batch() * states));
    if (options.run_self_test) check_self_test(*this);
  }

  Model(const Model&) = delete;
  Model& operator=(const Model&) = delete;

  const ModelConfig& config() const { return config_; }
  const DdpmSchedule<double>& schedule() const { return schedule_; }
  const Scheduler<T>& scheduler() const { return scheduler_; }
  const Camera& camera() const { return camera_; }
  const RetrievalIndex<T>& index() const { return index_; }
  RetrievalRule retrieval_rule() const { return rule_; }
  // Whether the rule starts from the mean of its neighbours (feature-map-mean, pixels-mean) rather than from each
  // of its k nearest entries (STE).
  bool averages() const { return rule_ != RetrievalRule::kSte; }
  // Entries a mean rule's start averages (1 under the STE rule).
  Index neighbours() const { return neighbours_; }
  const FeatureMapIndex<T>& feature_maps() const { return feature_maps_; }  // empty (count 0) unless feature-map-mean
  const PixelIndex<T>& pixels() const { return pixels_; }  // empty (count 0) unless pixels-mean
  const MotionTiming& timing() const { return timing_; }
  const Preprocessor<T>& preprocessor() const { return preprocessor_; }
  int refine_step() const { return refine_step_; }
  Index max_batch() const { return denoiser_.max_batch(); }

 private:
  // The most motions refined together, checked against the index size before any buffer is sized by it.
  Index checked_batch(Index max_batch) const {
    const Index count = metadata_field(meta_, file_.path(), "retrieval", "count", Index{0});
    if (max_batch < 1 || max_batch > count)
      throw Error(file_.path() + ": max_batch (top_k) " + std::to_string(max_batch) + " outside 1..J = " +
                  std::to_string(count) + ", the index size");
    return max_batch;
  }

 public:
  const nlohmann::json& metadata(const std::string& key) const { return meta_.at(key); }
  const nlohmann::json& raw_metadata() const { return meta_; }  // every section, parsed
  const SafetensorsFile& file() const { return file_; }
  const std::string& path() const { return file_.path(); }
  Denoiser<T>& denoiser() { return denoiser_; }

  // The caller's storage of one encoded image (allocates: make it once, outside the control loop). Every
  // stage below that takes an EncodedImage expects one of these, written by encode().
  EncodedImage<T> make_encoded_image() const {
    return EncodedImage<T>(config_.image_size, config_.feature_dim, pixels_.code_values());
  }
  // Whether `image` has the shape of this model's encoded images (make_encoded_image).
  bool fits(const EncodedImage<T>& image) const noexcept {
    return image.fits(config_.image_size, config_.feature_dim, pixels_.code_values());
  }

  // Step 1: validate and preprocess the stored RGB-D image, run the encoder into `out` (and, under the
  // pixels-mean rule, code its pixels). An RGB-only model reads no depth (it may be null). An `out` not made by
  // this model is kInvalidArgument.
  Status encode(const std::uint8_t* rgb, const float* depth, Index height, Index width, EncodedImage<T>& out,
                DepthRange range = {}) noexcept {
    if (!fits(out)) return Status::kInvalidArgument;
    const Status status = preprocessor_.validate(rgb, depth, height, width, range);
    if (status != Status::kOk) return status;
    preprocessor_(rgb, depth, image_.data());
    encoder_.clip_depth(image_.data());
    if (rule_ == RetrievalRule::kPixelsMean) pixels_.encode(image_.data(), out.pixel_code());
    encoder_.centre(image_.data());
    encoder_(image_.data(), out.data());
    return Status::kOk;
  }

  // Step 2: the k nearest index entries to the encoded image, best first (on the current thread pool).
  void retrieve(const EncodedImage<T>& image, Index k, Index* indices, T* distances) noexcept {
    index_.search(denoiser_.ste(), image.data(), k, indices, distances, retrieval_);
  }

  // Step 2 of a mean rule: the k entries whose pooled feature maps (feature-map-mean) or standardised pixel
  // codes (pixels-mean) lie nearest the encoded image's (mean squared difference), best first; every entry's
  // distance (J values) into `every_distance` when it is not null. Precondition: averages(), 1 <= k <= J.
  void retrieve_neighbours(const EncodedImage<T>& image, Index k, Index* indices, T* distances,
                           T* every_distance = nullptr) noexcept {
    T* all = every_distance ? every_distance : neighbour_distances_.data();
    if (rule_ == RetrievalRule::kPixelsMean) return pixels_.search(image.pixel_code(), k, indices, distances, all);
    feature_maps_.pool_map(image.data(), pooled_query_.data());
    feature_maps_.search(pooled_query_.data(), k, indices, distances, all);
  }

  // The mean of k index motions (T x 10, normalised): the normalisation is affine per dimension, so it is the
  // normalised mean of the raw motions as well.
  void mean_motion(const Index* entries, Index k, T* out) const noexcept {
    const Index count = config_.motion_length * config_.state_dim;
    std::copy_n(index_.motion(entries[0]), count, out);
    for (Index c = 1; c < k; ++c) {
      const T* motion = index_.motion(entries[c]);
      for (Index i = 0; i < count; ++i) out[i] += motion[i];
    }
    for (Index i = 0; i < count; ++i) out[i] /= T(k);
  }

  // STE features of the encoded image along one normalised motion (T x 10 -> T x C).
  void sample(const EncodedImage<T>& image, const T* motion, T* features) const noexcept {
    denoiser_.ste()(image.data(), motion, config_.motion_length, config_.state_dim, features);
  }

  // Step 3: refine `batch` normalised motions x (batch x T x 10) to step 0, conditioned on `image`. From a retrieved start, x is
  // noised to step n with noise(0, ...); from random, x = noise(0, ...) at n = N. noise(j, out) fills
  // batch x T x 10 standard normal draws, j = 1.. for the steps (refinement.hpp), each shaped by the noise
  // spectrum when the model has one. Preconditions: 0 <= n <= N, batch <=
  // max_batch, for DDIM 1 <= ddim_steps <= n.
  // n = 0 from a retrieved start leaves x as it is: the retrieved motion, not even projected onto the basis.
  // With correction_terms K' > 0, a retrieved start keeps all but its first K' DCT terms: x = start + P (x - start).
  template <typename Noise>
  void refine(const EncodedImage<T>& image, T* x, Index batch, int n, Start start, Sampler sampler, int ddim_steps,
              Noise&& noise) noexcept {
    const Index count = batch * config_.motion_length * config_.state_dim;
    if (start == Start::kRetrieved && n == 0) return;
    const bool keep_correction = start == Start::kRetrieved && config_.correction_terms > 0;
    if (keep_correction) std::copy(x, x + count, start_.data());
    if (start == Start::kRandom) {
      n = schedule_.steps();
      noise(0, x);
      denoiser_.shape_noise(x, batch);
    } else {
      noise(0, work_.noise.data());
      denoiser_.shape_noise(work_.noise.data(), batch);
      scheduler_.add_noise(x, work_.noise.data(), n, count, x);
    }
    denoiser_.project(x, batch);
    r2diff::refine(denoiser_, scheduler_, image.data(), x, batch, n, sampler, ddim_steps, noise, work_);
    if (keep_correction) {
      for (Index i = 0; i < count; ++i) x[i] -= start_[static_cast<std::size_t>(i)];
      correction_.project(x, batch);
      for (Index i = 0; i < count; ++i) x[i] += start_[static_cast<std::size_t>(i)];
    }
  }

  // Normalised state -> pixels, metres, r6d (columns, whatever the network reads), grasp (the dataset's units).
  void denormalise(const T* x, Index states, double* out) const noexcept {
    const Index D = config_.state_dim;
    for (Index t = 0; t < states; ++t) {
      for (Index i = 0; i < D; ++i)
        out[t * D + i] = (static_cast<double>(x[t * D + i]) + 1.0) / 2.0 * (norm_max_[i] - norm_min_[i]) + norm_min_[i];
      if (config_.rotation_6d == Rotation6d::kRows) rotation_6d_transposed(out + t * D + kStateRotation, out + t * D + kStateRotation);
    }
  }

 private:
  static nlohmann::json parse_metadata(const SafetensorsFile& file) {
    nlohmann::json meta = nlohmann::json::object();
    for (const auto& [key, value] : file.metadata()) {
      nlohmann::json parsed = nlohmann::json::parse(value, nullptr, false);
      if (parsed.is_discarded()) throw Error(file.path() + ": metadata field '" + key + "' is not valid JSON");
      meta[key] = std::move(parsed);
    }
    for (const char* key : {"format_version", "config", "schedule", "normaliser", "camera", "preprocess", "retrieval",
                            "selftest"})
      if (!meta.contains(key)) throw Error(file.path() + ": missing metadata field '" + key + "'");
    const auto& version = meta["format_version"];
    const std::string text = version.is_string() ? version.get<std::string>() : version.dump();
    if (text != std::to_string(kModelFormatVersion))
      throw Error(file.path() + ": format_version " + text + " is not supported (this engine reads version " +
                  std::to_string(kModelFormatVersion) + ")");
    check_section_fields(meta, file.path());
    return meta;
  }

  // The fields of each section the engine reads (docs/model-format.md), required and optional: a field it does not
  // know, or a missing one it needs, would otherwise fall back to a default and change the prediction silently
  // (a `motion` section without `point` reads as the hand). `schedule` keeps free provenance fields.
  static void check_section_fields(const nlohmann::json& meta, const std::string& path) {
    struct Section {
      const char* name;
      std::vector<const char*> required, optional;
    };
    static const std::vector<Section> sections = {
        {"normaliser", {"min", "max"}, {}},
        {"camera", {"intrinsics", "extrinsics"}, {"name", "stored_image_size"}},
        {"preprocess", {"stored_image_size"}, {"network_image_size", "box_factor", "rgb_scale", "depth"}},
        {"retrieval", {"count", "motions", "features"},
         {"distance", "rule", "neighbours", "pool", "pooled_maps", "pixel_codes", "pixel_mean", "pixel_std"}},
        {"selftest", {"refine_step", "retrieved_index", "tolerance"}, {"mode", "top_k", "neighbours"}},
        {"motion", {"point"}, {"durations"}},
    };
    for (const Section& s : sections) {
      if (!meta.contains(s.name)) continue;  // the required sections are checked above; motion is optional
      const auto& object = meta.at(s.name);
      const std::string where = path + ": metadata field '" + s.name + "'";
      if (!object.is_object()) throw Error(where + " is not a JSON object");
      std::string known;
      for (const auto* list : {&s.required, &s.optional})
        for (const char* field : *list) known += (known.empty() ? "" : ", ") + std::string(field);
      for (const auto& item : object.items()) {
        const auto named = [&](const char* field) { return item.key() == field; };
        if (std::none_of(s.required.begin(), s.required.end(), named) &&
            std::none_of(s.optional.begin(), s.optional.end(), named))
          throw Error(where + " has an unknown field '" + item.key() + "' (known: " + known + ")");
      }
      for (const char* field : s.required)
        if (!object.contains(field)) throw Error(where + " lacks its field '" + field + "'");
    }
  }

  // The config's own errors name the field; the file's path says which model holds it.
  static ModelConfig read_config(const SafetensorsFile& file) {
    const std::string& text = file.metadata_value("config");  // its own error names the file already
    try {
      return ModelConfig::from_json(text);
    } catch (const Error& error) {
      throw Error(file.path() + ": " + error.what());
    }
  }

  static std::vector<double> read_betas(const SafetensorsFile& file, const nlohmann::json& meta) {
    const int steps = metadata_field(meta, file.path(), "schedule", "steps", 0);
    if (steps < 1) throw Error(file.path() + ": schedule.steps must be at least 1");
    const auto betas = file.read<double>("schedule.betas", {steps + 1});
    return std::vector<double>(betas.begin(), betas.end());
  }

  // retrieval.rule and, for a mean rule, its neighbours, pool and index tensors.
  void read_retrieval_rule() {
    const std::string& where = file_.path();
    const std::string rule = metadata_string(meta_, where, "retrieval", "rule", "ste");
    if (rule == "ste") return;
    if (rule != "feature-map-mean" && rule != "pixels-mean")
      throw Error(where + ": retrieval.rule '" + rule +
                  "' is not known (this engine reads 'ste', 'feature-map-mean' and 'pixels-mean')");
    rule_ = rule == "pixels-mean" ? RetrievalRule::kPixelsMean : RetrievalRule::kFeatureMapMean;
    neighbours_ = metadata_field(meta_, where, "retrieval", "neighbours", Index{0});
    if (neighbours_ < 1 || neighbours_ > index_.count)
      throw Error(where + ": retrieval.neighbours " + std::to_string(neighbours_) + " outside 1..J = " +
                  std::to_string(index_.count));
    const Index pool = metadata_field(meta_, where, "retrieval", "pool", Index{0});
    auto tensor = [&](const char* key) { return metadata_string(meta_, where, "retrieval", key, (std::string("retrieval.") + key).c_str()); };
    if (rule_ == RetrievalRule::kFeatureMapMean)
      feature_maps_ = FeatureMapIndex<T>::load(file_, tensor("pooled_maps"), index_.count, config_.image_size,
                                               config_.feature_dim, pool);
    else
      pixels_ = PixelIndex<T>::load(file_, tensor("pixel_codes"), tensor("pixel_mean"), tensor("pixel_std"), index_.count,
                                    config_.image_size, config_.in_channels, pool);
  }

  // A weight the engine does not consume means the file and the engine disagree about the architecture.
  void check_every_weight_used() const {
    for (const auto& [name, entry] : file_.tensors())
      if (name.rfind("denoiser.", 0) == 0 && !file_.was_read(name))
        throw Error(file_.path() + ": tensor '" + name + "' is not part of the architecture in the config");
  }

  SafetensorsFile file_;
  nlohmann::json meta_;
  ModelConfig config_;
  DdpmSchedule<double> schedule_;
  Scheduler<T> scheduler_;
  ImageEncoder<T> encoder_;
  Denoiser<T> denoiser_;
  MotionBasis<T> correction_;  // the first correction_terms DCT terms (none: the identity)
  RetrievalIndex<T> index_;
  RetrievalRule rule_ = RetrievalRule::kSte;
  Index neighbours_ = 1;
  FeatureMapIndex<T> feature_maps_;
  PixelIndex<T> pixels_;
  MotionTiming timing_;
  Preprocessor<T> preprocessor_;
  Camera camera_;
  Buffer<double> norm_min_, norm_max_;
  int refine_step_ = 0;
  Buffer<T> image_;  // the preprocessed network input of encode()
  RetrievalWorkspace<T> retrieval_;
  Buffer<T> pooled_query_;  // the feature-map-mean rule's scratch: P x P x C
  Buffer<T> neighbour_distances_;  // a mean rule's scratch: J
  RefinementWorkspace<T> work_;
  Buffer<T> start_;  // max_batch x T x 10: the retrieved starts, when the correction is kept to K' terms
};

#ifdef R2DIFF_EXTERN_TEMPLATES  // compiled once, in the translation unit that includes r2diff/instantiate.hpp
extern template class Model<float>;
#endif

}  // namespace r2diff

#include "r2diff/self_test.hpp"  // the load-time check, on the model's public stages
