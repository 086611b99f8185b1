// Bringing a camera frame of any square size to a model's stored image size, with no OpenCV: colour by
// area average, depth by the nearest sample (no depth is invented across an object edge). The frame is
// read as taken by the model's camera with its intrinsics scaled by the same factor, pixel centres
// aligned. Tables and buffers are sized at the first frame of a given size; later frames of that size
// allocate nothing. Used by the OpenCV adapter (r2diff/opencv.hpp) and the Python bindings.
#pragma once

#include <algorithm>
#include <cmath>
#include <cstddef>
#include <cstdint>
#include <vector>

#include "r2diff/status.hpp"
#include "r2diff/tensor.hpp"

namespace r2diff {

enum class ColourOrder { kBgr, kRgb };          // cv::imread and most drivers give BGR
enum class DepthUnit { kMillimetres16, kMetres32 };  // uint16 millimetres or float32 metres

// One axis of a resampling from `in` to `out` pixels: output pixel o averages the input pixels its
// footprint [o, o + 1) * in / out covers, each weighted by the covered fraction.
struct AreaTaps {
  std::vector<Index> first;       // out + 1 offsets into index / weight
  std::vector<Index> index;
  std::vector<float> weight;
  std::vector<Index> nearest;     // out: the input pixel under each output pixel's centre

  void build(Index in, Index out) {
    first.assign(1, 0);
    index.clear();
    weight.clear();
    nearest.resize(static_cast<std::size_t>(out));
    const double scale = static_cast<double>(in) / static_cast<double>(out);
    for (Index o = 0; o < out; ++o) {
      const double begin = static_cast<double>(o) * scale, end = static_cast<double>(o + 1) * scale;
      for (Index i = static_cast<Index>(std::floor(begin)); i < in && static_cast<double>(i) < end; ++i) {
        const double covered = std::min(end, static_cast<double>(i + 1)) - std::max(begin, static_cast<double>(i));
        if (covered <= 0) continue;
        index.push_back(i);
        weight.push_back(static_cast<float>(covered / scale));
      }
      first.push_back(static_cast<Index>(index.size()));
      nearest[static_cast<std::size_t>(o)] =
          std::min<Index>(in - 1, static_cast<Index>(std::floor((static_cast<double>(o) + 0.5) * scale)));
    }
  }
};

// A frame: rows x cols pixels, each row `*_stride` bytes from the previous one.
struct FrameView {
  const std::uint8_t* colour = nullptr;  // 3 bytes per pixel in `order`
  std::size_t colour_stride = 0;
  ColourOrder order = ColourOrder::kRgb;
  const void* depth = nullptr;           // one value per pixel in `unit`; null: a colour frame alone
  std::size_t depth_stride = 0;
  DepthUnit unit = DepthUnit::kMetres32;
  int rows = 0, cols = 0;
};

class FrameResampler {
 public:
  explicit FrameResampler(Index side)
      : side_(side), rgb_(static_cast<std::size_t>(side * side * 3)), depth_(static_cast<std::size_t>(side * side)) {}

  // The frame at the stored size, in rgb() (RGB uint8) and depth() (metres). A frame that is not square
  // is refused (kAspectMismatch: the stored image is square, another aspect would need a crop the model
  // was not trained on). May allocate (std::bad_alloc) only when the frame size changes.
  Status resample(const FrameView& frame) {
    if (frame.colour == nullptr || frame.rows < 1 || frame.cols < 1) return Status::kInvalidArgument;
    if (frame.rows != frame.cols) return Status::kAspectMismatch;
    if (frame.rows != rows_ || frame.cols != cols_) {
      rows_taps_.build(frame.rows, side_);
      cols_taps_.build(frame.cols, side_);
      horizontal_.resize(static_cast<std::size_t>(frame.rows) * static_cast<std::size_t>(side_ * 3));
      rows_ = frame.rows;
      cols_ = frame.cols;
    }
    resample_colour(frame);
    if (frame.depth != nullptr) resample_depth(frame);
    return Status::kOk;
  }

  // Stored-size pixel (u, v) -> pixel of the last resampled frame.
  void to_frame(double u, double v, double& x, double& y) const {
    const double side = static_cast<double>(side_);
    x = (u + 0.5) * static_cast<double>(cols_) / side - 0.5;
    y = (v + 0.5) * static_cast<double>(rows_) / side - 0.5;
  }

  Index side() const { return side_; }
  const std::vector<std::uint8_t>& rgb() const { return rgb_; }
  const std::vector<float>& depth() const { return depth_; }

 private:
  void resample_colour(const FrameView& frame) {
    const int red = frame.order == ColourOrder::kBgr ? 2 : 0, blue = 2 - red;
    const Index side = side_;
    if (frame.rows == side && frame.cols == side) {  // the stored size: only the channel order changes
      for (Index r = 0; r < side; ++r) {
        const std::uint8_t* in = frame.colour + static_cast<std::size_t>(r) * frame.colour_stride;
        std::uint8_t* out = &rgb_[static_cast<std::size_t>(r * side * 3)];
        for (Index c = 0; c < side; ++c, in += 3, out += 3) {
          out[0] = in[red];
          out[1] = in[1];
          out[2] = in[blue];
        }
      }
      return;
    }
    // Separable area average: along each row into `horizontal_`, then down each column.
    for (int r = 0; r < frame.rows; ++r) {
      const std::uint8_t* in = frame.colour + static_cast<std::size_t>(r) * frame.colour_stride;
      float* out = &horizontal_[static_cast<std::size_t>(r) * static_cast<std::size_t>(side * 3)];
      for (Index c = 0; c < side; ++c) {
        float sum[3] = {0, 0, 0};
        for (Index k = cols_taps_.first[c]; k < cols_taps_.first[c + 1]; ++k) {
          const std::uint8_t* px = in + cols_taps_.index[k] * 3;
          for (int ch = 0; ch < 3; ++ch) sum[ch] += cols_taps_.weight[k] * static_cast<float>(px[ch]);
        }
        out[c * 3 + 0] = sum[red];
        out[c * 3 + 1] = sum[1];
        out[c * 3 + 2] = sum[blue];
      }
    }
    for (Index r = 0; r < side; ++r) {
      for (Index i = 0; i < side * 3; ++i) {
        float sum = 0;
        for (Index k = rows_taps_.first[r]; k < rows_taps_.first[r + 1]; ++k)
          sum += rows_taps_.weight[k] * horizontal_[static_cast<std::size_t>(rows_taps_.index[k] * side * 3 + i)];
        rgb_[static_cast<std::size_t>(r * side * 3 + i)] = static_cast<std::uint8_t>(std::clamp(std::lround(sum), 0L, 255L));
      }
    }
  }

  void resample_depth(const FrameView& frame) {
    const auto* bytes = static_cast<const std::uint8_t*>(frame.depth);
    for (Index r = 0; r < side_; ++r) {
      const std::uint8_t* row = bytes + static_cast<std::size_t>(rows_taps_.nearest[static_cast<std::size_t>(r)]) * frame.depth_stride;
      float* out = &depth_[static_cast<std::size_t>(r * side_)];
      for (Index c = 0; c < side_; ++c) {
        const Index col = cols_taps_.nearest[static_cast<std::size_t>(c)];
        if (frame.unit == DepthUnit::kMillimetres16)
          out[c] = static_cast<float>(static_cast<double>(reinterpret_cast<const std::uint16_t*>(row)[col]) * 1e-3);
        else
          out[c] = reinterpret_cast<const float*>(row)[col];
      }
    }
  }

  Index side_;
  std::vector<std::uint8_t> rgb_;
  std::vector<float> depth_;
  std::vector<float> horizontal_;  // frame rows x stored columns x 3
  AreaTaps rows_taps_, cols_taps_;
  int rows_ = -1, cols_ = -1;      // the frame size the tables are built for
};

}  // namespace r2diff
