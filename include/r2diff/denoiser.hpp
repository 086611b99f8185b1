// The network of docs/architecture.md, output(F, x_n, n) = r_n x_n + heads: motion tokens (per-state MLP, plus
// a convolution over neighbouring states when the config has one), one step token and
// STE image tokens with sinusoidal positions, a post-norm transformer encoder, and per-group heads. The
// output is the noise, the clean motion or v, as the config's prediction type says (scheduler.hpp).
// Buffers are sized at load for up to `max_batch` motions refined together; calls do not allocate.
#pragma once

#include <algorithm>
#include <array>
#include <optional>
#include <string>
#include <vector>

#include "r2diff/model_config.hpp"
#include "r2diff/motion_basis.hpp"
#include "r2diff/ops/conv1d.hpp"
#include "r2diff/ops/sinusoidal.hpp"
#include "r2diff/ops/transformer_encoder_layer.hpp"
#include "r2diff/ste.hpp"

namespace r2diff {

template <typename T>
class Denoiser {
 public:
  // Output heads in state order: name, first state dimension, width.
  struct HeadGroup {
    const char* name;
    Index begin;
    Index width;
  };
  static constexpr std::array<HeadGroup, 4> kHeadGroups = {
      HeadGroup{"uv", 0, 2}, HeadGroup{"z", 2, 1}, HeadGroup{"rotation", 3, 6}, HeadGroup{"grasp_state", 9, 1}};

  // residual_scales: the multiple r_n of x_n added to the heads at step n = 0..N (Scheduler::residual_scales).
  Denoiser(const SafetensorsFile& file, const std::string& prefix, const ModelConfig& config,
           const Buffer<T>& residual_scales, Index max_batch)
      : config_(config),
        max_step_(static_cast<int>(residual_scales.size()) - 1),
        max_batch_(max_batch),
        residual_scales_(residual_scales),
        basis_(config.motion_basis_kind, config.motion_length, config.motion_basis, config.state_dim, config.noise_spectrum) {
    using ops::join;
    const Index d = config.feature_dim, T_ = config.motion_length;
    const std::string p = join(prefix, "predictor");
    ste_ = SteEncoding<T>::load(file, prefix, config.image_size, d);
    motion_embed_ = {ops::Linear<T>::load(file, join(p, "motion_embed.0"), config.state_dim, d),
                     ops::Linear<T>::load(file, join(p, "motion_embed.2"), d, 2 * d),
                     ops::Linear<T>::load(file, join(p, "motion_embed.4"), 2 * d, d)};
    if (config.motion_conv_kernel > 0)
      motion_conv_ = ops::Conv1d<T>::load(file, join(p, "motion_conv"), config.state_dim, d, config.motion_conv_kernel);
    const std::array<ops::Linear<T>, 3> step_embed = {ops::Linear<T>::load(file, join(p, "step_embed.0"), d, d),
                                                      ops::Linear<T>::load(file, join(p, "step_embed.2"), d, 2 * d),
                                                      ops::Linear<T>::load(file, join(p, "step_embed.4"), 2 * d, d)};
    ops::TransformerLayerShape shape;
    shape.dim = d;
    shape.heads = config.num_heads;
    shape.feedforward = config.ff_dim;
    shape.norm_first = false;
    shape.eps = config.transformer_norm_eps;
    shape.activation = ops::Activation::kGelu;
    for (Index k = 0; k < config.num_layers; ++k)
      layers_.push_back(ops::TransformerEncoderLayer<T>::load(file, join(p, "layers." + std::to_string(k)), shape));
    const Index hidden = config.head_hidden();
    for (std::size_t g = 0; g < kHeadGroups.size(); ++g) {
      const std::string head = join(p, std::string("heads.") + kHeadGroups[g].name);
      const Index widths[4] = {d, hidden, hidden, kHeadGroups[g].width};
      for (int i = 0; i < 3; ++i) {
        const std::string layer = join(head, std::to_string(2 * i));
        heads_[g][i].linear = ops::Linear<T>::load(file, join(layer, "linear"), widths[i], widths[i + 1]);
        heads_[g][i].slope = ops::load_parameter<T>(file, join(layer, "act.weight"), {1})[0];
      }
    }

    // Position encodings of positions 0..T, and the step token (step MLP + position T) of every step:
    // both depend on nothing but the step, so they are computed once here instead of on every call.
    positions_.resize(static_cast<std::size_t>((T_ + 1) * d));
    for (Index t = 0; t <= T_; ++t) ops::position_encoding(double(t), d, config.pos_max_period, &positions_[t * d]);
    // All N + 1 steps go through the step MLP as the rows of three matrix products (a third of model load
    // went to 3 (N + 1) single-row products and per-step frequencies).
    const Index steps = max_step_ + 1;
    step_tokens_.resize(static_cast<std::size_t>(steps * d));
    Buffer<T> e(static_cast<std::size_t>(steps * d)), h1(e.size()), h2(static_cast<std::size_t>(steps * 2 * d));
    ops::step_embeddings(steps, d, config.step_max_period, e.data());
    step_embed[0](e.data(), steps, h1.data());
    ops::gelu(h1.data(), steps * d);
    step_embed[1](h1.data(), steps, h2.data());
    ops::gelu(h2.data(), steps * 2 * d);
    step_embed[2](h2.data(), steps, step_tokens_.data());
    for (Index n = 0; n < steps; ++n)
      for (Index i = 0; i < d; ++i) step_tokens_[static_cast<std::size_t>(n * d + i)] += positions_[static_cast<std::size_t>(T_ * d + i)];

    const Index rows = max_batch * T_, tokens = max_batch * config.tokens();
    tokens_.resize(static_cast<std::size_t>(tokens * d));
    hidden_a_.resize(static_cast<std::size_t>(rows * 2 * d));
    hidden_b_.resize(static_cast<std::size_t>(rows * 2 * d));
    motion_rows_.resize(static_cast<std::size_t>(rows * d));
    if (motion_conv_) conv_columns_.resize(static_cast<std::size_t>(motion_conv_->workspace_size(max_batch, T_)));
    Index scratch = 0;
    for (const auto& layer : layers_) scratch = std::max(scratch, layer.workspace_size(max_batch, config.tokens()));
    layer_scratch_.resize(static_cast<std::size_t>(scratch));
  }

  Index max_batch() const { return max_batch_; }
  int max_step() const { return max_step_; }
  const ModelConfig& config() const { return config_; }
  // The STE sampler the image tokens use; retrieval samples the index motions with the same one.
  const SteEncoding<T>& ste() const { return ste_; }
  // Motions (batch x T x 10) onto the config's motion basis, in place; the identity without one.
  void project(T* x, Index batch) noexcept { basis_.project(x, batch); }
  // Standard normal draws (batch x T x 10) as the diffusion's noise, in place: shaped by the config's noise
  // spectrum, as drawn without one.
  void shape_noise(T* z, Index batch) noexcept { basis_.shape_noise(z, batch); }

  // feature_map: S x S x C of the image; x: batch x T x 10 (normalised noisy motions, all of that image);
  // step in [0, max_step]; output: batch x T x 10, projected onto the motion basis. Preconditions are the
  // caller's (the predictor checks).
  void operator()(const T* feature_map, const T* x, Index batch, int step, T* output) {
    const Index d = config_.feature_dim, T_ = config_.motion_length, L = config_.tokens(), D = config_.state_dim;
    const Index rows = batch * T_;
    // Motion MLP over all states of all motions at once.
    const ops::Epilogue gelu{ops::Activation::kGelu, false, std::nullopt};
    motion_embed_[0](x, rows, hidden_a_.data(), gelu);
    motion_embed_[1](hidden_a_.data(), rows, hidden_b_.data(), gelu);
    motion_embed_[2](hidden_b_.data(), rows, motion_rows_.data());
    // Local temporal mixing: each state's token also gets the convolution of its neighbouring states.
    if (motion_conv_) (*motion_conv_)(x, batch, T_, motion_rows_.data(), conv_columns_.data(), {std::nullopt, true, std::nullopt});
    const T* step_token = &step_tokens_[static_cast<std::size_t>(step * d)];
    for (Index b = 0; b < batch; ++b) {
      T* seq = &tokens_[static_cast<std::size_t>(b * L * d)];
      for (Index t = 0; t < T_; ++t)
        for (Index i = 0; i < d; ++i)
          seq[t * d + i] = motion_rows_[static_cast<std::size_t>((b * T_ + t) * d + i)] + positions_[t * d + i];
      std::copy(step_token, step_token + d, seq + T_ * d);
      T* image_tokens = seq + (T_ + 1) * d;
      ste_(feature_map, x + b * T_ * D, T_, D, image_tokens);
      for (Index t = 0; t < T_; ++t)
        for (Index i = 0; i < d; ++i) image_tokens[t * d + i] += positions_[t * d + i];
    }
    for (const auto& layer : layers_) layer(tokens_.data(), batch, L, layer_scratch_.data());
    // Gather the motion tokens, then the residual heads.
    for (Index b = 0; b < batch; ++b)
      std::copy(&tokens_[static_cast<std::size_t>(b * L * d)], &tokens_[static_cast<std::size_t>((b * L + T_) * d)],
                &motion_rows_[static_cast<std::size_t>(b * T_ * d)]);
    if (config_.prediction_type == PredictionType::kEpsilon) {
      std::copy(x, x + rows * D, output);
    } else {
      const T r = residual_scales_[static_cast<std::size_t>(step)];
      for (Index i = 0; i < rows * D; ++i) output[i] = r * x[i];
    }
    for (std::size_t g = 0; g < kHeadGroups.size(); ++g) {
      const auto& head = heads_[g];
      // Each hidden layer is linear -> PReLU -> GELU, the last linear -> PReLU added into its columns of
      // the output: all of it in the products' epilogues.
      head[0].linear(motion_rows_.data(), rows, hidden_a_.data(), {ops::Activation::kGelu, false, head[0].slope});
      head[1].linear(hidden_a_.data(), rows, hidden_b_.data(), {ops::Activation::kGelu, false, head[1].slope});
      head[2].linear(hidden_b_.data(), rows, output + kHeadGroups[g].begin, {std::nullopt, true, head[2].slope}, D);
    }
    basis_.project(output, batch);
  }

 private:
  struct HeadLinear {
    ops::Linear<T> linear;
    T slope = T(0.25);
  };

  ModelConfig config_;
  int max_step_ = 0;
  Index max_batch_ = 1;
  SteEncoding<T> ste_;
  std::array<ops::Linear<T>, 3> motion_embed_;
  std::optional<ops::Conv1d<T>> motion_conv_;  // config.motion_conv_kernel > 0
  std::vector<ops::TransformerEncoderLayer<T>> layers_;
  std::array<std::array<HeadLinear, 3>, 4> heads_;
  Buffer<T> residual_scales_;
  MotionBasis<T> basis_;
  Buffer<T> positions_, step_tokens_;
  Buffer<T> tokens_, hidden_a_, hidden_b_, motion_rows_, conv_columns_, layer_scratch_;
};

}  // namespace r2diff
