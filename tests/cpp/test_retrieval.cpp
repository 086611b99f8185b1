// STE retrieval: the block-parallel search is bit-identical for any thread and block count and equals a
// brute-force reference; float16 storage moves each distance by no more than its rounding bound and keeps
// the float32 top-1 wherever the gap between the two best exceeds that bound.
#include <gtest/gtest.h>

#include <algorithm>
#include <cmath>
#include <cstring>
#include <fstream>
#include <iterator>
#include <limits>
#include <numeric>
#include <random>
#include <vector>

#include "r2diff/model.hpp"

namespace r2diff {
namespace {

struct Results {
  std::vector<Index> indices;
  std::vector<float> distances;
};

struct Synthetic {
  static constexpr Index J = 1000, T = 20, C = 16, map_size = 16;
  std::vector<float> motions, features, map;
  SteEncoding<float> sampler;

  Synthetic() {
    std::mt19937 gen(11);
    std::uniform_real_distribution<float> uniform(-1.f, 1.f);
    motions.resize(J * T * 10);
    features.resize(J * T * C);
    map.resize(map_size * map_size * C);
    for (auto* v : {&motions, &features, &map})
      for (auto& x : *v) x = uniform(gen);
    // Entries 700 and 300 duplicate entry 5: three equal distances, which must come out as 5, 300, 700.
    for (const Index copy : {Index{300}, Index{700}}) {
      std::copy_n(&motions[5 * T * 10], T * 10, &motions[copy * T * 10]);
      std::copy_n(&features[5 * T * C], T * C, &features[copy * T * C]);
    }
    sampler.map_size = map_size;
    sampler.channels = C;
  }

  // Query features equal to entry 5's along its motion put it (and its copies) first.
  void plant_query() {
    std::vector<float> sample(T * C);
    sampler(map.data(), &motions[5 * T * 10], T, 10, sample.data());
    std::copy(sample.begin(), sample.end(), &features[5 * T * C]);
    for (const Index copy : {Index{300}, Index{700}}) std::copy(sample.begin(), sample.end(), &features[copy * T * C]);
  }

  Results search(const RetrievalIndex<float>& index, Index k, int threads, Index blocks) const {
    ThreadPool pool(threads);
    ThreadPool::Scope scope(&pool);
    auto workspace = index.workspace(blocks);
    Results r{std::vector<Index>(k), std::vector<float>(k)};
    index.search(sampler, map.data(), k, r.indices.data(), r.distances.data(), workspace);
    return r;
  }
};

TEST(Retrieval, ThreadAndBlockCountsGiveBitIdenticalResults) {
  Synthetic s;
  s.plant_query();
  const auto index = RetrievalIndex<float>::from_arrays(s.motions.data(), s.features.data(), s.J, s.T, s.C);
  for (const Index k : {Index{5}, Synthetic::J}) {
    const Results reference = s.search(index, k, 1, 1);
    for (const int threads : {1, 2, 3})
      for (const Index blocks : {Index{1}, Index{2}, Index{3}, Index{7}}) {
        const Results r = s.search(index, k, threads, blocks);
        EXPECT_EQ(r.indices, reference.indices) << threads << " threads, " << blocks << " blocks, k " << k;
        EXPECT_EQ(r.distances, reference.distances) << threads << " threads, " << blocks << " blocks, k " << k;
      }
  }
}

TEST(Retrieval, EqualsABruteForceReferenceWithTiesToTheLowerIndex) {
  Synthetic s;
  s.plant_query();
  const auto index = RetrievalIndex<float>::from_arrays(s.motions.data(), s.features.data(), s.J, s.T, s.C);
  std::vector<double> exact(s.J);
  std::vector<float> sample(s.T * s.C);
  for (Index j = 0; j < s.J; ++j) {
    s.sampler(s.map.data(), &s.motions[j * s.T * 10], s.T, 10, sample.data());
    double sum = 0;
    for (Index i = 0; i < s.T * s.C; ++i) sum += std::pow(double(s.features[j * s.T * s.C + i]) - sample[i], 2);
    exact[j] = std::sqrt(sum);
  }
  std::vector<Index> order(s.J);
  std::iota(order.begin(), order.end(), Index{0});
  std::stable_sort(order.begin(), order.end(), [&](Index a, Index b) { return exact[a] < exact[b]; });
  const Results r = s.search(index, 8, 2, 2);
  EXPECT_EQ(std::vector<Index>(r.indices.begin(), r.indices.begin() + 3), (std::vector<Index>{5, 300, 700}));
  EXPECT_EQ(r.distances[0], 0.f);
  for (Index i = 0; i < 8; ++i) {
    EXPECT_EQ(r.indices[i], order[i]);
    EXPECT_NEAR(r.distances[i], exact[order[i]], 1e-5 * (1 + exact[order[i]]));
  }
}

TEST(Retrieval, Float16RejectsFeaturesBeyondTheHalfRange) {
  Synthetic s;
  s.features[123] = 70000.f;
  EXPECT_THROW(RetrievalIndex<float>::from_arrays(s.motions.data(), s.features.data(), s.J, s.T, s.C,
                                                  IndexPrecision::kFloat16),
               Error);
  EXPECT_NO_THROW(RetrievalIndex<float>::from_arrays(s.motions.data(), s.features.data(), s.J, s.T, s.C));
}

// Rounding each stored value to half moves it by at most 2^-11 |f| (normal) or 2^-25 (subnormal), so by the
// triangle inequality the distance moves by at most 2^-11 ||f_j|| + 2^-25 sqrt(n); n 2^-24 d covers the
// float32 sums on both sides.
TEST(Retrieval, Float16DistancesStayWithinTheRoundingBoundAndKeepASeparatedTop1) {
  const std::string path = std::string(R2DIFF_GOLDEN_DIR) + "/model.safetensors";
  LoadOptions options;
  options.run_self_test = false;
  Model<float> full(path, options);
  options.index_precision = IndexPrecision::kFloat16;
  Model<float> half(path, options);
  ASSERT_EQ(half.index().precision(), IndexPrecision::kFloat16);
  const Index J = full.index().count, n = full.index().states * full.index().channels;
  const auto features = SafetensorsFile(path).read<float>("retrieval.features");
  std::vector<double> norm(J);
  for (Index j = 0; j < J; ++j)
    norm[j] = ConstVectorMap<float>(features.data() + j * n, n).cast<double>().norm();

  const SafetensorsFile golden(std::string(R2DIFF_GOLDEN_DIR) + "/layers_f32.safetensors");
  const auto rgb = golden.read<std::uint8_t>("input.rgb");
  const auto depth = golden.read<float>("input.depth");
  const Index side = golden.tensor("input.depth").shape[0];
  std::mt19937 gen(3);
  int separated = 0, changed = 0;
  EncodedImage<float> encoded32 = full.make_encoded_image(), encoded16 = half.make_encoded_image();
  for (int query = 0; query < 20; ++query) {
    auto image = rgb;  // query 0 is the golden image, the others perturb its colours
    std::uniform_int_distribution<int> shift(-60, 60);
    if (query > 0)
      for (auto& v : image) v = static_cast<std::uint8_t>(std::clamp(int(v) + shift(gen), 0, 255));
    ASSERT_EQ(full.encode(image.data(), depth.data(), side, side, encoded32), Status::kOk);
    ASSERT_EQ(half.encode(image.data(), depth.data(), side, side, encoded16), Status::kOk);
    std::vector<Index> i32(J), i16(J);
    std::vector<float> d32(J), d16(J);
    full.retrieve(encoded32, J, i32.data(), d32.data());
    half.retrieve(encoded16, J, i16.data(), d16.data());
    std::vector<double> by_index32(J), by_index16(J);
    for (Index r = 0; r < J; ++r) {
      by_index32[i32[r]] = d32[r];
      by_index16[i16[r]] = d16[r];
    }
    auto bound = [&](Index j) {
      return std::ldexp(norm[j], -11) + std::ldexp(std::sqrt(double(n)), -25) + double(n) * std::ldexp(by_index32[j], -24);
    };
    for (Index j = 0; j < J; ++j) {
      EXPECT_LE(std::abs(by_index16[j] - by_index32[j]), bound(j)) << "entry " << j << ", query " << query;
      changed += by_index16[j] != by_index32[j];
    }
    if (d32[1] - d32[0] > bound(i32[0]) + bound(i32[1])) {
      ++separated;
      EXPECT_EQ(i16[0], i32[0]) << "query " << query;
    }
  }
  EXPECT_GE(separated, 5) << "too few queries exercise the top-1 guarantee";
  EXPECT_GT(changed, 0) << "float16 storage changed no distance: the features were not rounded";
}

std::string golden_model() { return std::string(R2DIFF_GOLDEN_DIR) + "/model.safetensors"; }

// A copy of the fixture model with one float32 value of `tensor` replaced.
std::string patched_model(const std::string& tensor, std::size_t element, float value) {
  std::ifstream in(golden_model(), std::ios::binary);
  std::vector<char> bytes((std::istreambuf_iterator<char>(in)), std::istreambuf_iterator<char>());
  std::uint64_t header = 0;
  std::memcpy(&header, bytes.data(), 8);  // little-endian, as on every machine the engine runs on
  const std::size_t at = 8 + header + SafetensorsFile(golden_model()).tensor(tensor).begin + element * 4;
  std::memcpy(bytes.data() + at, &value, 4);
  const std::string path = ::testing::TempDir() + "patched_" + tensor + ".safetensors";
  std::ofstream(path, std::ios::binary).write(bytes.data(), static_cast<std::streamsize>(bytes.size()));
  return path;
}

TEST(Retrieval, TheIndexIsReadInPlaceFromTheMapping) {
  const SafetensorsFile file(golden_model());
  const auto& entry = file.tensor("retrieval.features");
  const Index J = entry.shape[0], T = entry.shape[1], C = entry.shape[2];
  EXPECT_EQ(file.view<float>("retrieval.features", {J, T, C}), reinterpret_cast<const float*>(entry.data));
  EXPECT_EQ(file.view<double>("retrieval.features", {J, T, C}), nullptr);  // stored as F32: read() converts
  EXPECT_THROW(file.view<float>("retrieval.features", {J, T, C + 1}), Error);
  const auto in_place = RetrievalIndex<float>::load(file, J, T, C);
  const auto copied = RetrievalIndex<float>::load(file, J, T, C, IndexPrecision::kScalar, false);
  const auto motions = file.read<float>("retrieval.motions");
  EXPECT_EQ(in_place.motion(0), reinterpret_cast<const float*>(file.tensor("retrieval.motions").data));
  EXPECT_NE(copied.motion(0), in_place.motion(0));
  EXPECT_TRUE(std::equal(motions.begin(), motions.end(), copied.motion(0)));
}

// The finite-value check of a tensor read in place is the same validation as that of a copied one.
TEST(Retrieval, ANonFiniteIndexValueRefusesToLoadInPlaceOrCopied) {
  struct Case {
    const char* tensor;
    std::size_t element;
    float value;
  };
  for (const Case c : {Case{"retrieval.features", 77, std::numeric_limits<float>::quiet_NaN()},
                       Case{"retrieval.motions", 5, -std::numeric_limits<float>::infinity()}}) {
    const std::string path = patched_model(c.tensor, c.element, c.value);
    for (const bool in_place : {true, false})
      for (const auto precision : {IndexPrecision::kScalar, IndexPrecision::kFloat16}) {
        LoadOptions options;
        options.run_self_test = false;
        options.index_precision = precision;
        options.index_in_place = in_place;
        try {
          Model<float> model(path, options);
          ADD_FAILURE() << c.tensor << " loaded with a non-finite value";
        } catch (const Error& e) {
          EXPECT_NE(std::string(e.what()).find(std::string("tensor '") + c.tensor + "' holds a non-finite value at element " +
                                               std::to_string(c.element)),
                    std::string::npos)
              << e.what();
        }
      }
  }
}

}  // namespace
}  // namespace r2diff
