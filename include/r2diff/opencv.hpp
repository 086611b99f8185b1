// Optional OpenCV adapter: predict from the cv::Mat a camera driver gives, of any square size, and draw a
// predicted motion on an image. Only OpenCV users include it; no other engine header depends on OpenCV.
// Frames are brought to the model's stored size by FrameResampler (r2diff/frame_resampler.hpp): the
// predicted (u, v) are stored-size pixels, `to_frame` maps them onto the frame. After the first frame of
// a given size, predict() allocates nothing.
#pragma once

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <opencv2/core.hpp>
#include <opencv2/imgproc.hpp>
#include <string>
#include <vector>

#include "r2diff/frame_resampler.hpp"
#include "r2diff/motion_state.hpp"
#include "r2diff/predictor.hpp"

namespace r2diff {

template <typename T>
class OpenCvPredictor {
 public:
  // The predictor is borrowed: it must outlive the adapter.
  explicit OpenCvPredictor(Predictor<T>& predictor)
      : predictor_(predictor), resampler_(predictor.model().preprocessor().stored_size) {}

  // colour: CV_8UC3 in `order`; depth: CV_16UC1 millimetres or CV_32FC1 metres, the colour's size. A frame
  // of another type (kUnsupportedImageFormat), a depth of another size (kWrongImageSize) or a frame that
  // is not square (kAspectMismatch) is refused without predicting.
  const Prediction<T>& predict(const cv::Mat& colour, const cv::Mat& depth, ColourOrder order = ColourOrder::kBgr) noexcept {
    return predict_frame(colour, &depth, order);
  }

  // An RGB-only model's prediction from the colour frame alone (an RGB-D model answers kInvalidArgument).
  const Prediction<T>& predict(const cv::Mat& colour, ColourOrder order = ColourOrder::kBgr) noexcept {
    return predict_frame(colour, nullptr, order);
  }

  // Stored-size pixel (u, v) of a motion -> pixel of the last accepted frame.
  cv::Point2d to_frame(double u, double v) const {
    cv::Point2d p;
    resampler_.to_frame(u, v, p.x, p.y);
    return p;
  }

  const FrameResampler& resampler() const { return resampler_; }
  const Predictor<T>& predictor() const { return predictor_; }

 private:
  const Prediction<T>& predict_frame(const cv::Mat& colour, const cv::Mat* depth, ColourOrder order) noexcept {
    const bool reads_depth = predictor_.model().preprocessor().reads_depth();
    Status status = reads_depth && depth == nullptr ? Status::kInvalidArgument : check(colour, reads_depth ? depth : nullptr);
    if (status == Status::kOk) {
      FrameView frame;
      frame.colour = colour.ptr<std::uint8_t>();
      frame.colour_stride = colour.step[0];
      frame.order = order;
      if (reads_depth) {
        frame.depth = depth->ptr();
        frame.depth_stride = depth->step[0];
        frame.unit = depth->type() == CV_16UC1 ? DepthUnit::kMillimetres16 : DepthUnit::kMetres32;
      }
      frame.rows = colour.rows;
      frame.cols = colour.cols;
      try {
        status = resampler_.resample(frame);
      } catch (...) {  // std::bad_alloc sizing the tables of a new frame size
        status = Status::kInvalidArgument;
      }
    }
    if (status != Status::kOk) {
      refused_.status = status;
      return refused_;
    }
    const Index side = resampler_.side();
    return predictor_.predict(resampler_.rgb().data(), reads_depth ? resampler_.depth().data() : nullptr, side, side);
  }

  // depth: null for an RGB-only model, which reads none.
  static Status check(const cv::Mat& colour, const cv::Mat* depth) {
    if (colour.empty() || colour.dims != 2 || (depth != nullptr && (depth->empty() || depth->dims != 2)))
      return Status::kInvalidArgument;
    if (colour.type() != CV_8UC3 || (depth != nullptr && depth->type() != CV_16UC1 && depth->type() != CV_32FC1))
      return Status::kUnsupportedImageFormat;
    if (depth != nullptr && (depth->rows != colour.rows || depth->cols != colour.cols)) return Status::kWrongImageSize;
    return Status::kOk;
  }

  Predictor<T>& predictor_;
  FrameResampler resampler_;
  Prediction<T> refused_;  // what a refused frame returns: only its status is set
};

// Colour of time s in [0, 1] along a drawn motion: blue at the start, red at the end (BGR).
inline cv::Scalar motion_colour(double s, double brightness) { return cv::Scalar(255 * (1 - s), 64, 255 * s) * brightness; }

// Draw a motion (count states of kStateDim values, (u, v) in stored-size pixels) on a BGR image: a polyline
// coloured by time, `thickness` pixels wide, the grasp closing marked by a cross and opening by a square.
// `to_image` maps stored-size pixels onto the image (OpenCvPredictor::to_frame, or the identity). Allocates:
// not for the real-time path.
template <typename ToImage>
void draw_motion(cv::Mat& image, const double* states, Index count, double brightness, ToImage&& to_image,
                 int thickness = 1) {
  constexpr int kShift = 4;  // sub-pixel precision: coordinates in 1/16 pixel
  auto point = [&](Index t, int shift) {
    const cv::Point2d p = to_image(states[t * kStateDim + kStateU], states[t * kStateDim + kStateV]);
    return cv::Point(static_cast<int>(std::lround(p.x * (1 << shift))), static_cast<int>(std::lround(p.y * (1 << shift))));
  };
  for (Index t = 0; t + 1 < count; ++t) {
    const double s = count > 1 ? static_cast<double>(t) / static_cast<double>(count - 1) : 0.0;
    cv::line(image, point(t, kShift), point(t + 1, kShift), motion_colour(s, brightness), thickness, cv::LINE_AA, kShift);
  }
  for (Index t = 1; t < count; ++t) {
    const bool was_open = states[(t - 1) * kStateDim + kStateGrasp] >= 0.5,
               is_open = states[t * kStateDim + kStateGrasp] >= 0.5;
    if (was_open != is_open)
      cv::drawMarker(image, point(t, 0), cv::Scalar(255, 255, 255) * brightness,
                     is_open ? cv::MARKER_SQUARE : cv::MARKER_TILTED_CROSS, 5 + 3 * (thickness - 1), thickness);
  }
}

// The best candidate of a prediction on the frame it was predicted from, in place: the retrieved start
// dimmed, the refined motion bright.
template <typename T>
void draw_prediction(cv::Mat& frame, const OpenCvPredictor<T>& adapter, const Prediction<T>& prediction) {
  const Index count = prediction.states;
  std::vector<double> start(static_cast<std::size_t>(count * kStateDim));
  adapter.predictor().model().denormalise(prediction.start.data(), count, start.data());
  auto to_frame = [&](double u, double v) { return adapter.to_frame(u, v); };
  draw_motion(frame, start.data(), count, 0.5, to_frame);
  draw_motion(frame, prediction.motion.data(), count, 1.0, to_frame);
}

// A picture of a prediction for a person: the frame enlarged by an integer factor to at least `min_side` pixels,
// the retrieved start (dim) and the refined motion (bright) drawn on it with lines a few pixels wide, and a
// legend panel beside the scene, so that nothing covers it. Allocates: not for the real-time path.
template <typename T>
cv::Mat overlay_image(const cv::Mat& frame, const OpenCvPredictor<T>& adapter, const Prediction<T>& prediction,
                      int min_side = 512) {
  const int scale = std::max(1, (min_side + std::max(frame.cols, frame.rows) - 1) / std::max(frame.cols, frame.rows));
  cv::Mat scene;
  cv::resize(frame, scene, cv::Size(frame.cols * scale, frame.rows * scale), 0, 0, cv::INTER_NEAREST);
  const Index count = prediction.states;
  std::vector<double> start(static_cast<std::size_t>(count * kStateDim));
  adapter.predictor().model().denormalise(prediction.start.data(), count, start.data());
  auto to_scene = [&](double u, double v) {  // frame pixel centres onto the enlarged scene's
    const cv::Point2d p = adapter.to_frame(u, v);
    return cv::Point2d((p.x + 0.5) * scale - 0.5, (p.y + 0.5) * scale - 0.5);
  };
  const int thickness = std::max(2, scale / 2);
  draw_motion(scene, start.data(), count, 0.5, to_scene, thickness);
  draw_motion(scene, prediction.motion.data(), count, 1.0, to_scene, thickness);

  constexpr int kPanel = 280, kLine = 22;
  cv::Mat canvas(scene.rows, scene.cols + kPanel, CV_8UC3, cv::Scalar(32, 32, 32));
  scene.copyTo(canvas(cv::Rect(0, 0, scene.cols, scene.rows)));
  const int x = scene.cols + 12;
  int y = 28;
  auto text = [&](const std::string& s, const cv::Scalar& colour) {
    cv::putText(canvas, s, cv::Point(x + 34, y + 5), cv::FONT_HERSHEY_SIMPLEX, 0.45, colour, 1, cv::LINE_AA);
  };
  auto swatch = [&](double brightness) {
    for (int i = 0; i < 28; ++i)
      cv::line(canvas, cv::Point(x + i, y), cv::Point(x + i + 1, y), motion_colour(i / 27.0, brightness), 3, cv::LINE_AA);
  };
  const cv::Scalar white(235, 235, 235);
  swatch(1.0);
  text("refined motion", white);
  y += kLine;
  swatch(0.5);
  text("retrieved start (dim)", white);
  y += kLine;
  text("blue -> red: start -> end", white);
  y += kLine;
  cv::drawMarker(canvas, cv::Point(x + 14, y), white, cv::MARKER_TILTED_CROSS, 10, 2);
  text("gripper closes", white);
  y += kLine;
  cv::drawMarker(canvas, cv::Point(x + 14, y), white, cv::MARKER_SQUARE, 10, 2);
  text("gripper opens", white);
  y += 2 * kLine;
  text(prediction.neighbours.empty() ? "start: retrieved entry " + std::to_string(prediction.retrieved[0])
                                     : "start: mean of " + std::to_string(prediction.neighbours.size()) + " entries",
       white);
  y += kLine;
  text("refined from n = " + std::to_string(adapter.predictor().start_step()), white);
  return canvas;
}

}  // namespace r2diff
