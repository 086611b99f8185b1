// Python bindings of the header-only engine: the toolchain calls the same C++ code a controller does.
#include <pybind11/numpy.h>
#include <pybind11/stl.h>
#include <pybind11/pybind11.h>

#include <algorithm>
#include <chrono>
#include <cstdint>
#include <memory>
#include <optional>
#include <string>
#include <vector>

#include "r2diff/frame_resampler.hpp"
#include "r2diff/r2diff.hpp"
#include "r2diff/schedule.hpp"

namespace py = pybind11;

// ---------------------------------------------------------------------------------------------------
// Schedule (include/r2diff/schedule.hpp): the same solver and neighbour statistics as
// python/r2diff/schedule.py, exposed so that tests hold the two equal.
// ---------------------------------------------------------------------------------------------------
namespace schedule_bindings {

using DoubleArray = py::array_t<double, py::array::c_style | py::array::forcecast>;

py::array_t<double> to_array(const std::vector<double>& values) {
  py::array_t<double> out(static_cast<py::ssize_t>(values.size()));
  std::copy(values.begin(), values.end(), out.mutable_data());
  return out;
}

std::vector<double> to_vector(const DoubleArray& values) {
  if (values.ndim() != 1) throw r2diff::Error("schedule: expected a 1-D array, got " + std::to_string(values.ndim()) + "-D");
  return std::vector<double>(values.data(), values.data() + values.size());
}

py::dict ddpm_dict(const r2diff::DdpmSchedule<double>& ddpm) {
  py::dict out;
  out["betas"] = to_array(ddpm.betas());
  out["alpha_bars"] = to_array(ddpm.alpha_bars());
  out["one_minus_alpha_bars"] = to_array(ddpm.one_minus_alpha_bars());
  return out;
}

r2diff::NeighbourStats<double> neighbours(const DoubleArray& motions, int rank, double w_rot, double w_grasp) {
  if (motions.ndim() != 3 || motions.shape(2) != r2diff::kStateDim) {
    throw r2diff::Error("schedule: motions must be (J, T, 10), got " + std::to_string(motions.ndim()) + "-D");
  }
  py::gil_scoped_release release;
  return r2diff::nearest_neighbours(motions.data(), motions.shape(0), motions.shape(1), rank, w_rot, w_grasp);
}

py::dict neighbours_dict(const DoubleArray& motions, int rank, double w_rot, double w_grasp) {
  const auto stats = neighbours(motions, rank, w_rot, w_grasp);
  py::array_t<std::int64_t> neighbour(static_cast<py::ssize_t>(stats.neighbour.size()));
  std::copy(stats.neighbour.begin(), stats.neighbour.end(), neighbour.mutable_data());
  py::dict out;
  out["rank"] = stats.rank;
  out["neighbour"] = neighbour;
  out["distance"] = to_array(stats.distance);
  out["max_weighted"] = to_array(stats.max_weighted);
  out["max_uv"] = to_array(stats.max_uv);
  out["max_z"] = to_array(stats.max_z);
  return out;
}

void bind(py::module_& m) {
  using namespace pybind11::literals;
  m.def("schedule_ddpm", [](const DoubleArray& betas) { return ddpm_dict(r2diff::DdpmSchedule<double>(to_vector(betas))); },
        "betas"_a, "DDPM quantities of betas (length N + 1, betas[0] = 0) as a dict of arrays");
  m.def("schedule_solve_gamma", &r2diff::solve_gamma<double>, "target"_a, "steps"_a, "beta0"_a,
        "gamma >= 0 with prod_{n=1}^{N} (1 - beta0 - gamma n) = target");
  m.def(
      "schedule_tuned",
      [](double target, int steps, double beta0, bool lower_beta0) {
        const auto tuned = r2diff::tuned_schedule(target, steps, beta0, lower_beta0);
        py::dict out = ddpm_dict(tuned.ddpm);
        out["target"] = tuned.target;
        out["beta0_requested"] = tuned.beta0_requested;
        out["beta0"] = tuned.beta0;
        out["gamma"] = tuned.gamma;
        out["beta0_lowered"] = tuned.beta0_lowered;
        return out;
      },
      "target"_a, "steps"_a, "beta0"_a, "lower_beta0"_a = false, "the tuned linear schedule reaching target");
  m.def("schedule_linear_betas", [](int steps, double start, double end) { return to_array(r2diff::linear_betas(steps, start, end)); },
        "steps"_a, "beta_start"_a = 1e-4, "beta_end"_a = 0.02, "betas of the linear schedule (length N + 1)");
  m.def("schedule_cosine_betas", [](int steps, double max_beta) { return to_array(r2diff::cosine_betas(steps, max_beta)); },
        "steps"_a, "max_beta"_a = 0.999, "betas of squaredcos_cap_v2 (length N + 1)");
  m.def("schedule_nearest_neighbours", &neighbours_dict, "motions"_a, "rank"_a = 1, "w_rot"_a = 0.01, "w_grasp"_a = 0.0,
        "rank-k nearest other motion of each normalised (J, T, 10) motion and the per-motion maxima");
  m.def(
      "schedule_target",
      [](const DoubleArray& motions, int rank, double w_rot, double w_grasp, r2diff::TargetFormula which,
         r2diff::TargetStatistic reduce, double sigma) {
        const auto stats = neighbours(motions, rank, w_rot, w_grasp);
        const double distance = r2diff::reduce_statistic(r2diff::statistic_values(stats, which), reduce);
        py::dict out;
        out["distance"] = distance;
        out["alpha_bar_N"] = r2diff::target_alpha_bar(distance, which, sigma);
        return out;
      },
      "motions"_a, "rank"_a = 1, "w_rot"_a = 0.01, "w_grasp"_a = 0.0, "formula"_a = r2diff::TargetFormula::kPaper,
      "statistic"_a = r2diff::TargetStatistic::kMax,
      "sigma"_a = 2.0, "target distance D and alpha_bar_N of normalised (J, T, 10) motions");
  m.def("schedule_reduce_statistic",
        [](const DoubleArray& values, r2diff::TargetStatistic statistic) {
          return r2diff::reduce_statistic(to_vector(values), statistic);
        },
        "values"_a, "statistic"_a, "max, mean, median or mean+2std of values");
}

}  // namespace schedule_bindings
// ---------------------------------------------------------------------------------------------------

// ---------------------------------------------------------------------------------------------------
// Predictor (include/r2diff/predictor.hpp): load a model file, predict from NumPy images, and the
// pipeline steps with injected noise, so that the PyTorch reference and the engine can be compared.
// ---------------------------------------------------------------------------------------------------
namespace predictor_bindings {

using Predictor = r2diff::Predictor<float>;
using EncodedImage = r2diff::EncodedImage<float>;
using FloatArray = py::array_t<float, py::array::c_style | py::array::forcecast>;
using ByteArray = py::array_t<std::uint8_t, py::array::c_style | py::array::forcecast>;

template <typename T>
py::array_t<T> array(const std::vector<T>& values, std::vector<py::ssize_t> shape) {
  py::array_t<T> out(shape);
  std::copy(values.begin(), values.end(), out.mutable_data());
  return out;
}

// The arrays the bindings take are checked, never cast: a float image in [0, 1] cast to uint8 is a black image,
// integer depth is millimetres or a mistake, and either would give a plausible wrong motion.
std::string dtype_of(const py::handle& value) {
  if (!py::isinstance<py::array>(value)) return std::string(py::str(py::type::of(value).attr("__name__")));
  return std::string(py::str(py::reinterpret_borrow<py::array>(value).dtype()));
}

std::string shape_of(const py::array& a) {
  std::string s = "(";
  for (py::ssize_t i = 0; i < a.ndim(); ++i) s += (i ? ", " : "") + std::to_string(a.shape(i));
  return s + (a.ndim() == 1 ? ",)" : ")");
}

ByteArray rgb_array(const py::handle& value) {
  if (!py::isinstance<py::array_t<std::uint8_t>>(value))
    throw py::type_error("rgb must be a numpy uint8 array (H, W, 3), values 0..255; got " + dtype_of(value));
  ByteArray rgb = py::reinterpret_borrow<py::array>(value);
  if (rgb.ndim() != 3 || rgb.shape(2) != 3) throw py::value_error("rgb must be (H, W, 3) uint8, got shape " + shape_of(rgb));
  return rgb;
}

// float32 or float64 values (a float64 array is rounded to float32, the engine's precision); anything else is refused.
FloatArray float_array(const py::handle& value, const std::string& what) {
  if (!py::isinstance<py::array_t<float>>(value) && !py::isinstance<py::array_t<double>>(value))
    throw py::type_error(what + " must be a numpy float32 or float64 array; got " + dtype_of(value));
  return FloatArray(py::reinterpret_borrow<py::array>(value));
}

FloatArray depth_array(const py::handle& value, const ByteArray& rgb) {
  FloatArray depth = float_array(value, "depth (metres)");
  if (depth.ndim() != 2 || depth.shape(0) != rgb.shape(0) || depth.shape(1) != rgb.shape(1))
    throw py::value_error("depth must be (H, W) metres, the size of rgb " + shape_of(rgb) + ", got shape " + shape_of(depth));
  return depth;
}

// The depth a predictor's model reads, checked: none for an RGB-only model (a depth given is not read).
std::optional<FloatArray> model_depth(const Predictor& predictor, const py::handle& value, const ByteArray& rgb) {
  if (!predictor.model().preprocessor().reads_depth()) return std::nullopt;
  if (value.is_none()) throw py::value_error("depth is needed: the model reads RGB-D images (depth (H, W) metres)");
  return depth_array(value, rgb);
}

void raise_on(r2diff::Status status) {
  if (status != r2diff::Status::kOk) throw py::value_error(std::string("predict: ") + r2diff::to_string(status));
}

py::dict predict(Predictor& predictor, const py::handle& rgb_in, const py::handle& depth_in) {
  const ByteArray rgb = rgb_array(rgb_in);
  const std::optional<FloatArray> depth = model_depth(predictor, depth_in, rgb);
  const r2diff::Prediction<float>* out = nullptr;
  {
    py::gil_scoped_release release;
    out = &predictor.predict(rgb.data(), depth ? depth->data() : nullptr, rgb.shape(0), rgb.shape(1));
  }
  raise_on(out->status);
  const py::ssize_t k = out->candidates, T = out->states;
  py::dict result;
  result["normalised"] = array(out->normalised, {k, T, r2diff::kStateDim});
  result["start"] = array(out->start, {k, T, r2diff::kStateDim});
  result["motion"] = array(out->motion, {k, T, r2diff::kStateDim});
  result["position"] = array(out->position, {k, T, 3});
  result["quaternion"] = array(out->quaternion, {k, T, 4});
  result["grasp"] = array(out->grasp, {k, T});
  std::vector<std::int64_t> retrieved(out->retrieved.begin(), out->retrieved.end());
  result["retrieved"] = array(retrieved, {k});
  result["distances"] = array(out->distances, {k});
  result["duration"] = array(out->duration, {k});
  const auto m = static_cast<py::ssize_t>(out->neighbours.size());
  result["neighbours"] = array(std::vector<std::int64_t>(out->neighbours.begin(), out->neighbours.end()), {m});
  result["neighbour_distances"] = array(out->neighbour_distances, {m});
  py::dict timing;
  timing["encode_ms"] = out->timing.encode_ms;
  timing["retrieve_ms"] = out->timing.retrieve_ms;
  timing["refine_ms"] = out->timing.refine_ms;
  timing["total_ms"] = out->timing.total_ms;
  result["timing"] = timing;
  return result;
}

// An EncodedImage another model's encode() wrote is a ValueError: its feature map (or pixel code) has another
// shape.
const EncodedImage& own_image(const Predictor& p, const EncodedImage& image) {
  const auto& config = p.model().config();
  if (!p.model().fits(image))
    throw py::value_error("image: an encoded image of " + std::to_string(image.side()) + " x " + std::to_string(image.side()) +
                          " x " + std::to_string(image.channels()) + ", this model's are " + std::to_string(config.image_size) +
                          " x " + std::to_string(config.image_size) + " x " + std::to_string(config.feature_dim) +
                          " (encode the image with this predictor)");
  return image;
}

// The k index entries nearest the encoded image by the model's STE search, or by its mean rule's codes.
py::tuple nearest(Predictor& p, const EncodedImage& image, r2diff::Index k, bool by_mean_rule) {
  if (k < 1 || k > p.model().index().count) throw py::value_error("k outside 1..J");
  own_image(p, image);
  std::vector<r2diff::Index> indices(static_cast<std::size_t>(k));
  std::vector<float> distances(static_cast<std::size_t>(k));
  {
    py::gil_scoped_release release;
    r2diff::ThreadPool::Scope scope(&p.pool());
    if (by_mean_rule)
      p.model().retrieve_neighbours(image, k, indices.data(), distances.data());
    else
      p.model().retrieve(image, k, indices.data(), distances.data());
  }
  return py::make_tuple(array(std::vector<std::int64_t>(indices.begin(), indices.end()), {k}), array(distances, {k}));
}

// Refinement with injected noise (n + 1, b, T, 10), conditioned on an encoded image: the (b, T, 10)
// normalised `start` noised to step n, or with start = None rand mode (x = noise[0], n = N); DDPM uses
// every draw, DDIM (eta 0) over `ddim_steps` steps only noise[0].
// The engine's side of the parity tests and of `r2diff eval --engine cpp`.
py::array_t<float> refine(Predictor& predictor, const EncodedImage& image, const py::object& start_in,
                          const py::handle& noise_in, int n, r2diff::Sampler kind, int ddim_steps) {
  own_image(predictor, image);
  const std::optional<FloatArray> start =
      start_in.is_none() ? std::nullopt : std::optional<FloatArray>(float_array(start_in, "start"));
  const FloatArray noise = float_array(noise_in, "noise");
  if (kind == r2diff::Sampler::kDdim && ddim_steps < 1) throw py::value_error("ddim_steps must be >= 1");
  auto& model = predictor.model();
  const auto& config = model.config();
  const py::ssize_t T = config.motion_length;
  if (start && (start->ndim() != 3 || start->shape(1) != T || start->shape(2) != r2diff::kStateDim))
    throw py::value_error("start must be (b, T, 10) with T = " + std::to_string(T));
  if (!start && n != model.schedule().steps()) throw py::value_error("rand mode (start = None) refines from n = N");
  if (n < 0 || n > model.schedule().steps()) throw py::value_error("n outside 0..N");
  if (kind == r2diff::Sampler::kDdim && n > 0 && ddim_steps > n)
    throw py::value_error("ddim_steps " + std::to_string(ddim_steps) + " exceeds the start step " + std::to_string(n));
  const py::ssize_t b = start ? start->shape(0) : (noise.ndim() == 4 ? noise.shape(1) : 0);
  if (b < 1 || b > model.max_batch()) throw py::value_error("batch outside 1..top_k");
  if (noise.ndim() != 4 || noise.shape(0) != n + 1 || noise.shape(1) != b || noise.shape(2) != T || noise.shape(3) != r2diff::kStateDim)
    throw py::value_error("noise must be (n + 1, b, T, 10)");
  py::array_t<float> x({b, T, py::ssize_t{r2diff::kStateDim}});
  float* data = x.mutable_data();
  if (start) std::copy(start->data(), start->data() + start->size(), data);
  const py::ssize_t per_step = b * T * r2diff::kStateDim;
  const float* draws = noise.data();
  {
    py::gil_scoped_release release;
    r2diff::ThreadPool::Scope scope(&predictor.pool());
    auto injected = [&](int j, float* out) { std::copy_n(draws + j * per_step, per_step, out); };
    model.refine(image, data, b, n, start ? r2diff::Start::kRetrieved : r2diff::Start::kRandom, kind, ddim_steps, injected);
  }
  return x;
}

// A camera frame of any square size -> the stored size (r2diff/frame_resampler.hpp, as the OpenCV adapter
// does): rgb (H, W, 3) uint8, depth (H, W) float32 metres or uint16 millimetres, or None (a colour frame alone,
// for an RGB-only model: the depth returned is None).
py::tuple resample_frame(const py::handle& rgb_in, const py::handle& depth_in, r2diff::Index side) {
  const ByteArray rgb = rgb_array(rgb_in);
  if (side < 1) throw py::value_error("side must be at least 1");
  r2diff::FrameView frame;
  frame.colour = rgb.data();
  frame.colour_stride = static_cast<std::size_t>(rgb.shape(1) * 3);
  frame.order = r2diff::ColourOrder::kRgb;
  frame.rows = static_cast<int>(rgb.shape(0));
  frame.cols = static_cast<int>(rgb.shape(1));
  py::array contiguous;
  if (!depth_in.is_none()) {
    const bool millimetres = py::isinstance<py::array_t<std::uint16_t>>(depth_in);
    contiguous = millimetres ? py::array(py::array_t<std::uint16_t, py::array::c_style>(py::reinterpret_borrow<py::array>(depth_in)))
                             : py::array(float_array(depth_in, "depth (float metres, or uint16 millimetres)"));
    if (contiguous.ndim() != 2 || contiguous.shape(0) != rgb.shape(0) || contiguous.shape(1) != rgb.shape(1))
      throw py::value_error("depth must be (H, W), the size of rgb " + shape_of(rgb) + ", got shape " + shape_of(contiguous));
    frame.depth = contiguous.data();
    frame.unit = millimetres ? r2diff::DepthUnit::kMillimetres16 : r2diff::DepthUnit::kMetres32;
    frame.depth_stride = static_cast<std::size_t>(rgb.shape(1)) * (millimetres ? 2 : 4);
  }
  r2diff::FrameResampler resampler(side);
  const r2diff::Status status = resampler.resample(frame);
  if (status != r2diff::Status::kOk) throw py::value_error(std::string("resample_frame: ") + r2diff::to_string(status));
  return py::make_tuple(array(resampler.rgb(), {side, side, 3}),
                        depth_in.is_none() ? py::object(py::none()) : py::object(array(resampler.depth(), {side, side})));
}

// Seconds of each of `iterations` denoiser calls on `batch` index motions, on an encoded image, with the
// predictor's thread count: the engine's side of benchmarks/compare.py, timed without Python in the loop.
py::array_t<double> time_denoise_step(Predictor& predictor, const EncodedImage& image, r2diff::Index batch, int step,
                                      int iterations) {
  own_image(predictor, image);
  auto& model = predictor.model();
  if (batch < 1 || batch > model.max_batch()) throw py::value_error("batch outside 1..top_k");
  if (step < 0 || step > model.schedule().steps()) throw py::value_error("step outside 0..N");
  const r2diff::Index count = model.config().motion_length * model.config().state_dim;
  std::vector<float> x(static_cast<std::size_t>(batch * count)), eps(x.size());
  for (r2diff::Index b = 0; b < batch; ++b)
    std::copy_n(model.index().motion(b % model.index().count), count, x.data() + b * count);
  std::vector<double> seconds(static_cast<std::size_t>(std::max(iterations, 0)));
  {
    py::gil_scoped_release release;
    r2diff::ThreadPool::Scope scope(&predictor.pool());
    for (auto& s : seconds) {
      const auto t0 = std::chrono::steady_clock::now();
      model.denoiser()(image.data(), x.data(), batch, step, eps.data());
      s = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
    }
  }
  return array(seconds, {static_cast<py::ssize_t>(seconds.size())});
}

void bind(py::module_& m) {
  using namespace pybind11::literals;
  m.def("resample_frame", &resample_frame, "rgb"_a, "depth"_a, "side"_a,
        "a square frame of any size -> (rgb, depth metres) at side x side: colour area-averaged, depth nearest");
  py::class_<EncodedImage>(m, "EncodedImage",
                           "One image as the encoder left it (Predictor.encode): the input of retrieve and refine")
      .def_property_readonly("side", &EncodedImage::side)
      .def_property_readonly("channels", &EncodedImage::channels)
      .def_property_readonly(
          "feature_map",
          [](const EncodedImage& image) {
            const py::ssize_t S = image.side(), C = image.channels();
            py::array_t<float> out({S, S, C});
            std::copy_n(image.data(), S * S * C, out.mutable_data());
            return out;
          },
          "a copy of the (S, S, C) channels-last feature map");
  py::class_<Predictor>(m, "Predictor", "An r2diff model file loaded for prediction (float32).")
      .def(py::init([](const std::string& path, int threads, std::uint64_t seed, int start_step,
                       r2diff::Sampler sampler, int ddim_steps, r2diff::Index top_k, r2diff::Start start,
                       double depth_min, double depth_max, bool self_test, r2diff::IndexPrecision index_precision) {
             r2diff::PredictorOptions o;
             o.threads = threads;
             o.seed = seed;
             o.start_step = start_step;
             o.sampler = sampler;
             o.ddim_steps = ddim_steps;
             o.top_k = top_k;
             o.start = start;
             o.depth_range = {depth_min, depth_max};
             o.run_self_test = self_test;
             o.index_precision = index_precision;
             return std::make_unique<Predictor>(path, o);
           }),
           "path"_a, "threads"_a = 1, "seed"_a = 0, "start_step"_a = -1, "sampler"_a = r2diff::Sampler::kDdpm,
           "ddim_steps"_a = 10, "top_k"_a = 1, "start"_a = r2diff::Start::kRetrieved, "depth_min"_a = 0.0, "depth_max"_a = 1000.0, "self_test"_a = true,
           "index_precision"_a = r2diff::IndexPrecision::kScalar)
      .def("predict", &predict, "rgb"_a, "depth"_a = py::none(),
           "rgb (H, W, 3) uint8 and depth (H, W) float32/float64 metres, the model's stored image size -> dict of the "
           "k refined motions and their poses; any other dtype is a TypeError, a bad shape or value a ValueError. An "
           "RGB-only model (reads_depth False) needs no depth and reads none")
      .def(
          "encode",
          [](Predictor& p, const py::handle& rgb_in, const py::handle& depth_in, const py::object& out) {
            const ByteArray rgb = rgb_array(rgb_in);
            const std::optional<FloatArray> depth = model_depth(p, depth_in, rgb);
            py::object image = out.is_none() ? py::cast(p.model().make_encoded_image()) : out;
            EncodedImage& target = image.cast<EncodedImage&>();
            own_image(p, target);
            r2diff::Status status;
            {
              py::gil_scoped_release release;
              r2diff::ThreadPool::Scope scope(&p.pool());
              status = p.model().encode(rgb.data(), depth ? depth->data() : nullptr, rgb.shape(0), rgb.shape(1), target,
                                        p.options().depth_range);
            }
            raise_on(status);
            return image;
          },
          "rgb"_a, "depth"_a = py::none(), "out"_a = py::none(),
          "run the encoder on an image -> EncodedImage, the input of retrieve and refine; into `out` (an EncodedImage "
          "this predictor returned earlier) when given, so a loop allocates nothing")
      .def(
          "retrieve",
          [](Predictor& p, const EncodedImage& image, r2diff::Index k) { return nearest(p, image, k, false); },
          "image"_a, "k"_a, "the k nearest index entries of an encoded image and their STE distances")
      .def(
          "retrieve_neighbours",
          [](Predictor& p, const EncodedImage& image, r2diff::Index k) {
            if (!p.model().averages())
              throw py::value_error("the model file's retrieval.rule is ste: it holds no codes a mean rule compares");
            return nearest(p, image, k, true);
          },
          "image"_a, "k"_a,
          "the k index entries nearest by the file's mean rule (pooled feature maps or standardised pixels) and their "
          "mean squared differences")
      .def("refine", &refine, "image"_a, "start"_a, "noise"_a, "n"_a, "sampler"_a = r2diff::Sampler::kDdpm,
           "ddim_steps"_a = 10,
           "refinement with injected noise (DDPM, or DDIM over ddim_steps) conditioned on an encoded image; start None = "
           "rand mode from N")
      .def("time_denoise_step", &time_denoise_step, "image"_a, "batch"_a, "step"_a, "iterations"_a,
           "seconds of each denoiser call on an encoded image (benchmarks)")
      .def(
          "denormalise",
          [](const Predictor& p, const FloatArray& x) {
            if (x.ndim() != 2 || x.shape(1) != r2diff::kStateDim) throw py::value_error("x must be (T, 10) normalised states");
            std::vector<double> out(static_cast<std::size_t>(x.size()));
            p.model().denormalise(x.data(), x.shape(0), out.data());
            return array(out, {x.shape(0), r2diff::kStateDim});
          },
          "x"_a, "normalised states (T, 10) -> pixels, metres, r6d, grasp (the dataset's units)")
      .def_property_readonly("start_step", &Predictor::start_step)
      .def_property_readonly("retrieval_rule",
                             [](const Predictor& p) { return r2diff::rule_name(p.model().retrieval_rule()); })
      .def_property_readonly("neighbours", [](const Predictor& p) { return p.model().neighbours(); })
      .def_property_readonly("steps", [](const Predictor& p) { return p.model().schedule().steps(); })
      .def_property_readonly("stored_image_size", [](const Predictor& p) { return p.model().preprocessor().stored_size; })
      .def_property_readonly("motion_length", [](const Predictor& p) { return p.model().config().motion_length; })
      .def_property_readonly("index_size", [](const Predictor& p) { return p.model().index().count; })
      .def_property_readonly("reads_depth", [](const Predictor& p) { return p.model().preprocessor().reads_depth(); },
                             "False for an RGB-only model, which takes the colour image alone")
      .def_property_readonly("motion_point",
                             [](const Predictor& p) {
                               return p.model().timing().point() == r2diff::MotionPoint::kMocap ? "mocap" : "hand";
                             })
      .def("duration", [](const Predictor& p, r2diff::Index entry) {
             if (entry < 0 || entry >= p.model().index().count) throw py::value_error("entry outside 0..J-1");
             return p.model().timing().duration(entry);
           }, "entry"_a, "controller steps index entry `entry` spans (its demonstration's length)")
      .def_property_readonly("fallback_duration", [](const Predictor& p) { return p.model().timing().fallback(); })
      .def_property_readonly("camera_intrinsics",
                             [](const Predictor& p) {
                               const auto& K = p.model().camera().intrinsics;
                               py::array_t<double> out({3, 3});
                               for (int r = 0; r < 3; ++r)
                                 for (int c = 0; c < 3; ++c) out.mutable_at(r, c) = K(r, c);
                               return out;
                             })
      .def_property_readonly("camera_extrinsics", [](const Predictor& p) {
        const auto& E = p.model().camera().world_to_camera;
        py::array_t<double> out({4, 4});
        for (int r = 0; r < 4; ++r)
          for (int c = 0; c < 4; ++c) out.mutable_at(r, c) = E(r, c);
        return out;
      });
}

}  // namespace predictor_bindings
// ---------------------------------------------------------------------------------------------------

// The vector instruction sets this module was compiled for, from the compiler's own macros: Eigen's
// SimdInstructionSetsInUse names only its packet level ("AVX" for an AVX2 + FMA build, which it does use).
static std::string compiled_instruction_sets() {
  std::vector<const char*> sets;
#ifdef __AVX512F__
  sets.push_back("AVX512F");
#endif
#ifdef __FMA__
  sets.push_back("FMA");
#endif
#ifdef __AVX2__
  sets.push_back("AVX2");
#endif
#ifdef __AVX__
  sets.push_back("AVX");
#endif
#ifdef __SSE4_2__
  sets.push_back("SSE4.2");
#endif
#ifdef __SSE2__
  sets.push_back("SSE2");
#endif
#ifdef __ARM_NEON
  sets.push_back("NEON");
#endif
  std::string text;
  for (const char* set : sets) text += (text.empty() ? "" : ", ") + std::string(set);
  return text.empty() ? "no vector extensions" : text;
}

PYBIND11_MODULE(_engine, m) {
  m.doc() = "r2diff C++ inference engine";
  m.attr("__version__") = r2diff::kVersionString;
  // What the module was compiled for (python/bindings/CMakeLists.txt): the flags, and the instruction sets.
  m.attr("simd_flags") = R2DIFF_SIMD_FLAGS;
  m.attr("simd") = compiled_instruction_sets();
  py::register_exception<r2diff::Error>(m, "EngineError", PyExc_RuntimeError);
  // The engine's option enums, by the names the command line uses (getattr(_engine.Sampler, "ddim")).
  py::enum_<r2diff::Sampler>(m, "Sampler", "reverse process of the refinement")
      .value("ddpm", r2diff::Sampler::kDdpm)
      .value("ddim", r2diff::Sampler::kDdim);
  py::enum_<r2diff::Start>(m, "Start", "what refinement starts from")
      .value("retrieved", r2diff::Start::kRetrieved)
      .value("random", r2diff::Start::kRandom);
  py::enum_<r2diff::IndexPrecision>(m, "IndexPrecision", "storage of the retrieval index features")
      .value("float32", r2diff::IndexPrecision::kScalar)
      .value("float16", r2diff::IndexPrecision::kFloat16);
  py::enum_<r2diff::TargetFormula>(m, "TargetFormula", "alpha_bar_N from the neighbour distance (docs/schedule.md)")
      .value("paper", r2diff::TargetFormula::kPaper)
      .value("code", r2diff::TargetFormula::kCode);
  py::enum_<r2diff::TargetStatistic>(m, "TargetStatistic", "reduction of the per-motion maxima")
      .value("max", r2diff::TargetStatistic::kMax)
      .value("mean", r2diff::TargetStatistic::kMean)
      .value("median", r2diff::TargetStatistic::kMedian)
      .value("mean_plus_2std", r2diff::TargetStatistic::kMeanPlus2Std);
  schedule_bindings::bind(m);
  predictor_bindings::bind(m);
}
