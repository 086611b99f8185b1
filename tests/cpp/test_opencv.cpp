// The OpenCV adapter against the plain API on the same pixels (golden model): bit-identical motions for
// frames at the stored size and for frames whose resampling is exact, no allocation after the first frame
// of a size, and refused frames reported as a status.
#include <gtest/gtest.h>

#include <opencv2/core.hpp>
#include <opencv2/imgproc.hpp>

#include "allocation_counter.hpp"
#include "golden.hpp"
#include "r2diff/opencv.hpp"

namespace r2diff {
namespace {

struct Frame {
  cv::Mat rgb, bgr, metres, millimetres;  // the golden input at the stored size
};

const Frame& golden_frame() {
  static const Frame frame = [] {
    const auto& g = testing::golden_file("layers_f32.safetensors");
    const Buffer<std::uint8_t> rgb = g.read<std::uint8_t>("input.rgb");
    const Buffer<float> depth = g.read<float>("input.depth");
    const int side = static_cast<int>(g.tensor("input.depth").shape[0]);
    Frame f;
    f.rgb = cv::Mat(side, side, CV_8UC3, const_cast<std::uint8_t*>(rgb.data())).clone();
    cv::cvtColor(f.rgb, f.bgr, cv::COLOR_RGB2BGR);
    f.metres = cv::Mat(side, side, CV_32FC1, const_cast<float*>(depth.data())).clone();
    f.metres.convertTo(f.millimetres, CV_16U, 1000.0);
    return f;
  }();
  return frame;
}

std::string model_path() { return std::string(R2DIFF_GOLDEN_DIR) + "/model.safetensors"; }

PredictorOptions options() {
  PredictorOptions o;
  o.seed = 11;
  o.top_k = 2;
  return o;
}

// The plain API's motion for RGB pixels and depth in metres at the stored size.
std::vector<float> plain(const cv::Mat& rgb, const cv::Mat& metres) {
  Predictor<float> predictor(model_path(), options());
  const cv::Mat rgb_c = rgb.clone(), metres_c = metres.clone();
  const auto& out = predictor.predict(rgb_c.ptr<std::uint8_t>(), metres_c.ptr<float>(), rgb.rows, rgb.cols);
  EXPECT_EQ(out.status, Status::kOk) << to_string(out.status);
  return out.normalised;
}

// Each pixel repeated factor x factor times: area averaging back to the stored size is exact.
cv::Mat repeated(const cv::Mat& image, int factor) {
  cv::Mat out;
  cv::resize(image, out, {}, factor, factor, cv::INTER_NEAREST);
  return out;
}

TEST(OpenCvAdapter, StoredSizeFramesGiveThePlainApisMotion) {
  const Frame& f = golden_frame();
  const std::vector<float> want = plain(f.rgb, f.metres);
  Predictor<float> predictor(model_path(), options());
  OpenCvPredictor<float> adapter(predictor);
  EXPECT_EQ(adapter.predict(f.bgr, f.metres).normalised, want);
  EXPECT_EQ(adapter.predict(f.rgb, f.metres, ColourOrder::kRgb).normalised, want);
  // Millimetres: the plain API given the same depth converted to metres.
  cv::Mat converted(f.millimetres.size(), CV_32FC1);
  for (int r = 0; r < converted.rows; ++r)
    for (int c = 0; c < converted.cols; ++c)
      converted.at<float>(r, c) = static_cast<float>(static_cast<double>(f.millimetres.at<std::uint16_t>(r, c)) * 1e-3);
  EXPECT_EQ(adapter.predict(f.bgr, f.millimetres).normalised, plain(f.rgb, converted));
}

TEST(OpenCvAdapter, LargerFramesAreResampledToTheStoredSize) {
  const Frame& f = golden_frame();
  const std::vector<float> want = plain(f.rgb, f.metres);
  Predictor<float> predictor(model_path(), options());
  OpenCvPredictor<float> adapter(predictor);
  for (const int factor : {2, 3}) {
    const auto& out = adapter.predict(repeated(f.bgr, factor), repeated(f.metres, factor));
    ASSERT_EQ(out.status, Status::kOk) << to_string(out.status);
    EXPECT_EQ(out.normalised, want) << factor << "x frame";
    // Stored pixel centres land on the centres of their factor x factor blocks.
    const cv::Point2d p = adapter.to_frame(0, 1);
    EXPECT_DOUBLE_EQ(p.x, 0.5 * factor - 0.5);
    EXPECT_DOUBLE_EQ(p.y, 1.5 * factor - 0.5);
  }
  // A non-integer factor: the colour is OpenCV's own area resize to within rounding.
  const int side = f.rgb.rows, frame_side = side * 5 / 2;
  cv::Mat large, large_depth, want_rgb;
  cv::resize(f.rgb, large, {frame_side, frame_side}, 0, 0, cv::INTER_LINEAR);
  cv::resize(f.metres, large_depth, {frame_side, frame_side}, 0, 0, cv::INTER_NEAREST);
  cv::resize(large, want_rgb, {side, side}, 0, 0, cv::INTER_AREA);
  ASSERT_EQ(adapter.predict(large, large_depth, ColourOrder::kRgb).status, Status::kOk);
  const cv::Mat got(side, side, CV_8UC3, const_cast<std::uint8_t*>(adapter.resampler().rgb().data()));
  cv::Mat difference;
  cv::absdiff(got, want_rgb, difference);
  double worst = 0;
  cv::minMaxLoc(difference.reshape(1), nullptr, &worst);
  EXPECT_LE(worst, 1.0);
}

TEST(OpenCvAdapter, AllocationCounterSeesOpenCvsAllocator) {
  allocations = 0;
  counting = true;
  const cv::Mat image(100, 100, CV_8UC3);
  counting = false;
  EXPECT_GE(allocations.load(), 1);
}

TEST(OpenCvAdapter, AllocatesNothingAfterTheFirstFrameOfASize) {
  const Frame& f = golden_frame();
  const cv::Mat bgr = repeated(f.bgr, 2), millimetres = repeated(f.millimetres, 2);
  for (const int threads : {1, 2}) {
    PredictorOptions o = options();
    o.threads = threads;
    Predictor<float> predictor(model_path(), o);
    OpenCvPredictor<float> adapter(predictor);
    adapter.predict(bgr, millimetres);  // warm-up: builds the tables of this frame size
    allocations = 0;
    counting = true;
    Status status = Status::kOk;
    for (int i = 0; i < 3; ++i) status = adapter.predict(bgr, millimetres).status;
    counting = false;
    EXPECT_EQ(status, Status::kOk);
    EXPECT_EQ(allocations.load(), 0) << threads << " threads";
  }
}

TEST(OpenCvAdapter, RefusedFramesAreAStatus) {
  const Frame& f = golden_frame();
  Predictor<float> predictor(model_path(), options());
  OpenCvPredictor<float> adapter(predictor);
  const cv::Mat wide = f.bgr(cv::Rect(0, 0, f.bgr.cols, f.bgr.rows - 8)).clone();
  const cv::Mat wide_depth = f.metres(cv::Rect(0, 0, f.bgr.cols, f.bgr.rows - 8)).clone();
  EXPECT_EQ(adapter.predict(wide, wide_depth).status, Status::kAspectMismatch);
  cv::Mat grey, depth64;
  cv::cvtColor(f.bgr, grey, cv::COLOR_BGR2GRAY);
  f.metres.convertTo(depth64, CV_64F);
  EXPECT_EQ(adapter.predict(grey, f.metres).status, Status::kUnsupportedImageFormat);
  EXPECT_EQ(adapter.predict(f.bgr, depth64).status, Status::kUnsupportedImageFormat);
  EXPECT_EQ(adapter.predict(f.bgr, repeated(f.metres, 2)).status, Status::kWrongImageSize);
  EXPECT_EQ(adapter.predict(cv::Mat(), f.metres).status, Status::kInvalidArgument);
  cv::Mat nan_depth = f.metres.clone();
  nan_depth.at<float>(3, 3) = std::numeric_limits<float>::quiet_NaN();
  EXPECT_EQ(adapter.predict(f.bgr, nan_depth).status, Status::kNonFinitePixel);
  // After refusals, a good frame predicts as before.
  EXPECT_EQ(adapter.predict(f.bgr, f.metres).normalised, plain(f.rgb, f.metres));
}

// An RGB-only model: the colour frame alone gives the plain API's motion of the same pixels (a larger frame
// resampled, after the first frame of its size, with no allocation); an RGB-D model asked without depth refuses.
TEST(OpenCvAdapter, RgbOnlyModelsTakeTheColourFrameAlone) {
  const Frame& f = golden_frame();
  const std::string rgb_model = std::string(R2DIFF_GOLDEN_DIR) + "/model_rgb.safetensors";
  Predictor<float> plain_predictor(rgb_model, options());
  const cv::Mat rgb_c = f.rgb.clone();
  const std::vector<float> want = plain_predictor.predict(rgb_c.ptr<std::uint8_t>(), f.rgb.rows, f.rgb.cols).normalised;
  Predictor<float> predictor(rgb_model, options());
  OpenCvPredictor<float> adapter(predictor);
  EXPECT_EQ(adapter.predict(f.bgr).normalised, want);
  EXPECT_EQ(adapter.predict(f.bgr, f.metres).normalised, want);  // a depth given is not read
  const cv::Mat bgr = repeated(f.bgr, 2);
  EXPECT_EQ(adapter.predict(bgr).normalised, want);
  allocations = 0;
  counting = true;
  const Status status = adapter.predict(bgr).status;
  counting = false;
  EXPECT_EQ(status, Status::kOk);
  EXPECT_EQ(allocations.load(), 0);
  Predictor<float> rgbd(model_path(), options());
  OpenCvPredictor<float> rgbd_adapter(rgbd);
  EXPECT_EQ(rgbd_adapter.predict(f.bgr).status, Status::kInvalidArgument);
}

TEST(OpenCvAdapter, DrawsThePredictionOnTheFrame) {
  const Frame& f = golden_frame();
  Predictor<float> predictor(model_path(), options());
  OpenCvPredictor<float> adapter(predictor);
  const cv::Mat frame = repeated(f.bgr, 4);
  const auto& out = adapter.predict(frame, repeated(f.metres, 4));
  ASSERT_EQ(out.status, Status::kOk);
  cv::Mat canvas = frame.clone();
  draw_prediction(canvas, adapter, out);
  cv::Mat changed;
  cv::absdiff(canvas, frame, changed);
  EXPECT_GT(cv::countNonZero(changed.reshape(1)), 20);
  // The line passes through the refined motion's first waypoint, mapped onto the frame.
  const cv::Point2d first = adapter.to_frame(out.motion[0], out.motion[1]);
  const int x = static_cast<int>(std::lround(first.x)), y = static_cast<int>(std::lround(first.y));
  if (x >= 1 && y >= 1 && x + 1 < canvas.cols && y + 1 < canvas.rows) {
    cv::Mat around;
    cv::absdiff(canvas(cv::Rect(x - 1, y - 1, 3, 3)), frame(cv::Rect(x - 1, y - 1, 3, 3)), around);
    EXPECT_GT(cv::countNonZero(around.reshape(1)), 0);
  }
}

}  // namespace
}  // namespace r2diff
