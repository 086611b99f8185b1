// predict: one RGB-D image in, the best refined motion out (CSV or JSON), with an overlay and timings.
// Every error ends the program with a one-line message and a non-zero exit code.
#include <cmath>
#include <cstdio>
#include <fstream>
#include <iomanip>
#include <iterator>
#include <set>
#include <nlohmann/json.hpp>
#include <sstream>
#include <stdexcept>
#include <string>
#include <vector>

#include "r2diff/r2diff.hpp"
#include "rgbd_image.hpp"

namespace {

constexpr const char* kUsage = R"(usage: predict --model MODEL.safetensors --rgb RGB.png --depth DEPTH.(png|tiff|exr) [options]

  --model PATH        model file written by `r2diff export` (required)
  --rgb PATH          colour image, the model's stored image size (required)
  --depth PATH        depth image of the same size: 16-bit PNG or 32-bit float TIFF/EXR (required)
  --depth-scale S     metres per depth unit (default: 0.001 for 16-bit images, 1 for float images)
  --top-k K           retrieved candidates refined together; the best is written (default 1)
  --seed S            seed of the refinement noise: one seed gives one motion (default 0)
  --sampler NAME      ddpm or ddim (default ddpm)
  --ddim-steps S      denoising steps of the ddim sampler (default 10)
  --start-step N      noising step n of the retrieved motion (default: the model's, N / 2)
  --threads N         threads working on the prediction (default 1)
  --out PATH          write the motion as .csv or .json (default: none)
  --overlay PATH      draw the retrieved and the refined motion on the colour image, PNG (default: none)
  --no-self-test      skip the model file's self-test at load
  --index-fp16        store the retrieval index features as float16 (half the memory; see docs/engine.md)
  --help              print this help
)";

struct Options {
  std::string model, rgb, depth, out, overlay;
  double depth_scale = 0;  // 0: the convention of the depth file's format
  r2diff::PredictorOptions predictor;
};

struct UsageError : std::runtime_error {
  using std::runtime_error::runtime_error;
};

template <typename Number>
Number parse_number(const std::string& option, const std::string& text) {
  std::istringstream in(text);
  Number value{};
  if (!(in >> value) || !(in >> std::ws).eof())
    throw UsageError("option " + option + " expects a number, got '" + text + "'");
  return value;
}

// Returns false when --help was asked for.
bool parse(int argc, char** argv, Options& o) {
  for (int i = 1; i < argc; ++i) {
    const std::string arg = argv[i];
    if (arg == "--help") return false;
    if (arg == "--no-self-test") {
      o.predictor.run_self_test = false;
      continue;
    }
    if (arg == "--index-fp16") {
      o.predictor.index_precision = r2diff::IndexPrecision::kFloat16;
      continue;
    }
    static const std::set<std::string> kWithValue = {"--model", "--rgb", "--depth", "--out", "--overlay",
                                                     "--depth-scale", "--top-k", "--seed", "--ddim-steps",
                                                     "--start-step", "--threads", "--sampler"};
    if (kWithValue.count(arg) == 0) throw UsageError("unknown option '" + arg + "' (see --help)");
    if (i + 1 >= argc) throw UsageError("option " + arg + " needs a value (see --help)");
    const std::string value = argv[++i];
    if (arg == "--model") o.model = value;
    else if (arg == "--rgb") o.rgb = value;
    else if (arg == "--depth") o.depth = value;
    else if (arg == "--out") o.out = value;
    else if (arg == "--overlay") o.overlay = value;
    else if (arg == "--depth-scale") {
      o.depth_scale = parse_number<double>(arg, value);
      if (!(o.depth_scale > 0)) throw UsageError("option --depth-scale must be positive, got '" + value + "'");
    } else if (arg == "--top-k") o.predictor.top_k = parse_number<r2diff::Index>(arg, value);
    else if (arg == "--seed") o.predictor.seed = parse_number<std::uint64_t>(arg, value);
    else if (arg == "--ddim-steps") o.predictor.ddim_steps = parse_number<int>(arg, value);
    else if (arg == "--start-step") o.predictor.start_step = parse_number<int>(arg, value);
    else if (arg == "--threads") o.predictor.threads = parse_number<int>(arg, value);
    else if (arg == "--sampler") {
      if (value == "ddpm") o.predictor.sampler = r2diff::Sampler::kDdpm;
      else if (value == "ddim") o.predictor.sampler = r2diff::Sampler::kDdim;
      else throw UsageError("option --sampler expects ddpm or ddim, got '" + value + "'");
    }
  }
  if (o.model.empty() || o.rgb.empty() || o.depth.empty()) throw UsageError("--model, --rgb and --depth are required");
  return true;
}

bool ends_with(const std::string& s, const std::string& suffix) {
  return s.size() >= suffix.size() && s.compare(s.size() - suffix.size(), suffix.size(), suffix) == 0;
}

// One waypoint of the best candidate: the dataset's state (u, v, z, r6d, g) and the world pose.
struct Waypoint {
  const double* state;       // 10 values
  const double* position;    // x, y, z (metres)
  const double* quaternion;  // w, x, y, z
};

Waypoint waypoint(const r2diff::Prediction<float>& p, r2diff::Index t) {
  return {&p.motion[t * 10], &p.position[t * 3], &p.quaternion[t * 4]};
}

// CSV columns and JSON fields: time step, the state in dataset units, the world position and orientation.
const char* const kColumns[] = {"t",     "u",     "v",     "z",     "r6d_0", "r6d_1", "r6d_2", "r6d_3", "r6d_4",
                                "r6d_5", "g",     "x",     "y",     "z_world", "qw", "qx",    "qy",    "qz"};

std::vector<double> row(const r2diff::Prediction<float>& p, r2diff::Index t) {
  const Waypoint w = waypoint(p, t);
  std::vector<double> values{static_cast<double>(t)};
  values.insert(values.end(), w.state, w.state + 10);
  values.insert(values.end(), w.position, w.position + 3);
  values.insert(values.end(), w.quaternion, w.quaternion + 4);
  return values;
}

void write_csv(const std::string& path, const r2diff::Prediction<float>& p) {
  std::ofstream out(path);
  if (!out) throw std::runtime_error("cannot write '" + path + "'");
  out << std::setprecision(9);
  for (std::size_t c = 0; c < std::size(kColumns); ++c) out << (c ? "," : "") << kColumns[c];
  out << "\n";
  for (r2diff::Index t = 0; t < p.states; ++t) {
    const std::vector<double> values = row(p, t);
    for (std::size_t c = 0; c < values.size(); ++c) out << (c ? "," : "") << values[c];
    out << "\n";
  }
  if (!out) throw std::runtime_error("cannot write '" + path + "'");
}

void write_json(const std::string& path, const r2diff::Prediction<float>& p) {
  nlohmann::ordered_json doc;  // keeps the fields in the CSV column order
  doc["retrieved"] = p.retrieved[0];
  doc["distance"] = p.distances[0];
  doc["motion"] = nlohmann::ordered_json::array();
  for (r2diff::Index t = 0; t < p.states; ++t) {
    const std::vector<double> values = row(p, t);
    nlohmann::ordered_json state;
    for (std::size_t c = 0; c < values.size(); ++c) state[kColumns[c]] = values[c];
    state["t"] = t;
    doc["motion"].push_back(state);
  }
  std::ofstream out(path);
  out << doc.dump(2) << "\n";
  if (!out) throw std::runtime_error("cannot write '" + path + "'");
}

// Colour of time s in [0, 1]: blue at the start, red at the end (BGR).
cv::Scalar time_colour(double s, double brightness) {
  return cv::Scalar(255 * (1 - s), 64, 255 * s) * brightness;
}

// A motion's (u, v) as a polyline coloured by time; grasp changes marked (cross: closes, ring: opens).
void draw_motion(cv::Mat& image, const double* states, r2diff::Index count, double brightness) {
  constexpr int kShift = 4;  // sub-pixel precision: coordinates in 1/16 pixel
  auto point = [&](r2diff::Index t) {
    return cv::Point(static_cast<int>(std::lround(states[t * 10] * (1 << kShift))),
                     static_cast<int>(std::lround(states[t * 10 + 1] * (1 << kShift))));
  };
  for (r2diff::Index t = 0; t + 1 < count; ++t) {
    const double s = count > 1 ? static_cast<double>(t) / static_cast<double>(count - 1) : 0.0;
    cv::line(image, point(t), point(t + 1), time_colour(s, brightness), 1, cv::LINE_AA, kShift);
  }
  for (r2diff::Index t = 1; t < count; ++t) {
    const bool was_open = states[(t - 1) * 10 + 9] >= 0.5, is_open = states[t * 10 + 9] >= 0.5;
    if (was_open == is_open) continue;
    const cv::Point at(static_cast<int>(std::lround(states[t * 10])), static_cast<int>(std::lround(states[t * 10 + 1])));
    cv::drawMarker(image, at, cv::Scalar(255, 255, 255) * brightness,
                   is_open ? cv::MARKER_SQUARE : cv::MARKER_TILTED_CROSS, 5, 1);
  }
}

void write_overlay(const std::string& path, const examples::RgbdImage& image, r2diff::Predictor<float>& predictor,
                   const r2diff::Prediction<float>& p) {
  const r2diff::Index count = p.states;
  // Prediction::start is normalised; the overlay needs it in pixels like the refined motion.
  std::vector<double> start(static_cast<std::size_t>(count * 10));
  predictor.model().denormalise(p.start.data(), count, start.data());
  cv::Mat canvas = image.bgr.clone();
  draw_motion(canvas, start.data(), count, 0.5);  // the retrieved start, dimmed
  draw_motion(canvas, p.motion.data(), count, 1.0);
  if (!cv::imwrite(path, canvas)) throw std::runtime_error("cannot write the overlay '" + path + "'");
}

int run(const Options& o) {
  r2diff::Predictor<float> predictor(o.model, o.predictor);
  const int side = static_cast<int>(predictor.model().preprocessor().stored_size);
  const examples::RgbdImage image = examples::read_rgbd(o.rgb, o.depth, o.depth_scale, side);

  const r2diff::Prediction<float>& p = predictor.predict(image.rgb.data(), image.depth.data(), image.rows, image.cols);
  if (p.status != r2diff::Status::kOk) {
    std::fprintf(stderr, "predict: %s\n", r2diff::to_string(p.status));
    return 1;
  }
  if (ends_with(o.out, ".csv")) write_csv(o.out, p);
  else if (ends_with(o.out, ".json")) write_json(o.out, p);
  if (!o.overlay.empty()) write_overlay(o.overlay, image, predictor, p);

  const Waypoint first = waypoint(p, 0), last = waypoint(p, p.states - 1);
  std::printf("retrieved index entry %lld (STE distance %.6g), refined from step %d\n",
              static_cast<long long>(p.retrieved[0]), static_cast<double>(p.distances[0]), predictor.start_step());
  std::printf("world position: start (%.4f, %.4f, %.4f) m, end (%.4f, %.4f, %.4f) m, %lld waypoints\n",
              first.position[0], first.position[1], first.position[2], last.position[0], last.position[1],
              last.position[2], static_cast<long long>(p.states));
  std::printf("timing: encode %.3f ms, retrieve %.3f ms, refine %.3f ms, total %.3f ms\n", p.timing.encode_ms,
              p.timing.retrieve_ms, p.timing.refine_ms, p.timing.total_ms);
  return 0;
}

}  // namespace

int main(int argc, char** argv) {
  examples::enable_exr();
  Options options;
  try {
    if (!parse(argc, argv, options)) {
      std::fputs(kUsage, stdout);
      return 0;
    }
    if (!options.out.empty() && !ends_with(options.out, ".csv") && !ends_with(options.out, ".json"))
      throw UsageError("--out must end in .csv or .json, got '" + options.out + "'");
    return run(options);
  } catch (const UsageError& e) {
    std::fprintf(stderr, "predict: %s\n", e.what());
    return 2;
  } catch (const std::exception& e) {  // r2diff::Error at load, unreadable or mis-sized images, failed writes
    std::fprintf(stderr, "predict: %s\n", e.what());
    return 1;
  }
}
