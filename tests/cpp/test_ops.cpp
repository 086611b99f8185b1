// Each engine op against PyTorch (float64 reference, tests/golden/make_op_goldens.py), in float and double.
#include <gtest/gtest.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstdio>
#include <cstring>
#include <limits>
#include <vector>

#include "golden.hpp"
#include "r2diff/ops/activation.hpp"
#include "r2diff/ops/attention.hpp"
#include "r2diff/ops/avg_pool2d.hpp"
#include "r2diff/ops/conv1d.hpp"
#include "r2diff/ops/conv2d.hpp"
#include "r2diff/ops/conv_transpose2d.hpp"
#include "r2diff/ops/grid_sample.hpp"
#include "r2diff/ops/layer_norm.hpp"
#include "r2diff/ops/linear.hpp"
#include "r2diff/ops/softmax.hpp"
#include "r2diff/ops/transformer_encoder_layer.hpp"

namespace r2diff {
namespace {

using testing::case_params;
using testing::expect_close;

const SafetensorsFile& ops_file() { return testing::golden_file("ops.safetensors"); }

template <typename T>
class OpsParity : public ::testing::Test {
 protected:
  Buffer<T> input(const std::string& name) { return ops_file().read<T>(name); }
  Buffer<double> expected(const std::string& name) { return ops_file().read<double>(name + ".expected"); }
};

using Scalars = ::testing::Types<float, double>;
TYPED_TEST_SUITE(OpsParity, Scalars);

TYPED_TEST(OpsParity, Linear) {
  using T = TypeParam;
  const auto layer = ops::Linear<T>::load(ops_file(), "linear.params", 13, 5);
  const auto x = this->input("linear.x");
  std::vector<T> y(7 * 5);
  layer(x.data(), 7, y.data());
  expect_close("linear", y, this->expected("linear"));
}

// The golden case `name` through the engine's Conv2d.
template <typename T>
std::vector<T> run_conv2d(const std::string& name, const ops::Epilogue& epilogue = {}) {
  const auto p = case_params(ops_file(), name);
  ops::Conv2dShape shape{p["in_channels"], p["out_channels"], p["kernel"], p["stride"], p["padding"], p["groups"]};
  const auto conv = ops::Conv2d<T>::load(ops_file(), name + ".params", shape);
  const Index h = p["h"], w = p["w"];
  const auto x = ops_file().read<T>(name + ".x");
  std::vector<T> y(static_cast<std::size_t>(shape.out_size(h) * shape.out_size(w) * shape.out_channels));
  std::vector<T> scratch(static_cast<std::size_t>(conv.workspace_size(h, w)));
  conv(x.data(), h, w, y.data(), scratch.data(), epilogue);
  return y;
}

TYPED_TEST(OpsParity, Conv2d) {
  for (const std::string name : {"conv_dense", "conv_patchify", "conv_depthwise", "conv_depthwise_tail"})
    expect_close(name, run_conv2d<TypeParam>(name), this->expected(name));
}

// The stem's GELU runs in the GEMM's epilogue: PyTorch's convolution, then the exact erf GELU.
TYPED_TEST(OpsParity, Conv2dFinishesItsOutputInTheEpilogue) {
  for (const std::string name : {"conv_dense", "conv_patchify"}) {
    const auto y = run_conv2d<TypeParam>(name, {ops::Activation::kGelu, false, std::nullopt});
    auto expected = this->expected(name);
    for (double& v : expected) v = 0.5 * v * (1.0 + std::erf(v / std::sqrt(2.0)));
    expect_close(name + " + GELU", y, expected);
  }
}

TYPED_TEST(OpsParity, ConvTranspose2d) {
  using T = TypeParam;
  for (const std::string name : {"conv_transpose_k2s2", "conv_transpose_k3s2p1"}) {
    const auto p = case_params(ops_file(), name);
    ops::ConvTranspose2dShape shape{p["in_channels"], p["out_channels"], p["kernel"],
                                    p["stride"],      p["padding"],      p["output_padding"]};
    const auto conv = ops::ConvTranspose2d<T>::load(ops_file(), name + ".params", shape);
    const Index h = p["h"], w = p["w"];
    const auto x = this->input(name + ".x");
    std::vector<T> y(static_cast<std::size_t>(shape.out_size(h) * shape.out_size(w) * shape.out_channels));
    std::vector<T> scratch(static_cast<std::size_t>(conv.workspace_size(h, w)));
    conv(x.data(), h, w, y.data(), scratch.data());
    expect_close(name, y, this->expected(name));
  }
}

// Written as it is and added into rows that hold 1 (the denoiser adds it into the motion tokens).
TYPED_TEST(OpsParity, Conv1d) {
  using T = TypeParam;
  for (const std::string name : {"conv1d_k5", "conv1d_k1", "conv1d_k7_short"}) {
    const auto p = case_params(ops_file(), name);
    const auto conv = ops::Conv1d<T>::load(ops_file(), name + ".params", p["in_channels"], p["out_channels"], p["kernel"]);
    const Index batch = p["batch"], length = p["length"], out = p["out_channels"];
    const auto x = this->input(name + ".x");
    std::vector<T> scratch(static_cast<std::size_t>(conv.workspace_size(batch, length)));
    std::vector<T> y(static_cast<std::size_t>(batch * length * out));
    conv(x.data(), batch, length, y.data(), scratch.data());
    expect_close(name, y, this->expected(name));
    std::fill(y.begin(), y.end(), T(1));
    conv(x.data(), batch, length, y.data(), scratch.data(), {std::nullopt, true, std::nullopt});
    auto plus_one = this->expected(name);
    for (auto& v : plus_one) v += 1;
    expect_close(name + " (accumulated)", y, plus_one);
  }
}

TEST(Conv1d, RefusesAnEvenKernel) {
  EXPECT_THROW(ops::Conv1d<float>::load(ops_file(), "conv1d_k5.params", 10, 12, 4), Error);
}

TYPED_TEST(OpsParity, LayerNorm) {
  using T = TypeParam;
  const auto norm = ops::LayerNorm<T>::load(ops_file(), "layer_norm.params", 16, 1e-6);
  auto x = this->input("layer_norm.x");
  norm(x.data(), 9, x.data());  // in place, as the transformer uses it
  expect_close("layer_norm", x, this->expected("layer_norm"));
}

TYPED_TEST(OpsParity, Activations) {
  const std::pair<const char*, ops::Activation> cases[] = {
      {"gelu", ops::Activation::kGelu}, {"silu", ops::Activation::kSilu}, {"relu", ops::Activation::kRelu}};
  for (const auto& [name, activation] : cases) {
    auto x = this->input(std::string(name) + ".x");
    ops::apply(activation, x.data(), static_cast<Index>(x.size()));
    expect_close(name, x, this->expected(name));
  }
}

TYPED_TEST(OpsParity, Softmax) {
  for (const std::string name : {"softmax", "softmax_wide"}) {
    const auto p = case_params(ops_file(), name);
    const Index rows = p["rows"], cols = p["cols"];
    auto x = this->input(name + ".x");
    std::vector<TypeParam> inverse_sums(static_cast<std::size_t>(rows));
    ops::exp_rows(x.data(), rows, cols, inverse_sums.data());
    for (std::size_t i = 0; i < x.size(); ++i) x[i] *= inverse_sums[i / static_cast<std::size_t>(cols)];
    expect_close(name, x, this->expected(name));
  }
}

// The softmax's exponential against the C library's, in double, over [-87, 0]; its clamp and NaN as
// documented.
TEST(SoftmaxExp, MatchesTheLibraryExponential) {
  if constexpr (ops::detail::kFloatLanes > 1) {
    using namespace Eigen::internal;
    constexpr Index lanes = ops::detail::kFloatLanes;
    const auto exp_of = [](float x) {
      alignas(64) float values[lanes];
      std::fill(values, values + lanes, x);
      pstore(values, ops::detail::exp_of_nonpositive(pload<ops::detail::FloatPacket>(values)));
      return values[0];
    };
    double worst = 0;
    const auto check = [&](float x) {
      const double want = std::exp(static_cast<double>(x));
      worst = std::max(worst, std::abs(exp_of(x) - want) / want);
    };
    // Every 4099th float of the range (each exponent, many mantissas), by its bit pattern: the negative
    // floats' patterns grow with their magnitude.
    constexpr std::uint32_t kMinusZero = 0x80000000u, kMinus87 = 0xC2AE0000u;
    for (std::uint32_t bits = kMinusZero; bits <= kMinus87; bits += 4099) {
      float x;
      std::memcpy(&x, &bits, sizeof x);
      check(x);
    }
    for (int i = 0; i <= 1000000; ++i) check(-87.0f * static_cast<float>(i) / 1e6f);  // evenly over [-87, 0]
    std::printf("  exp_of_nonpositive: worst relative error %.3e\n", worst);
    EXPECT_LE(worst, 2.5e-7);
    EXPECT_EQ(exp_of(0.0f), 1.0f);
    EXPECT_GT(exp_of(-1000.0f), 0.0f);
    EXPECT_LE(exp_of(-1000.0f), 1.7e-38f);
    EXPECT_TRUE(std::isnan(exp_of(std::numeric_limits<float>::quiet_NaN())));
  } else {
    GTEST_SKIP() << "Eigen has no float SIMD packet here; softmax uses Eigen's exp";
  }
}

TYPED_TEST(OpsParity, SelfAttention) {
  using T = TypeParam;
  const auto attention = ops::SelfAttention<T>::load(ops_file(), "attention.params", 16, 4);
  const auto x = this->input("attention.x");
  std::vector<T> y(x.size());
  std::vector<T> scratch(static_cast<std::size_t>(attention.workspace_size(2, 7)));
  attention(x.data(), 2, 7, y.data(), scratch.data());
  expect_close("attention", y, this->expected("attention"));
}

TYPED_TEST(OpsParity, TransformerEncoderLayer) {
  using T = TypeParam;
  for (const std::string name : {"encoder_post_norm", "encoder_pre_norm"}) {
    const auto p = case_params(ops_file(), name);
    ops::TransformerLayerShape shape;
    shape.dim = p["dim"];
    shape.heads = p["heads"];
    shape.feedforward = p["feedforward"];
    shape.norm_first = p["norm_first"];
    shape.activation = p["activation"] == "gelu" ? ops::Activation::kGelu : ops::Activation::kRelu;
    const auto layer = ops::TransformerEncoderLayer<T>::load(ops_file(), name + ".params", shape);
    const Index batch = p["batch"], length = p["length"];
    auto x = this->input(name + ".x");
    std::vector<T> scratch(static_cast<std::size_t>(layer.workspace_size(batch, length)));
    layer(x.data(), batch, length, scratch.data());
    expect_close(name, x, this->expected(name));
  }
}

TYPED_TEST(OpsParity, GridSample) {
  using T = TypeParam;
  for (const std::string name : {"grid_sample_zeros", "grid_sample_border"}) {
    const auto p = case_params(ops_file(), name);
    const Index h = p["h"], w = p["w"], c = p["c"], points = p["points"];
    const auto padding = p["padding"] == "zeros" ? ops::Padding::kZeros : ops::Padding::kBorder;
    const auto map = this->input(name + ".map");
    const auto grid = this->input(name + ".grid");
    std::vector<T> y(static_cast<std::size_t>(points * c));
    for (Index i = 0; i < points; ++i)
      ops::grid_sample_point(map.data(), h, w, c, grid[2 * i], grid[2 * i + 1], padding, y.data() + i * c);
    expect_close(name, y, this->expected(name));
  }
}

TYPED_TEST(OpsParity, AvgPool2d) {
  using T = TypeParam;
  for (const std::string name : {"avg_pool2d_w4", "avg_pool2d_w1"}) {
    const auto p = case_params(ops_file(), name);
    const Index channels = p["channels"], side = p["side"], window = p["window"], cells = side / window;
    const auto x = this->input(name + ".x");
    std::vector<T> y(static_cast<std::size_t>(cells * cells * channels));
    ops::avg_pool2d(x.data(), side, channels, window, y.data());
    expect_close(name, y, this->expected(name));
  }
}

}  // namespace
}  // namespace r2diff
