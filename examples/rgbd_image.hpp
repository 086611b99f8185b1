// Reading an RGB-D frame from disk with OpenCV into the layout the engine takes: RGB uint8 (H x W x 3,
// row-major) and depth float32 in metres (H x W). Shared by the example programs.
#pragma once

#include <cstdint>
#include <cstdlib>
#include <opencv2/core.hpp>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>
#include <stdexcept>
#include <string>
#include <vector>

namespace examples {

struct RgbdImage {
  cv::Mat bgr;                    // as read, for drawing on
  std::vector<std::uint8_t> rgb;  // rows x cols x 3
  std::vector<float> depth;       // rows x cols, metres
  int rows = 0, cols = 0;
};

// OpenCV reads EXR only when this is set before its first use of the codec.
inline void enable_exr() { ::setenv("OPENCV_IO_ENABLE_OPENEXR", "1", 0); }

// depth_scale: metres per unit of the depth file; <= 0 picks the usual convention of the format
// (16-bit integer images hold millimetres, float images hold metres).
inline RgbdImage read_rgbd(const std::string& rgb_path, const std::string& depth_path, double depth_scale,
                           int expected_side) {
  RgbdImage image;
  image.bgr = cv::imread(rgb_path, cv::IMREAD_COLOR);
  if (image.bgr.empty()) throw std::runtime_error("cannot read the colour image '" + rgb_path + "'");
  const cv::Mat raw = cv::imread(depth_path, cv::IMREAD_ANYDEPTH);
  if (raw.empty()) throw std::runtime_error("cannot read the depth image '" + depth_path + "'");

  auto size_of = [](const cv::Mat& m) { return std::to_string(m.cols) + "x" + std::to_string(m.rows); };
  const std::string expected = std::to_string(expected_side) + "x" + std::to_string(expected_side);
  if (image.bgr.rows != expected_side || image.bgr.cols != expected_side)
    throw std::runtime_error("colour image '" + rgb_path + "' is " + size_of(image.bgr) + ", the model expects " +
                             expected + " (its stored image size)");
  if (raw.rows != expected_side || raw.cols != expected_side)
    throw std::runtime_error("depth image '" + depth_path + "' is " + size_of(raw) + ", the model expects " + expected +
                             " (its stored image size)");

  double scale = depth_scale;
  if (raw.depth() == CV_16U) {
    if (scale <= 0) scale = 0.001;
  } else if (raw.depth() == CV_32F || raw.depth() == CV_64F) {
    if (scale <= 0) scale = 1.0;
  } else {
    throw std::runtime_error("depth image '" + depth_path +
                             "' is neither 16-bit integer (PNG) nor 32-bit float (TIFF, EXR)");
  }
  cv::Mat metres, rgb;
  raw.convertTo(metres, CV_32F, scale);
  cv::cvtColor(image.bgr, rgb, cv::COLOR_BGR2RGB);
  image.rows = rgb.rows;
  image.cols = rgb.cols;
  // imread returns continuous matrices, so each is one row-major block.
  image.rgb.assign(rgb.ptr<std::uint8_t>(), rgb.ptr<std::uint8_t>() + rgb.total() * 3);
  image.depth.assign(metres.ptr<float>(), metres.ptr<float>() + metres.total());
  return image;
}

}  // namespace examples
