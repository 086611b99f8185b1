// The whole model against the PyTorch reference (python/r2diff/model/golden.py): encoder feature map,
// STE samples, epsilon, retrieval and one DDPM refinement with injected noise, in float and double.
#include <gtest/gtest.h>

#include <algorithm>

#include "golden.hpp"
#include "r2diff/model.hpp"

namespace r2diff {
namespace {

using testing::expect_close;

std::string golden_path(const std::string& name) { return std::string(R2DIFF_GOLDEN_DIR) + "/" + name; }

// (B, C, H, W) batch b -> H x W x C.
std::vector<double> to_channels_last(const Buffer<double>& nchw, const std::vector<std::int64_t>& shape, Index b) {
  const Index C = shape[1], H = shape[2], W = shape[3];
  std::vector<double> out(static_cast<std::size_t>(C * H * W));
  for (Index c = 0; c < C; ++c)
    for (Index p = 0; p < H * W; ++p) out[static_cast<std::size_t>(p * C + c)] = nchw[static_cast<std::size_t>((b * C + c) * H * W + p)];
  return out;
}

template <typename T>
class ModelParity : public ::testing::Test {
 protected:
  static const SafetensorsFile& layers() {
    return testing::golden_file(sizeof(T) == 4 ? "layers_f32.safetensors" : "layers_f64.safetensors");
  }
  // The double build checks the arithmetic, not the float32 self-test; it is skipped there.
  static Model<T>& model() {
    static Model<T> instance(golden_path("model.safetensors"), [] {
      LoadOptions options;
      options.max_batch = 2;
      options.run_self_test = sizeof(T) == 4;
      return options;
    }());
    return instance;
  }
  // The golden input image, encoded.
  static EncodedImage<T> encode() {
    const auto& g = layers();
    const auto rgb = g.template read<std::uint8_t>("input.rgb");
    const auto depth = g.template read<float>("input.depth");
    const Index S = model().preprocessor().stored_size;
    EncodedImage<T> image = model().make_encoded_image();
    EXPECT_EQ(model().encode(rgb.data(), depth.data(), S, S, image), Status::kOk);
    return image;
  }
};

using Scalars = ::testing::Types<float, double>;
TYPED_TEST_SUITE(ModelParity, Scalars);

TYPED_TEST(ModelParity, SelfTestPassesAtLoad) {
  const SelfTestResult result = self_test(this->model());
  EXPECT_TRUE(result.retrieved_match);
  std::printf("  self-test max abs error %.3e (tolerance %.1e)\n", result.max_abs_error, result.tolerance);
  if (sizeof(TypeParam) == 4) {
    EXPECT_LE(result.max_abs_error, result.tolerance);
  }
}

TYPED_TEST(ModelParity, EncoderFeatureMap) {
  const auto image = this->encode();
  const auto& entry = this->layers().tensor("layer.dec.last_upsample");
  const auto want = to_channels_last(this->layers().template read<double>(entry.name), entry.shape, 0);
  std::vector<TypeParam> got(image.data(), image.data() + want.size());
  expect_close("encoder feature map", got, want);
}

TYPED_TEST(ModelParity, EncodeWritesOnlyTheImageItIsGiven) {
  using T = TypeParam;
  auto& m = this->model();
  const auto first = this->encode();
  const std::vector<T> before(first.data(), first.data() + first.side() * first.side() * first.channels());
  auto rgb = this->layers().template read<std::uint8_t>("input.rgb");
  const auto depth = this->layers().template read<float>("input.depth");
  for (auto& v : rgb) v = static_cast<std::uint8_t>(255 - v);
  const Index S = m.preprocessor().stored_size;
  EncodedImage<T> second = m.make_encoded_image();
  ASSERT_EQ(m.encode(rgb.data(), depth.data(), S, S, second), Status::kOk);
  EXPECT_TRUE(std::equal(before.begin(), before.end(), first.data()));
  EXPECT_FALSE(std::equal(before.begin(), before.end(), second.data()));
  EncodedImage<T> other_shape(m.config().image_size, m.config().feature_dim + 1);
  EXPECT_EQ(m.encode(rgb.data(), depth.data(), S, S, other_shape), Status::kInvalidArgument);
}

TYPED_TEST(ModelParity, SteSamplesAndEpsilon) {
  using T = TypeParam;
  const auto image = this->encode();
  auto& m = this->model();
  const Index states = m.config().motion_length, D = m.config().state_dim, C = m.config().feature_dim;
  const auto motion = this->layers().template read<T>("input.motion");
  const auto steps = this->layers().template read<double>("input.steps");
  const auto want_ste = this->layers().template read<double>("ste");
  const auto want_eps = this->layers().template read<double>("eps");
  std::vector<T> ste(want_ste.size()), eps(want_eps.size());
  for (Index b = 0; b < 2; ++b) {
    m.denoiser()(image.data(), motion.data() + b * states * D, 1, static_cast<int>(steps[static_cast<std::size_t>(b)]),
                 eps.data() + b * states * D);
    m.sample(image, motion.data() + b * states * D, ste.data() + b * states * C);
  }
  expect_close("STE samples", ste, want_ste);
  expect_close("epsilon", eps, want_eps);
}

TYPED_TEST(ModelParity, RetrievalAndRefinement) {
  using T = TypeParam;
  const auto image = this->encode();
  auto& m = this->model();
  const auto& g = this->layers();
  const Index states = m.config().motion_length * m.config().state_dim;
  if (sizeof(T) == 4) {  // the file's index holds float32 features; the double golden has its own
    const auto want = g.template read<double>("e2e.distances");
    std::vector<Index> order(static_cast<std::size_t>(m.index().count));
    std::vector<T> distances(order.size());
    m.retrieve(image, m.index().count, order.data(), distances.data());
    std::vector<T> by_entry(order.size());
    for (std::size_t i = 0; i < order.size(); ++i) by_entry[static_cast<std::size_t>(order[i])] = distances[i];
    expect_close("STE distances", by_entry, want);
    EXPECT_EQ(order[0], static_cast<Index>(g.template read<double>("e2e.retrieved")[0]));
  }
  const Index retrieved = static_cast<Index>(g.template read<double>("e2e.retrieved")[0]);
  const auto motions = g.template read<T>("e2e.index_motions");
  const auto noise = g.template read<T>("e2e.noise");
  std::vector<T> x(motions.begin() + retrieved * states, motions.begin() + (retrieved + 1) * states);
  const int n = std::stoi(g.metadata_value("refine_step"));
  m.refine(image, x.data(), 1, n, Start::kRetrieved, Sampler::kDdpm, 0,
           [&](int j, T* out) { std::copy_n(noise.data() + j * states, states, out); });
  const auto want = g.template read<double>("e2e.output");
  const auto stats = testing::compare(x, want);
  std::printf("  parity %-28s %-6s max_abs %.3e  nmse %.3e\n", "refinement (DDPM)", sizeof(T) == 4 ? "float" : "double",
              stats.max_abs, stats.normalised_mse);
  EXPECT_LE(stats.max_abs, sizeof(T) == 4 ? 1e-3 : 1e-9);
}

}  // namespace
}  // namespace r2diff
