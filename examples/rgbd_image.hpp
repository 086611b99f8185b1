// Reading an RGB-D frame from disk with OpenCV, as a camera driver would hand it over: a BGR colour
// image and a depth image in 16-bit millimetres or 32-bit float metres, the layouts the OpenCV adapter
// (r2diff/opencv.hpp) takes. Shared by the example programs.
#pragma once

#include <cstdlib>
#include <opencv2/core.hpp>
#include <opencv2/imgcodecs.hpp>
#include <stdexcept>
#include <string>

namespace examples {

struct RgbdFrame {
  cv::Mat bgr;    // CV_8UC3
  cv::Mat depth;  // CV_16UC1 millimetres or CV_32FC1 metres
};

// OpenCV reads EXR only when this is set before its first use of the codec.
inline void enable_exr() { ::setenv("OPENCV_IO_ENABLE_OPENEXR", "1", 0); }

// depth_scale: metres per unit of the depth file; <= 0 keeps the usual convention of the format
// (16-bit integer images hold millimetres, float images hold metres).
inline RgbdFrame read_rgbd(const std::string& rgb_path, const std::string& depth_path, double depth_scale) {
  RgbdFrame frame;
  frame.bgr = cv::imread(rgb_path, cv::IMREAD_COLOR);
  if (frame.bgr.empty()) throw std::runtime_error("cannot read the colour image '" + rgb_path + "'");
  const cv::Mat raw = cv::imread(depth_path, cv::IMREAD_ANYDEPTH);
  if (raw.empty()) throw std::runtime_error("cannot read the depth image '" + depth_path + "'");
  if (raw.depth() != CV_16U && raw.depth() != CV_32F && raw.depth() != CV_64F)
    throw std::runtime_error("depth image '" + depth_path + "' is neither 16-bit integer (PNG) nor float (TIFF, EXR)");
  if (depth_scale > 0) raw.convertTo(frame.depth, CV_32F, depth_scale);
  else if (raw.depth() == CV_64F) raw.convertTo(frame.depth, CV_32F);
  else frame.depth = raw;
  if (frame.depth.size() != frame.bgr.size())
    throw std::runtime_error("depth image '" + depth_path + "' is not the size of the colour image '" + rgb_path + "'");
  return frame;
}

}  // namespace examples
