// The predictor's real-time rules: no heap allocation in predict(), bit-identical results for a seed,
// independent of the thread count, and bad input reported as a status (tests on the golden model).
#include <gtest/gtest.h>

#include <Eigen/Dense>
#include <algorithm>
#include <cmath>
#include <cstdlib>
#include <limits>

#include "allocation_counter.hpp"
#include "golden.hpp"
#include "r2diff/predictor.hpp"

namespace r2diff {
namespace {

std::string model_path() { return std::string(R2DIFF_GOLDEN_DIR) + "/model.safetensors"; }
// The same weights under other options (VARIANTS of python/r2diff/model/golden.py): a motion basis of 3 DCT
// terms, the output read as the clean motion or as v, centred images (also with depth clipped at 1.25 m), a
// convolution of kernel 3 over neighbouring states added to the motion tokens (its weights the only new ones), the
// basis with a noise spectrum of (1, 0.4, 0.05), a basis of 4 cubic B-splines, and a refinement that keeps 2 DCT
// terms of its correction to the retrieved motion.
std::string basis_model_path() { return std::string(R2DIFF_GOLDEN_DIR) + "/model_basis.safetensors"; }
std::string sample_model_path() { return std::string(R2DIFF_GOLDEN_DIR) + "/model_sample.safetensors"; }
std::string v_model_path() { return std::string(R2DIFF_GOLDEN_DIR) + "/model_v.safetensors"; }
std::string centred_model_path() { return std::string(R2DIFF_GOLDEN_DIR) + "/model_centred.safetensors"; }
std::string depth_clip_model_path() { return std::string(R2DIFF_GOLDEN_DIR) + "/model_depth_clip.safetensors"; }
std::string conv_model_path() { return std::string(R2DIFF_GOLDEN_DIR) + "/model_conv.safetensors"; }
std::string spectrum_model_path() { return std::string(R2DIFF_GOLDEN_DIR) + "/model_spectrum.safetensors"; }
std::string bspline_model_path() { return std::string(R2DIFF_GOLDEN_DIR) + "/model_bspline.safetensors"; }
std::string correction_model_path() { return std::string(R2DIFF_GOLDEN_DIR) + "/model_correction.safetensors"; }
// model.safetensors' weights read by an RGB-only model: the stem's colour weights, no depth.
std::string rgb_model_path() { return std::string(R2DIFF_GOLDEN_DIR) + "/model_rgb.safetensors"; }
// model.safetensors' weights under the feature-map-mean retrieval rule: the mean of 3 entries' motions, by
// feature maps pooled over 4 x 4 windows.
std::string mean_model_path() { return std::string(R2DIFF_GOLDEN_DIR) + "/model_mean.safetensors"; }
// model_depth_clip.safetensors' network (centred images, depth clipped at 1.25 m) under the pixels-mean rule: the
// mean of 3 entries' motions, by pixels pooled over 2 x 2 windows and standardised per cell.
std::string pixels_model_path() { return std::string(R2DIFF_GOLDEN_DIR) + "/model_pixels.safetensors"; }

PredictorOptions options(int threads, std::uint64_t seed, Sampler sampler = Sampler::kDdpm, Index top_k = 1) {
  PredictorOptions o;
  o.threads = threads;
  o.seed = seed;
  o.sampler = sampler;
  o.ddim_steps = 3;
  o.top_k = top_k;
  return o;
}

std::vector<float> predict_once(Predictor<float>& predictor) {
  const auto& in = testing::golden_scene();
  const auto& out = predictor.predict(in.rgb.data(), in.depth.data(), in.size, in.size);
  EXPECT_EQ(out.status, Status::kOk) << to_string(out.status);
  return out.normalised;
}

TEST(Predictor, AllocationCounterSeesAllocations) {
  allocations = 0;
  counting = true;
  std::vector<float> grown(1000);
  counting = false;
  EXPECT_GE(allocations.load(), 1);
}

TEST(Predictor, PredictAllocatesNothingAfterTheFirstCall) {
  for (const auto& path : {model_path(), basis_model_path(), sample_model_path(), v_model_path(), centred_model_path(),
                           depth_clip_model_path(), conv_model_path(), spectrum_model_path(), bspline_model_path(),
                           correction_model_path(), mean_model_path(), pixels_model_path(), rgb_model_path()}) {
  for (const int threads : {1, 2}) {
    for (const Sampler sampler : {Sampler::kDdpm, Sampler::kDdim}) {
      const bool averages = path == mean_model_path() || path == pixels_model_path();
      Predictor<float> predictor(path, options(threads, 7, sampler, averages ? 1 : 3));
      const auto& in = testing::golden_scene();
      predictor.predict(in.rgb.data(), in.depth.data(), in.size, in.size);  // warm-up
      allocations = 0;
      counting = true;
      Status status = Status::kOk;
      for (int i = 0; i < 3; ++i)
        status = predictor.predict(in.rgb.data(), in.depth.data(), in.size, in.size).status;
      counting = false;
      EXPECT_EQ(status, Status::kOk);
      EXPECT_EQ(allocations.load(), 0) << path << ", " << threads << " threads";
    }
  }
  }
}

// Each prediction type's file, the one on centred images and the one with a motion convolution load with
// their self-tests (their DDPM refinement equals PyTorch's to 1e-4) and read the same weights differently:
// different motions from one seed.
TEST(Predictor, VariantsPassTheirSelfTestsAndDiffer) {
  std::vector<std::vector<float>> motions;
  for (const auto& path : {model_path(), sample_model_path(), v_model_path(), centred_model_path(),
                           depth_clip_model_path(), conv_model_path(), rgb_model_path()}) {
    Predictor<float> predictor(path, options(1, 4));
    motions.push_back(predict_once(predictor));
    for (const float v : motions.back()) ASSERT_TRUE(std::isfinite(v)) << path;
  }
  for (std::size_t i = 0; i < motions.size(); ++i)
    for (std::size_t j = i + 1; j < motions.size(); ++j) EXPECT_NE(motions[i], motions[j]) << i << " vs " << j;
}

// Largest |DCT-II coefficient| of order k over the 10 dimensions of candidate c (unnormalised cosines).
double dct_coefficient(const std::vector<float>& motions, Index states, std::size_t c, Index k) {
  double largest = 0;
  for (Index d = 0; d < 10; ++d) {
    double sum = 0;
    for (Index t = 0; t < states; ++t)
      sum += std::cos(std::acos(-1.0) * (double(t) + 0.5) * double(k) / double(states)) *
             motions[c * static_cast<std::size_t>(states * 10) + static_cast<std::size_t>(t * 10 + d)];
    largest = std::max(largest, std::abs(sum));
  }
  return largest;
}

// Loading runs the file's self-test: the engine's refinement within the basis equals PyTorch's to 1e-4.
// Every refined motion lies in the span of the first 3 DCT-II vectors: its coefficients of order 3 and
// above vanish, in DDPM, DDIM and random-start mode.
TEST(Predictor, MotionBasisKeepsEveryMotionInTheSpan) {
  for (const Start start : {Start::kRetrieved, Start::kRandom}) {
    for (const Sampler sampler : {Sampler::kDdpm, Sampler::kDdim}) {
      PredictorOptions o = options(1, 11, sampler, start == Start::kRandom ? 1 : 2);
      o.start = start;
      Predictor<float> predictor(basis_model_path(), o);
      ASSERT_EQ(predictor.model().config().motion_basis, 3);
      const auto motion = predict_once(predictor);
      const Index T_ = predictor.model().config().motion_length;
      for (std::size_t c = 0; c < static_cast<std::size_t>(o.top_k); ++c) {
        EXPECT_GT(dct_coefficient(motion, T_, c, 1), 1e-2);
        for (Index k = 3; k < T_; ++k) EXPECT_LT(dct_coefficient(motion, T_, c, k), 1e-5) << "order " << k;
      }
    }
  }
  // The plain file's motions have components outside that span: the basis is what removes them.
  Predictor<float> plain(model_path(), options(1, 11));
  EXPECT_GT(dct_coefficient(predict_once(plain), plain.model().config().motion_length, 0, 4), 1e-3);
}

// Largest distance over the 10 dimensions of candidate c from its least-squares cubic in the state time.
double distance_from_cubic(const std::vector<float>& motions, Index states, std::size_t c) {
  Eigen::MatrixXd a(states, 4);
  Eigen::MatrixXd m(states, 10);
  for (Index t = 0; t < states; ++t) {
    for (Index p = 0; p < 4; ++p) a(t, p) = std::pow((double(t) + 0.5) / double(states), double(p));
    for (Index d = 0; d < 10; ++d) m(t, d) = motions[c * static_cast<std::size_t>(states * 10) + static_cast<std::size_t>(t * 10 + d)];
  }
  return (m - a * a.colPivHouseholderQr().solve(m)).cwiseAbs().maxCoeff();
}

// The B-spline file loads with its self-test (the engine's refinement within the basis equals PyTorch's to 1e-4).
// Its 4 splines span the cubic polynomials, so every refined motion is a cubic in time, in DDPM, DDIM and
// random-start mode; the plain file's motions are not.
TEST(Predictor, BsplineBasisKeepsEveryMotionCubic) {
  for (const Start start : {Start::kRetrieved, Start::kRandom}) {
    for (const Sampler sampler : {Sampler::kDdpm, Sampler::kDdim}) {
      PredictorOptions o = options(1, 17, sampler, start == Start::kRandom ? 1 : 2);
      o.start = start;
      Predictor<float> predictor(bspline_model_path(), o);
      ASSERT_EQ(predictor.model().config().motion_basis_kind, MotionBasisKind::kBspline);
      const auto motion = predict_once(predictor);
      for (std::size_t c = 0; c < static_cast<std::size_t>(o.top_k); ++c)
        EXPECT_LT(distance_from_cubic(motion, predictor.model().config().motion_length, c), 1e-5);
    }
  }
  Predictor<float> plain(model_path(), options(1, 17));
  EXPECT_GT(distance_from_cubic(predict_once(plain), plain.model().config().motion_length, 0), 1e-3);
}

// The correction file loads with its self-test (its refinement, correction kept to 2 DCT terms, equals PyTorch's to
// 1e-4). Each refined candidate differs from the motion it started from only in DCT terms 0 and 1, and there by
// as much as the plain file's refinement moves them; the plain file's refinement changes the faster terms too.
TEST(Predictor, CorrectionTermsKeepTheStartAboveThem) {
  for (const Sampler sampler : {Sampler::kDdpm, Sampler::kDdim}) {
    const PredictorOptions o = options(1, 19, sampler, 2);
    Predictor<float> kept(correction_model_path(), o), plain(model_path(), o);
    ASSERT_EQ(kept.model().config().correction_terms, 2);
    const auto& in = testing::golden_scene();
    const auto& k = kept.predict(in.rgb.data(), in.depth.data(), in.size, in.size);
    const auto& p = plain.predict(in.rgb.data(), in.depth.data(), in.size, in.size);
    ASSERT_EQ(k.status, Status::kOk);
    ASSERT_EQ(p.status, Status::kOk);
    ASSERT_EQ(k.start, p.start);  // same weights and retrieval
    const Index T_ = kept.model().config().motion_length;
    std::vector<float> kept_change(k.normalised.size()), plain_change(p.normalised.size());
    for (std::size_t i = 0; i < kept_change.size(); ++i) {
      kept_change[i] = k.normalised[i] - k.start[i];
      plain_change[i] = p.normalised[i] - p.start[i];
    }
    for (std::size_t c = 0; c < 2; ++c) {
      for (Index order = 0; order < 2; ++order)
        EXPECT_NEAR(dct_coefficient(kept_change, T_, c, order), dct_coefficient(plain_change, T_, c, order), 1e-5);
      for (Index order = 2; order < T_; ++order) {
        EXPECT_LT(dct_coefficient(kept_change, T_, c, order), 1e-5) << "order " << order;
        EXPECT_GT(dct_coefficient(plain_change, T_, c, order), 1e-3) << "order " << order;
      }
    }
  }
}

// The noise spectrum's file loads with its self-test (its DDPM refinement from shaped noise equals PyTorch's to
// 1e-4). From the same seed its motions differ from the flat basis file's (same weights, noise shaped) and stay
// in the span; 1 and 2 threads agree bit for bit.
TEST(Predictor, NoiseSpectrumShapesTheNoiseOfEveryStep) {
  for (const Start start : {Start::kRetrieved, Start::kRandom}) {
    PredictorOptions o = options(1, 13);
    o.start = start;
    Predictor<float> flat(basis_model_path(), o), shaped(spectrum_model_path(), o);
    ASSERT_EQ(shaped.model().config().noise_spectrum, (std::vector<double>{1.0, 0.4, 0.05}));
    const auto flat_motion = predict_once(flat), shaped_motion = predict_once(shaped);
    EXPECT_NE(flat_motion, shaped_motion);
    const Index T_ = shaped.model().config().motion_length;
    for (Index k = 3; k < T_; ++k) EXPECT_LT(dct_coefficient(shaped_motion, T_, 0, k), 1e-5) << "order " << k;
    o.threads = 2;
    Predictor<float> two(spectrum_model_path(), o);
    EXPECT_EQ(predict_once(two), shaped_motion);
  }
}

TEST(Predictor, SameSeedGivesBitIdenticalMotions) {
  Predictor<float> predictor(model_path(), options(1, 42));
  const auto first = predict_once(predictor);
  const auto second = predict_once(predictor);
  EXPECT_EQ(first, second);
  Predictor<float> other_seed(model_path(), options(1, 43));
  EXPECT_NE(first, predict_once(other_seed));
}

// Threads split GEMM columns or rows and softmax/GELU rows: each value is computed by the same
// instructions in the same order whatever the count, so the thread count changes nothing.
TEST(Predictor, ThreadCountDoesNotChangeTheMotion) {
  for (const Sampler sampler : {Sampler::kDdpm, Sampler::kDdim}) {
    Predictor<float> one(model_path(), options(1, 5, sampler, 2));
    Predictor<float> two(model_path(), options(2, 5, sampler, 2));
    EXPECT_EQ(predict_once(one), predict_once(two));
  }
}

TEST(Predictor, RetrievesTheSelfTestEntryAndReportsWorldPoses) {
  Predictor<float> predictor(model_path(), options(1, 0, Sampler::kDdpm, 3));
  const auto& in = testing::golden_scene();
  const auto& out = predictor.predict(in.rgb.data(), in.depth.data(), in.size, in.size);
  ASSERT_EQ(out.status, Status::kOk);
  const auto& g = testing::golden_file("layers_f32.safetensors");
  EXPECT_EQ(out.retrieved[0], static_cast<Index>(g.read<double>("e2e.retrieved")[0]));
  EXPECT_LE(out.distances[0], out.distances[1]);
  EXPECT_LE(out.distances[1], out.distances[2]);
  const Camera& camera = predictor.model().camera();
  for (Index s = 0; s < out.candidates * out.states; ++s) {
    const Eigen::Vector3d p(out.position[s * 3], out.position[s * 3 + 1], out.position[s * 3 + 2]);
    const Eigen::Vector3d uvz = camera.project(p);
    for (int i = 0; i < 3; ++i) EXPECT_NEAR(uvz[i], out.motion[s * 10 + i], 1e-9);
    const double norm = std::hypot(std::hypot(out.quaternion[s * 4], out.quaternion[s * 4 + 1]),
                                   std::hypot(out.quaternion[s * 4 + 2], out.quaternion[s * 4 + 3]));
    EXPECT_NEAR(norm, 1.0, 1e-12);
  }
}

// Each motion spans its retrieved entry's demonstration length (retrieval.durations, read here from the file
// itself); a random start takes the index's upper median; a file without the section, one waypoint a step.
TEST(Predictor, ReportsTheDurationOfTheRetrievedEntry) {
  Predictor<float> predictor(model_path(), options(1, 0, Sampler::kDdpm, 3));
  EXPECT_EQ(predictor.model().timing().point(), MotionPoint::kMocap);
  const auto& in = testing::golden_scene();
  const auto& out = predictor.predict(in.rgb.data(), in.depth.data(), in.size, in.size);
  ASSERT_EQ(out.status, Status::kOk);
  const SafetensorsFile file(model_path());
  const auto durations = file.read<double>("retrieval.durations", {predictor.model().index().count});
  ASSERT_EQ(out.duration.size(), 3u);
  for (Index c = 0; c < 3; ++c) EXPECT_EQ(out.duration[c], durations[out.retrieved[c]]);
  std::vector<double> sorted(durations.begin(), durations.end());
  std::sort(sorted.begin(), sorted.end());
  PredictorOptions o = options(1, 3);
  o.start = Start::kRandom;
  Predictor<float> random(model_path(), o);
  EXPECT_EQ(random.predict(in.rgb.data(), in.depth.data(), in.size, in.size).duration[0], sorted[sorted.size() / 2]);
  Predictor<float> old(sample_model_path(), options(1, 0));
  EXPECT_EQ(old.model().timing().point(), MotionPoint::kHand);
  EXPECT_EQ(old.predict(in.rgb.data(), in.depth.data(), in.size, in.size).duration[0],
            double(old.model().config().motion_length - 1));
}

// A mean rule's 3 neighbours against a reference: the stored codes (J x n, read independently) ranked by their mean
// squared difference to the query code computed by the test; they must be those PyTorch recorded at export
// (selftest.neighbours; the golden scene is the self-test image), with the reference's distances, and the start
// the mean of their motions.
void expect_the_nearest_by_mean_squared_difference(const Model<float>& model, const Prediction<float>& out,
                                                   const SafetensorsFile& file, const Buffer<double>& codes,
                                                   const std::vector<double>& query) {
  const std::size_t n = query.size(), J = codes.size() / n;
  std::vector<std::pair<double, Index>> ranked;
  for (std::size_t j = 0; j < J; ++j) {
    double sum = 0;
    for (std::size_t i = 0; i < n; ++i) sum += std::pow(codes[j * n + i] - query[i], 2);
    ranked.emplace_back(sum / double(n), static_cast<Index>(j));
  }
  std::sort(ranked.begin(), ranked.end());
  const auto meta = nlohmann::json::parse(file.metadata_value("selftest"));
  ASSERT_EQ(out.neighbours.size(), 3u);
  for (std::size_t c = 0; c < 3; ++c) {
    EXPECT_EQ(out.neighbours[c], ranked[c].second);
    EXPECT_NEAR(out.neighbour_distances[c], ranked[c].first, 1e-5 * ranked[c].first);
    EXPECT_EQ(out.neighbours[c], meta["neighbours"][c].get<Index>());
  }
  EXPECT_EQ(out.retrieved[0], out.neighbours[0]);
  for (Index i = 0; i < model.config().motion_length * 10; ++i)
    EXPECT_NEAR(out.start[i], (model.index().motion(out.neighbours[0])[i] + model.index().motion(out.neighbours[1])[i] +
                               model.index().motion(out.neighbours[2])[i]) / 3,
                1e-6);
}

// The feature-map-mean start, against the file's own data read independently: each stored pooled map's mean
// squared difference to the encoded map pooled here by a plain loop ranks the neighbours; the start is their
// mean motion, the duration their mean length, and the neighbours are those PyTorch recorded at export
// (selftest.neighbours; the golden scene is the self-test image). Loading ran the self-test: the refined mean
// equals PyTorch's to 1e-4.
TEST(Predictor, FeatureMapMeanStartsFromTheMeanOfTheNearestPooledMaps) {
  PredictorOptions o = options(2, 5);
  o.start_step = 0;
  Predictor<float> predictor(mean_model_path(), o);
  Model<float>& model = predictor.model();
  ASSERT_EQ(model.retrieval_rule(), RetrievalRule::kFeatureMapMean);
  ASSERT_EQ(model.neighbours(), 3);
  const auto& in = testing::golden_scene();
  const auto& out = predictor.predict(in.rgb.data(), in.depth.data(), in.size, in.size);
  ASSERT_EQ(out.status, Status::kOk);
  EncodedImage<float> image = model.make_encoded_image();  // the same image, encoded again for the reference
  ASSERT_EQ(model.encode(in.rgb.data(), in.depth.data(), in.size, in.size, image), Status::kOk);

  const SafetensorsFile file(mean_model_path());
  const Index J = model.index().count, S = model.config().image_size, C = model.config().feature_dim, pool = 4,
              P = S / pool;
  const auto maps = file.read<double>("retrieval.pooled_maps", {J, P, P, C});
  std::vector<double> query(static_cast<std::size_t>(P * P * C), 0.0);
  for (Index y = 0; y < S; ++y)
    for (Index x = 0; x < S; ++x)
      for (Index c = 0; c < C; ++c)
        query[static_cast<std::size_t>(((y / pool) * P + x / pool) * C + c)] +=
            image.data()[(y * S + x) * C + c] / double(pool * pool);
  expect_the_nearest_by_mean_squared_difference(model, out, file, maps, query);
  const auto durations = file.read<double>("retrieval.durations", {J});
  double duration = 0;
  for (Index c = 0; c < 3; ++c) duration += durations[out.neighbours[c]] / 3;
  EXPECT_NEAR(out.duration[0], duration, 1e-12);
  EXPECT_EQ(out.normalised, out.start);  // n = 0 executes the start

  o.top_k = 2;  // one start: there is no second candidate
  EXPECT_THROW(Predictor<float>(mean_model_path(), o), Error);
  // A file under the STE rule neither reports neighbours nor holds pooled maps.
  Predictor<float> ste(model_path(), options(1, 5));
  EXPECT_EQ(ste.model().retrieval_rule(), RetrievalRule::kSte);
  EXPECT_TRUE(ste.predict(in.rgb.data(), in.depth.data(), in.size, in.size).neighbours.empty());
}

// The pixels-mean start, against a reference built here from the raw scene: RGB / 255 and depth averaged over the
// stored 2 x 2 blocks, depth clipped at the config's 1.25 m (before the centring the network applies), averaged
// over 2 x 2 cells, each cell standardised by the file's mean and standard deviation; the stored codes' mean
// squared differences rank the neighbours, which must be those PyTorch recorded at export (selftest.neighbours).
TEST(Predictor, PixelsMeanStartsFromTheMeanOfTheNearestStandardisedPixels) {
  PredictorOptions o = options(2, 5);
  o.start_step = 0;
  Predictor<float> predictor(pixels_model_path(), o);
  Model<float>& model = predictor.model();
  ASSERT_EQ(model.retrieval_rule(), RetrievalRule::kPixelsMean);
  ASSERT_TRUE(model.averages());
  ASSERT_EQ(model.neighbours(), 3);
  ASSERT_GT(model.config().depth_clip, 0.0);
  ASSERT_TRUE(model.config().center_image);
  const auto& in = testing::golden_scene();
  const auto& out = predictor.predict(in.rgb.data(), in.depth.data(), in.size, in.size);
  ASSERT_EQ(out.status, Status::kOk);

  const SafetensorsFile file(pixels_model_path());
  const Index J = model.index().count, S = model.config().image_size, f = in.size / S, pool = 2, P = S / pool, C = 4,
              n = P * P * C;
  const auto codes = file.read<double>("retrieval.pixel_codes", {J, P, P, C});
  const auto mean = file.read<double>("retrieval.pixel_mean", {P, P, C});
  const auto std_dev = file.read<double>("retrieval.pixel_std", {P, P, C});
  std::vector<double> query(static_cast<std::size_t>(n), 0.0);
  for (Index y = 0; y < S; ++y)
    for (Index x = 0; x < S; ++x) {
      double pixel[4] = {0, 0, 0, 0};
      for (Index dy = 0; dy < f; ++dy)
        for (Index dx = 0; dx < f; ++dx) {
          const Index p = (y * f + dy) * in.size + x * f + dx;
          for (Index c = 0; c < 3; ++c) pixel[c] += in.rgb[static_cast<std::size_t>(p * 3 + c)] / 255.0 / double(f * f);
          pixel[3] += in.depth[static_cast<std::size_t>(p)] / double(f * f);
        }
      pixel[3] = std::min(pixel[3], model.config().depth_clip);
      for (Index c = 0; c < C; ++c) query[static_cast<std::size_t>(((y / pool) * P + x / pool) * C + c)] += pixel[c] / double(pool * pool);
    }
  for (Index i = 0; i < n; ++i) query[static_cast<std::size_t>(i)] = (query[static_cast<std::size_t>(i)] - mean[i]) / std_dev[i];
  expect_the_nearest_by_mean_squared_difference(model, out, file, codes, query);
  EXPECT_EQ(out.normalised, out.start);
  o.top_k = 2;
  EXPECT_THROW(Predictor<float>(pixels_model_path(), o), Error);
  // An image encoded by a model without the pixel rule has no code: this model refuses it.
  Predictor<float> ste(model_path(), options(1, 5));
  EncodedImage<float> other = ste.model().make_encoded_image();
  EXPECT_FALSE(model.fits(other));
  EXPECT_EQ(model.encode(in.rgb.data(), in.depth.data(), in.size, in.size, other), Status::kInvalidArgument);
}

TEST(Predictor, RandomStartAndDdimRun) {
  PredictorOptions o = options(1, 3, Sampler::kDdim);
  o.start = Start::kRandom;
  Predictor<float> predictor(model_path(), o);
  const auto motion = predict_once(predictor);
  for (const float v : motion) EXPECT_TRUE(std::isfinite(v));
}

// n = 0 (the paper's n = 0 column) executes the retrieved motions unrefined.
TEST(Predictor, StartStepZeroReturnsTheRetrievedMotions) {
  PredictorOptions o = options(1, 9, Sampler::kDdpm, 2);
  o.start_step = 0;
  Predictor<float> predictor(model_path(), o);
  const auto& in = testing::golden_scene();
  const auto& out = predictor.predict(in.rgb.data(), in.depth.data(), in.size, in.size);
  ASSERT_EQ(out.status, Status::kOk);
  EXPECT_EQ(out.normalised, out.start);
  o.sampler = Sampler::kDdim;  // DDIM needs 1 <= S <= n
  EXPECT_THROW(Predictor<float>(model_path(), o), Error);
}

TEST(Predictor, BadInputIsAStatus) {
  Predictor<float> predictor(model_path(), options(1, 0));
  testing::GoldenScene in = testing::golden_scene();
  EXPECT_EQ(predictor.predict(in.rgb.data(), in.depth.data(), in.size - 1, in.size).status, Status::kWrongImageSize);
  EXPECT_EQ(predictor.predict(nullptr, in.depth.data(), in.size, in.size).status, Status::kInvalidArgument);
  in.depth[17] = std::numeric_limits<float>::quiet_NaN();
  EXPECT_EQ(predictor.predict(in.rgb.data(), in.depth.data(), in.size, in.size).status, Status::kNonFinitePixel);
  in.depth[17] = -0.5f;
  EXPECT_EQ(predictor.predict(in.rgb.data(), in.depth.data(), in.size, in.size).status, Status::kDepthOutOfRange);
}

// The RGB-only file loads with its self-test (PyTorch's refinement from the colour image alone, to 1e-4) and
// reads no depth: the image alone, or with any depth at all (NaN too), gives the same motion. An RGB-D model
// asked without depth refuses.
TEST(Predictor, RgbOnlyModelReadsNoDepth) {
  Predictor<float> rgb_only(rgb_model_path(), options(1, 4));
  EXPECT_FALSE(rgb_only.model().preprocessor().reads_depth());
  testing::GoldenScene in = testing::golden_scene();
  const std::vector<float> alone = rgb_only.predict(in.rgb.data(), in.size, in.size).normalised;
  EXPECT_EQ(rgb_only.predict(in.rgb.data(), in.size, in.size).status, Status::kOk);
  std::fill(in.depth.begin(), in.depth.end(), std::numeric_limits<float>::quiet_NaN());
  const auto& with_depth = rgb_only.predict(in.rgb.data(), in.depth.data(), in.size, in.size);
  EXPECT_EQ(with_depth.status, Status::kOk);
  EXPECT_EQ(with_depth.normalised, alone);
  Predictor<float> rgbd(model_path(), options(1, 4));
  EXPECT_TRUE(rgbd.model().preprocessor().reads_depth());
  EXPECT_EQ(rgbd.predict(in.rgb.data(), in.size, in.size).status, Status::kInvalidArgument);
}

TEST(Predictor, InvalidOptionsThrowAtConstruction) {
  PredictorOptions o = options(1, 0);
  o.top_k = 1000;
  EXPECT_THROW(Predictor<float>(model_path(), o), Error);
  // Checked before any buffer is sized by it: a named error, not std::bad_alloc.
  o.top_k = 1'000'000'000;
  try {
    Predictor<float> predictor(model_path(), o);
    ADD_FAILURE() << "top_k 1e9 was accepted";
  } catch (const Error& e) {
    EXPECT_NE(std::string(e.what()).find("outside 1..J"), std::string::npos) << e.what();
  }
  o = options(0, 0);
  EXPECT_THROW(Predictor<float>(model_path(), o), Error);
  o = options(1, 0, Sampler::kDdim);
  o.ddim_steps = 100000;
  EXPECT_THROW(Predictor<float>(model_path(), o), Error);
}

}  // namespace
}  // namespace r2diff
