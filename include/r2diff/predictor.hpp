// What a controller calls: an RGB-D image in, k refined motions out, in the network's normalised units,
// in the dataset's units (pixels, metres, r6d, grasp) and as world-frame poses. Everything is sized at
// construction; predict() allocates nothing, throws nothing and reports bad input as a Status.
#pragma once

#include <chrono>
#include <cstdint>
#include <memory>
#include <string>
#include <vector>

#include "r2diff/model.hpp"
#include "r2diff/motion_state.hpp"
#include "r2diff/random.hpp"
#include "r2diff/rotation.hpp"
#include "r2diff/thread_pool.hpp"

namespace r2diff {


struct PredictorOptions {
  int threads = 1;             // threads working on one prediction, the caller's included
  std::uint64_t seed = 0;      // each predict() reseeds, so one seed gives one motion per image
  int start_step = -1;         // n; -1 takes the model file's refine_step (N / 2)
  Sampler sampler = Sampler::kDdpm;
  int ddim_steps = 10;         // S, for Sampler::kDdim
  Index top_k = 1;             // retrieved candidates refined together as one batch (1 under a mean rule)
  Start start = Start::kRetrieved;
  DepthRange depth_range;      // accepted depth values, metres
  bool run_self_test = true;   // run the model file's self-test at load
  IndexPrecision index_precision = IndexPrecision::kScalar;  // kFloat16 halves the index's memory
  bool index_in_place = true;  // read a float32 index from the file's mapping instead of copying it
};

struct Timing {
  double encode_ms = 0, retrieve_ms = 0, refine_ms = 0, total_ms = 0;
};

template <typename T>
struct Prediction {
  Status status = Status::kOk;
  Index candidates = 0;  // k
  Index states = 0;      // T
  // k index entries, best first (-1 in random mode); under a mean rule the nearest neighbour.
  std::vector<Index> retrieved;
  std::vector<T> distances;        // their distances: STE, or a mean rule's mean squared difference of codes
  std::vector<Index> neighbours;   // a mean rule: the entries whose mean motion is the start, best first
  std::vector<T> neighbour_distances;
  std::vector<T> start;            // k x T x 10, the normalised motions refinement started from
  std::vector<T> normalised;       // k x T x 10, refined, normalised
  std::vector<double> motion;      // k x T x 10 in pixels, metres, r6d, grasp
  std::vector<double> position;    // k x T x 3, world frame (metres)
  std::vector<double> quaternion;  // k x T x 4, world frame (w, x, y, z)
  std::vector<double> grasp;       // k x T, 1 = open
  // k: controller steps each motion spans, its retrieved entry's demonstration length (a mean rule: the
  // mean of its neighbours' lengths; random start: the index's median); what a controller paces the motion by when model().timing().point() is kMocap.
  std::vector<double> duration;
  Timing timing;
};

template <typename T>
class Predictor {
 public:
  Predictor(const std::string& model_path, PredictorOptions options)
      : options_(validated(options)),
        model_(model_path, load_options(options)),
        image_(model_.make_encoded_image()),
        pool_(options.threads) {
    const int steps = model_.schedule().steps();
    n_ = options_.start == Start::kRandom ? steps : (options_.start_step < 0 ? model_.refine_step() : options_.start_step);
    // n = 0 executes the retrieved motions unrefined (the paper's n = 0 column).
    if (n_ < 0 || n_ > steps)
      throw Error("predictor: start_step " + std::to_string(n_) + " outside 0..N = " + std::to_string(steps));
    if (options_.sampler == Sampler::kDdim && options_.ddim_steps > n_)
      throw Error("predictor: ddim_steps " + std::to_string(options_.ddim_steps) + " exceeds the start step " +
                  std::to_string(n_));
    if (options_.top_k > model_.index().count)
      throw Error("predictor: top_k " + std::to_string(options_.top_k) + " exceeds the index size " +
                  std::to_string(model_.index().count));
    const bool mean_start = options_.start == Start::kRetrieved && model_.averages();
    if (mean_start && options_.top_k != 1)
      throw Error("predictor: " + model_path + " starts from the mean of its " + std::to_string(model_.neighbours()) +
                  " neighbours (retrieval.rule " + rule_name(model_.retrieval_rule()) +
                  "): one start, so top_k must be 1, got " + std::to_string(options_.top_k));
    const Index k = options_.top_k, T_ = model_.config().motion_length, D = model_.config().state_dim;
    out_.candidates = k;
    out_.states = T_;
    out_.retrieved.assign(static_cast<std::size_t>(k), -1);
    out_.distances.assign(static_cast<std::size_t>(k), T(0));
    out_.start.assign(static_cast<std::size_t>(k * T_ * D), T(0));
    out_.normalised.assign(static_cast<std::size_t>(k * T_ * D), T(0));
    out_.motion.assign(static_cast<std::size_t>(k * T_ * D), 0.0);
    out_.position.assign(static_cast<std::size_t>(k * T_ * 3), 0.0);
    out_.quaternion.assign(static_cast<std::size_t>(k * T_ * 4), 0.0);
    out_.grasp.assign(static_cast<std::size_t>(k * T_), 0.0);
    out_.duration.assign(static_cast<std::size_t>(k), model_.timing().fallback());
    if (mean_start) {
      out_.neighbours.assign(static_cast<std::size_t>(model_.neighbours()), -1);
      out_.neighbour_distances.assign(out_.neighbours.size(), T(0));
    }
  }

  const Model<T>& model() const { return model_; }
  Model<T>& model() { return model_; }
  const PredictorOptions& options() const { return options_; }
  int start_step() const { return n_; }
  // The worker pool predict() runs on. A caller that runs the model's stages itself (encode, retrieve,
  // refine) installs it around them with ThreadPool::Scope to get the same threads.
  ThreadPool& pool() { return pool_; }

  // An RGB-only model's prediction (model().preprocessor().reads_depth() is false): the image alone. An RGB-D
  // model answers kInvalidArgument.
  const Prediction<T>& predict(const std::uint8_t* rgb, Index height, Index width) noexcept {
    return predict(rgb, nullptr, height, width);
  }

  // rgb: height x width x 3 (uint8), depth: height x width (metres), the stored image size of the model; an
  // RGB-only model reads no depth.
  const Prediction<T>& predict(const std::uint8_t* rgb, const float* depth, Index height, Index width) noexcept {
    using Clock = std::chrono::steady_clock;
    const auto t0 = Clock::now();
    ThreadPool::Scope scope(&pool_);
    out_.status = model_.encode(rgb, depth, height, width, image_, options_.depth_range);
    if (out_.status != Status::kOk) return out_;
    const auto t1 = Clock::now();
    const Index k = options_.top_k, count = out_.states * model_.config().state_dim;
    if (!out_.neighbours.empty()) {
      const Index m = model_.neighbours();
      model_.retrieve_neighbours(image_, m, out_.neighbours.data(), out_.neighbour_distances.data());
      model_.mean_motion(out_.neighbours.data(), m, out_.start.data());
      out_.retrieved[0] = out_.neighbours[0];
      out_.distances[0] = out_.neighbour_distances[0];
      out_.duration[0] = model_.timing().mean_duration(out_.neighbours.data(), m);
    } else if (options_.start == Start::kRetrieved) {
      model_.retrieve(image_, k, out_.retrieved.data(), out_.distances.data());
      for (Index c = 0; c < k; ++c)
        std::copy_n(model_.index().motion(out_.retrieved[static_cast<std::size_t>(c)]), count, &out_.start[c * count]);
      for (Index c = 0; c < k; ++c)
        out_.duration[static_cast<std::size_t>(c)] = model_.timing().duration(out_.retrieved[static_cast<std::size_t>(c)]);
    }
    const auto t2 = Clock::now();
    rng_.reseed(options_.seed);
    auto noise = [this, k, count](int, T* out) { rng_.fill(out, k * count); };
    std::copy(out_.start.begin(), out_.start.end(), out_.normalised.begin());
    model_.refine(image_, out_.normalised.data(), k, n_, options_.start, options_.sampler, options_.ddim_steps, noise);
    to_world();
    const auto t3 = Clock::now();
    auto ms = [](auto a, auto b) { return std::chrono::duration<double, std::milli>(b - a).count(); };
    out_.timing = {ms(t0, t1), ms(t1, t2), ms(t2, t3), ms(t0, t3)};
    return out_;
  }

 private:
  // What loading needs of the options, field by field.
  static LoadOptions load_options(const PredictorOptions& options) {
    LoadOptions load;
    load.max_batch = options.top_k;
    load.run_self_test = options.run_self_test;
    load.threads = options.threads;
    load.index_precision = options.index_precision;
    load.index_in_place = options.index_in_place;
    return load;
  }

  static PredictorOptions validated(PredictorOptions options) {
    if (options.threads < 1) throw Error("predictor: threads must be at least 1");
    if (options.top_k < 1) throw Error("predictor: top_k must be at least 1");
    if (options.sampler == Sampler::kDdim && options.ddim_steps < 1) throw Error("predictor: ddim_steps must be at least 1");
    if (!(options.depth_range.min <= options.depth_range.max)) throw Error("predictor: depth_range.min > depth_range.max");
    return options;
  }

  void to_world() {
    const Index D = model_.config().state_dim, states = out_.candidates * out_.states;
    model_.denormalise(out_.normalised.data(), states, out_.motion.data());
    const Camera& camera = model_.camera();
    for (Index s = 0; s < states; ++s) {
      const double* m = &out_.motion[static_cast<std::size_t>(s * D)];
      const Eigen::Vector3d p = camera.unproject(m[kStateU], m[kStateV], m[kStateZ]);
      const Eigen::Quaterniond q = quaternion_from_rotation(camera.rotation_to_world(rotation_from_6d(m + kStateRotation)));
      for (int i = 0; i < 3; ++i) out_.position[static_cast<std::size_t>(s * 3 + i)] = p[i];
      const double wxyz[4] = {q.w(), q.x(), q.y(), q.z()};
      for (int i = 0; i < 4; ++i) out_.quaternion[static_cast<std::size_t>(s * 4 + i)] = wxyz[i];
      out_.grasp[static_cast<std::size_t>(s)] = m[kStateGrasp];
    }
  }

  PredictorOptions options_;
  Model<T> model_;
  EncodedImage<T> image_;  // the image of the prediction in progress
  ThreadPool pool_;
  NormalGenerator rng_;
  int n_ = 0;
  Prediction<T> out_;
};

#ifdef R2DIFF_EXTERN_TEMPLATES  // compiled once, in the translation unit that includes r2diff/instantiate.hpp
extern template class Predictor<float>;
#endif

}  // namespace r2diff
