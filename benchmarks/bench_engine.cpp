// Microbenchmarks of the engine on a model file (R2DIFF_BENCH_MODEL, default build/bench/cpu.safetensors,
// written by benchmarks/make_benchmark_model.py): one denoise step (batch 1 and k), the encoder, STE and
// feature-map retrieval over synthetic indexes of 1e2..1e5 entries, a whole predict (DDIM 10), model load, and a
// large GEMM of the engine's own kernel as its peak. Arguments name the thread count where it matters.
#include <benchmark/benchmark.h>

#include <cstdlib>
#include <memory>
#include <random>
#include <string>
#include <vector>

#include "r2diff/predictor.hpp"

namespace {

// count values drawn uniformly from [-1, 1): the synthetic indexes and feature maps of the retrieval benchmarks.
std::vector<float> uniform_values(r2diff::Index count, std::mt19937& gen) {
  std::uniform_real_distribution<float> uniform(-1.f, 1.f);
  std::vector<float> values(static_cast<std::size_t>(count));
  for (auto& v : values) v = uniform(gen);
  return values;
}

std::string model_path() {
  const char* env = std::getenv("R2DIFF_BENCH_MODEL");
  return env != nullptr ? env : "build/bench/cpu.safetensors";
}

r2diff::Model<float>& model(r2diff::Index max_batch) {
  static std::unique_ptr<r2diff::Model<float>> instance;
  if (!instance || instance->max_batch() < max_batch) {
    r2diff::LoadOptions options;
    options.max_batch = max_batch;
    options.run_self_test = false;
    instance = std::make_unique<r2diff::Model<float>>(model_path(), options);
  }
  return *instance;
}

struct Image {
  std::vector<std::uint8_t> rgb;
  std::vector<float> depth;
  r2diff::Index size = 0;
};

Image image(const r2diff::Model<float>& m) {
  Image im;
  im.size = m.preprocessor().stored_size;
  std::mt19937 gen(1);
  im.rgb.resize(static_cast<std::size_t>(im.size * im.size * 3));
  for (auto& v : im.rgb) v = static_cast<std::uint8_t>(gen() & 255u);
  im.depth.assign(static_cast<std::size_t>(im.size * im.size), 1.2f);
  return im;
}

// Multiply-adds x 2 of one denoiser call on `batch` motions (docs/architecture.md).
double denoise_flops(const r2diff::ModelConfig& c, r2diff::Index batch) {
  const double T = double(c.motion_length), L = double(c.tokens()), d = double(c.feature_dim), ff = double(c.ff_dim);
  const double h = double(c.head_hidden());
  const double layer = L * d * 3 * d + 2 * L * L * d + L * d * d + 2 * L * d * ff;
  const double embed = T * (10 * d + 2 * d * d + 2 * d * d);
  const double heads = T * (4 * (d * h + h * h) + h * 10);
  return 2.0 * double(batch) * (double(c.num_layers) * layer + embed + heads);
}

void BM_DenoiseStep(benchmark::State& state) {
  const r2diff::Index batch = state.range(0);
  auto& m = model(batch);
  r2diff::ThreadPool pool(static_cast<int>(state.range(1)));
  r2diff::ThreadPool::Scope scope(&pool);
  const Image im = image(m);
  auto encoded = m.make_encoded_image();
  m.encode(im.rgb.data(), im.depth.data(), im.size, im.size, encoded);
  const r2diff::Index count = batch * m.config().motion_length * 10;
  std::vector<float> x(static_cast<std::size_t>(count)), eps(x.size());
  for (r2diff::Index b = 0; b < batch; ++b) std::copy_n(m.index().motion(b), count / batch, x.data() + b * count / batch);
  for (auto _ : state) {
    m.denoiser()(encoded.data(), x.data(), batch, m.refine_step(), eps.data());
    benchmark::DoNotOptimize(eps.data());
  }
  state.counters["GFLOP/s"] =
      benchmark::Counter(denoise_flops(m.config(), batch) * 1e-9, benchmark::Counter::kIsIterationInvariantRate);
}
BENCHMARK(BM_DenoiseStep)->ArgNames({"batch", "threads"})->Args({1, 1})->Args({1, 2})->Args({4, 1})->Args({4, 2})
    ->Unit(benchmark::kMillisecond);

void BM_Encoder(benchmark::State& state) {
  auto& m = model(1);
  r2diff::ThreadPool pool(static_cast<int>(state.range(0)));
  r2diff::ThreadPool::Scope scope(&pool);
  const Image im = image(m);
  auto encoded = m.make_encoded_image();
  for (auto _ : state) benchmark::DoNotOptimize(m.encode(im.rgb.data(), im.depth.data(), im.size, im.size, encoded));
}
BENCHMARK(BM_Encoder)->ArgName("threads")->Arg(1)->Arg(2)->Unit(benchmark::kMillisecond);

// A synthetic index of J entries with the model's T and C, searched with the model's feature map layout,
// its features stored in float32 or float16, on 1 or 2 threads.
void BM_SteRetrieval(benchmark::State& state) {
  const auto& c = model(1).config();
  const r2diff::Index J = state.range(0), T = c.motion_length, C = c.feature_dim;
  const auto precision = state.range(1) != 0 ? r2diff::IndexPrecision::kFloat16 : r2diff::IndexPrecision::kScalar;
  const int threads = static_cast<int>(state.range(2));
  std::mt19937 gen(2);
  const auto motions = uniform_values(J * T * 10, gen), features = uniform_values(J * T * C, gen);
  const auto index = r2diff::RetrievalIndex<float>::from_arrays(motions.data(), features.data(), J, T, C, precision);
  auto workspace = index.workspace(threads);
  r2diff::SteEncoding<float> sampler;
  sampler.map_size = c.image_size;
  sampler.channels = C;
  const auto map = uniform_values(c.image_size * c.image_size * C, gen);
  r2diff::ThreadPool pool(threads);
  r2diff::ThreadPool::Scope scope(&pool);
  r2diff::Index best[5];
  float distance[5];
  for (auto _ : state) {
    index.search(sampler, map.data(), 5, best, distance, workspace);
    benchmark::DoNotOptimize(best);
  }
  state.counters["ns/entry"] =
      benchmark::Counter(double(J) * 1e-9, benchmark::Counter::kIsIterationInvariantRate | benchmark::Counter::kInvert);
}
BENCHMARK(BM_SteRetrieval)->ArgNames({"J", "fp16", "threads"})
    ->ArgsProduct({{100, 1000, 10000, 100000}, {0, 1}, {1}})->Args({1000, 0, 2})->Args({1000, 1, 2})
    ->Args({100000, 0, 2})->Args({100000, 1, 2})->Unit(benchmark::kMillisecond);

// The feature-map-mean rule's retrieval over a synthetic index of J pooled maps (8 x 8 cells of the model's C):
// pooling the model's feature map and searching for the 5 nearest, on 1 or 2 threads.
void BM_FeatureMapRetrieval(benchmark::State& state) {
  const auto& c = model(1).config();
  const r2diff::Index J = state.range(0), C = c.feature_dim, P = 8, window = c.image_size / P;
  const int threads = static_cast<int>(state.range(1));
  std::mt19937 gen(3);
  const auto maps = uniform_values(J * P * P * C, gen);
  const auto index = r2diff::FeatureMapIndex<float>::from_arrays(maps.data(), J, P, C, window);
  const auto map = uniform_values(c.image_size * c.image_size * C, gen);
  std::vector<float> pooled(static_cast<std::size_t>(P * P * C)), all(static_cast<std::size_t>(J));
  r2diff::ThreadPool pool(threads);
  r2diff::ThreadPool::Scope scope(&pool);
  r2diff::Index best[5];
  float distance[5];
  for (auto _ : state) {
    index.pool_map(map.data(), pooled.data());
    index.search(pooled.data(), 5, best, distance, all.data());
    benchmark::DoNotOptimize(best);
  }
  state.counters["ns/entry"] =
      benchmark::Counter(double(J) * 1e-9, benchmark::Counter::kIsIterationInvariantRate | benchmark::Counter::kInvert);
}
BENCHMARK(BM_FeatureMapRetrieval)->ArgNames({"J", "threads"})
    ->ArgsProduct({{100, 1000, 10000, 100000}, {1}})->Args({1000, 2})->Args({100000, 2})->Unit(benchmark::kMillisecond);

// The pixels-mean rule's retrieval over a synthetic index of J codes (16 x 16 cells of the 4 input channels): coding
// the model's preprocessed image and searching for the 5 nearest, on 1 or 2 threads.
void BM_PixelsRetrieval(benchmark::State& state) {
  const auto& c = model(1).config();
  const r2diff::Index J = state.range(0), C = c.in_channels, P = 16, window = c.image_size / P;
  const int threads = static_cast<int>(state.range(1));
  std::mt19937 gen(4);
  const auto codes = uniform_values(J * P * P * C, gen), mean = uniform_values(P * P * C, gen);
  std::vector<float> std_dev(static_cast<std::size_t>(P * P * C), 0.5f);
  const auto index = r2diff::PixelIndex<float>::from_arrays(codes.data(), mean.data(), std_dev.data(), J, P, C, window);
  const auto image = uniform_values(c.image_size * c.image_size * C, gen);
  std::vector<float> code(static_cast<std::size_t>(P * P * C)), all(static_cast<std::size_t>(J));
  r2diff::ThreadPool pool(threads);
  r2diff::ThreadPool::Scope scope(&pool);
  r2diff::Index best[5];
  float distance[5];
  for (auto _ : state) {
    index.encode(image.data(), code.data());
    index.search(code.data(), 5, best, distance, all.data());
    benchmark::DoNotOptimize(best);
  }
  state.counters["ns/entry"] =
      benchmark::Counter(double(J) * 1e-9, benchmark::Counter::kIsIterationInvariantRate | benchmark::Counter::kInvert);
}
BENCHMARK(BM_PixelsRetrieval)->ArgNames({"J", "threads"})
    ->ArgsProduct({{100, 1000, 10000, 100000}, {1}})->Args({1000, 2})->Args({100000, 2})->Unit(benchmark::kMillisecond);

void BM_PredictDdim10(benchmark::State& state) {
  r2diff::PredictorOptions o;
  o.threads = static_cast<int>(state.range(0));
  o.sampler = r2diff::Sampler::kDdim;
  o.ddim_steps = 10;
  o.run_self_test = false;
  r2diff::Predictor<float> predictor(model_path(), o);
  const Image im = image(predictor.model());
  for (auto _ : state) {
    const auto& out = predictor.predict(im.rgb.data(), im.depth.data(), im.size, im.size);
    if (out.status != r2diff::Status::kOk) state.SkipWithError(r2diff::to_string(out.status));
    state.counters["encode_ms"] = out.timing.encode_ms;
    state.counters["retrieve_ms"] = out.timing.retrieve_ms;
    state.counters["refine_ms"] = out.timing.refine_ms;
  }
}
BENCHMARK(BM_PredictDdim10)->ArgName("threads")->Arg(1)->Arg(2)->Unit(benchmark::kMillisecond);

void BM_ModelLoad(benchmark::State& state) {
  r2diff::LoadOptions options;
  options.run_self_test = state.range(0) != 0;
  for (auto _ : state) {
    r2diff::Model<float> m(model_path(), options);
    benchmark::DoNotOptimize(m.max_batch());
  }
}
BENCHMARK(BM_ModelLoad)->ArgName("self_test")->Arg(0)->Arg(1)->Unit(benchmark::kMillisecond);

// The engine's GEMM kernel on a large square product: the peak the denoise step is measured against.
void BM_GemmPeak(benchmark::State& state) {
  const r2diff::Index n = state.range(0);
  r2diff::ThreadPool pool(static_cast<int>(state.range(1)));
  r2diff::ThreadPool::Scope scope(&pool);
  std::vector<float> a(static_cast<std::size_t>(n * n), 0.5f), b(a.size(), 0.25f), c(a.size());
  const auto w = r2diff::ops::PackedWeight<float>::from_rows(b.data(), n, n);
  for (auto _ : state) {
    w.multiply(a.data(), n, nullptr, c.data());
    benchmark::DoNotOptimize(c.data());
  }
  state.counters["GFLOP/s"] = benchmark::Counter(2.0 * double(n) * double(n) * double(n) * 1e-9,
                                                 benchmark::Counter::kIsIterationInvariantRate);
}
BENCHMARK(BM_GemmPeak)->ArgNames({"n", "threads"})->Args({512, 1})->Args({512, 2})->Unit(benchmark::kMillisecond);

}  // namespace

BENCHMARK_MAIN();
