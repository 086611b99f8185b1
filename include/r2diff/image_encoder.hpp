// The U-Net-like image encoder (docs/architecture.md): a ConvNeXt encoder over the 4-channel network
// image, a decoder with skip connections back to 1/4 resolution, and a last learned upsampling to the
// full-resolution feature map F (S x S x C, channels-last). Runs once per image; all buffers are sized
// here, at load, for the configured image size.
#pragma once

#include <algorithm>
#include <string>
#include <vector>

#include "r2diff/convnext_block.hpp"
#include "r2diff/model_config.hpp"
#include "r2diff/ops/conv_transpose2d.hpp"
#include "r2diff/ops/group_norm.hpp"

namespace r2diff {

template <typename T>
class ImageEncoder {
 public:
  ImageEncoder(const SafetensorsFile& file, const std::string& prefix, const ModelConfig& config) : config_(config) {
    using ops::join;
    const Index levels = config.levels(), S = config.image_size;
    const auto& dims = config.dims;
    const std::string enc = join(prefix, "enc"), dec = join(prefix, "dec");
    stem_ = ops::Conv2d<T>::load(file, join(enc, "stem.0"), {config.in_channels, dims[0], 3, 1, 1, 1});
    for (Index i = 0; i < levels; ++i) {
      const std::string down = join(enc, "downsample_layers." + std::to_string(i));
      Level level;
      if (i == 0) {
        level.down_conv = ops::Conv2d<T>::load(file, join(down, "0"), {dims[0], dims[0], 4, 4, 0, 1});
        level.down_norm = ops::GroupNorm1<T>::load(file, join(down, "1"), dims[0], config.group_norm_eps);
      } else {
        level.down_norm = ops::GroupNorm1<T>::load(file, join(down, "0"), dims[i - 1], config.group_norm_eps);
        level.down_conv = ops::Conv2d<T>::load(file, join(down, "1"), {dims[i - 1], dims[i], 2, 2, 0, 1});
      }
      for (Index j = 0; j < config.enc_depths[i]; ++j)
        level.blocks.push_back(ConvNeXtBlock<T>::load(
            file, join(enc, "stages." + std::to_string(i) + "." + std::to_string(j)), dims[i], config.block_norm_eps));
      encoder_.push_back(std::move(level));
    }
    for (Index l = 0; l + 1 < levels; ++l) {
      const std::string up = join(dec, "upsample_layers." + std::to_string(l));
      const std::string stage = join(dec, "stages." + std::to_string(l));
      Up level;
      level.norm = ops::GroupNorm1<T>::load(file, join(up, "0"), dims[l + 1], config.group_norm_eps);
      level.upsample = ops::ConvTranspose2d<T>::load(file, join(up, "1"), {dims[l + 1], dims[l + 1] / 2, 2, 2, 0, 0});
      level.fuse = ops::Conv2d<T>::load(file, join(stage, "0"), {dims[l + 1] / 2 + dims[l], dims[l], 1, 1, 0, 1});
      for (Index j = 1; j <= config.dec_depths[l]; ++j)
        level.blocks.push_back(ConvNeXtBlock<T>::load(file, join(stage, std::to_string(j)), dims[l],
                                                      config.block_norm_eps));
      decoder_.push_back(std::move(level));
    }
    last_upsample_ = ops::ConvTranspose2d<T>::load(file, join(dec, "last_upsample.0"),
                                                   {dims[0], config.feature_dim, 4, 4, 0, 0});
    if (config.center_image) {
      // Stored (C, S, S) as the PyTorch buffer; held channels-last like the image.
      const Index C = config.in_channels;
      const auto mean = ops::load_parameter<T>(file, join(prefix, "image_mean"), {C, S, S});
      image_mean_.resize(static_cast<std::size_t>(S * S * C));
      for (Index c = 0; c < C; ++c)
        for (Index p = 0; p < S * S; ++p) image_mean_[static_cast<std::size_t>(p * C + c)] = mean[static_cast<std::size_t>(c * S * S + p)];
    }

    // Buffer sizes: the largest map any step writes, and the largest scratch any op asks for.
    Index largest_map = S * S * dims[0], scratch = stem_.workspace_size(S, S);
    for (Index i = 0; i < levels; ++i) {
      const Index side = config.level_size(i), in_side = i == 0 ? S : config.level_size(i - 1);
      skips_.emplace_back(static_cast<std::size_t>(side * side * dims[i]));
      largest_map = std::max(largest_map, side * side * (dims[i] + (i + 1 < levels ? dims[i + 1] : 0)));
      scratch = std::max({scratch, encoder_[i].down_conv.workspace_size(in_side, in_side),
                          ConvNeXtBlock<T>::workspace_size(side, side, dims[i])});
      if (i + 1 < levels) {
        const Index coarse = config.level_size(i + 1);
        scratch = std::max({scratch, decoder_[i].upsample.workspace_size(coarse, coarse),
                            decoder_[i].fuse.workspace_size(side, side)});
      }
    }
    scratch = std::max(scratch, last_upsample_.workspace_size(config.level_size(0), config.level_size(0)));
    map_a_.resize(static_cast<std::size_t>(largest_map));
    map_b_.resize(static_cast<std::size_t>(largest_map));
    scratch_.resize(static_cast<std::size_t>(scratch));
  }

  // The network's input is made from a preprocessed image (S x S x in_channels) in place, in two steps, clip_depth
  // then centre, so what reads the image between them (the pixels-mean rule's code) sees the depth the network sees.
  // Step 1: depth clipped at the config's depth_clip when it sets one.
  void clip_depth(T* image) const noexcept {
    const Index C = config_.in_channels, pixels = config_.image_size * config_.image_size;
    if (config_.depth_clip > 0 && C == kRgbdChannels)
      for (Index p = 0; p < pixels; ++p)
        image[p * C + kRgbChannels] = std::min(image[p * C + kRgbChannels], T(config_.depth_clip));
  }
  // Step 2: minus the training images' mean when the config centres images.
  void centre(T* image) const noexcept {
    for (std::size_t i = 0; i < image_mean_.size(); ++i) image[i] -= image_mean_[i];
  }

  // image: S x S x in_channels, centred (RGB in [0, 1], depth in metres), feature_map: S x S x C. No allocation.
  void operator()(const T* image, T* feature_map) {
    const Index levels = config_.levels(), S = config_.image_size;
    const auto& dims = config_.dims;
    T* a = map_a_.data();
    T* b = map_b_.data();
    T* scratch = scratch_.data();
    stem_(image, S, S, a, scratch, {ops::Activation::kGelu, false, std::nullopt});
    for (Index i = 0; i < levels; ++i) {
      const Index in_side = i == 0 ? S : config_.level_size(i - 1), side = config_.level_size(i);
      T* x = skips_[static_cast<std::size_t>(i)].data();
      const Level& level = encoder_[static_cast<std::size_t>(i)];
      if (i == 0) {
        level.down_conv(a, in_side, in_side, x, scratch);
        level.down_norm(x, side * side, x);
      } else {
        const T* previous = skips_[static_cast<std::size_t>(i - 1)].data();
        level.down_norm(previous, in_side * in_side, a);
        level.down_conv(a, in_side, in_side, x, scratch);
      }
      for (const auto& block : level.blocks) block(x, side, side, scratch);
    }
    // Decoder: x starts as the deepest level and climbs back to 1/4 resolution.
    const T* x = skips_.back().data();
    for (Index l = levels - 2; l >= 0; --l) {
      const Up& level = decoder_[static_cast<std::size_t>(l)];
      const Index coarse = config_.level_size(l + 1), side = config_.level_size(l);
      const Index up_channels = dims[l + 1] / 2, skip_channels = dims[l];
      level.norm(x, coarse * coarse, a);
      level.upsample(a, coarse, coarse, b, scratch);
      // concat([upsampled, skip]) per pixel, into a.
      const T* skip = skips_[static_cast<std::size_t>(l)].data();
      const Index fused = up_channels + skip_channels;
      for (Index p = 0; p < side * side; ++p) {
        std::copy(b + p * up_channels, b + (p + 1) * up_channels, a + p * fused);
        std::copy(skip + p * skip_channels, skip + (p + 1) * skip_channels, a + p * fused + up_channels);
      }
      level.fuse(a, side, side, b, scratch);
      for (const auto& block : level.blocks) block(b, side, side, scratch);
      x = b;  // the next level reads b before it writes b again
    }
    last_upsample_(x, config_.level_size(0), config_.level_size(0), feature_map, scratch);
  }

  const ModelConfig& config() const { return config_; }

 private:
  struct Level {
    ops::Conv2d<T> down_conv;
    ops::GroupNorm1<T> down_norm;
    std::vector<ConvNeXtBlock<T>> blocks;
  };
  struct Up {
    ops::GroupNorm1<T> norm;
    ops::ConvTranspose2d<T> upsample;
    ops::Conv2d<T> fuse;
    std::vector<ConvNeXtBlock<T>> blocks;
  };

  ModelConfig config_;
  ops::Conv2d<T> stem_;
  std::vector<Level> encoder_;
  std::vector<Up> decoder_;
  ops::ConvTranspose2d<T> last_upsample_;
  std::vector<Buffer<T>> skips_;
  Buffer<T> map_a_, map_b_, scratch_, image_mean_;
};

}  // namespace r2diff
