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

#include "r2diff/opencv.hpp"
#include "r2diff/r2diff.hpp"
#include "rgbd_image.hpp"

namespace {

constexpr const char* kUsage = R"(usage: predict --model MODEL.safetensors --rgb RGB.png --depth DEPTH.(png|tiff|exr) [options]

  --model PATH        model file written by `r2diff export` (required)
  --rgb PATH          colour image, square (resampled to the model's stored image size) (required)
  --depth PATH        depth image of the same size: 16-bit PNG or 32-bit float TIFF/EXR (required)
  --depth-scale S     metres per depth unit (default: 0.001 for 16-bit images, 1 for float images)
  --top-k K           retrieved candidates refined together; the best is written (default 1)
  --seed S            seed of the refinement noise: one seed gives one motion (default 0)
  --sampler NAME      ddpm or ddim (default ddpm)
  --ddim-steps S      denoising steps of the ddim sampler (default 10)
  --start-step N      noising step n of the retrieved motion (default: the model's, N / 2)
  --threads N         threads working on the prediction (default 1)
  --out PATH          write the motion as .csv or .json (default: none)
  --overlay PATH      PNG of the colour image enlarged to >= 512 px with the retrieved (dim) and refined motion
                      drawn on it and a legend beside it (default: none)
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

// CSV columns and JSON fields: time step, the state in dataset units with (u, v) in pixels of the input
// colour image, the world position and orientation.
const char* const kColumns[] = {"t",     "u",     "v",     "z",     "r6d_0", "r6d_1", "r6d_2", "r6d_3", "r6d_4",
                                "r6d_5", "g",     "x",     "y",     "z_world", "qw", "qx",    "qy",    "qz"};

using Adapter = r2diff::OpenCvPredictor<float>;

std::vector<double> row(const Adapter& adapter, const r2diff::Prediction<float>& p, r2diff::Index t) {
  const Waypoint w = waypoint(p, t);
  std::vector<double> values{static_cast<double>(t)};
  values.insert(values.end(), w.state, w.state + 10);
  const cv::Point2d frame = adapter.to_frame(w.state[0], w.state[1]);
  values[1] = frame.x;
  values[2] = frame.y;
  values.insert(values.end(), w.position, w.position + 3);
  values.insert(values.end(), w.quaternion, w.quaternion + 4);
  return values;
}

void write_csv(const std::string& path, const Adapter& adapter, const r2diff::Prediction<float>& p) {
  std::ofstream out(path);
  if (!out) throw std::runtime_error("cannot write '" + path + "'");
  out << std::setprecision(9);
  for (std::size_t c = 0; c < std::size(kColumns); ++c) out << (c ? "," : "") << kColumns[c];
  out << "\n";
  for (r2diff::Index t = 0; t < p.states; ++t) {
    const std::vector<double> values = row(adapter, p, t);
    for (std::size_t c = 0; c < values.size(); ++c) out << (c ? "," : "") << values[c];
    out << "\n";
  }
  if (!out) throw std::runtime_error("cannot write '" + path + "'");
}

void write_json(const std::string& path, const Adapter& adapter, const r2diff::Prediction<float>& p) {
  nlohmann::ordered_json doc;  // keeps the fields in the CSV column order
  doc["retrieved"] = p.retrieved[0];
  doc["distance"] = p.distances[0];
  doc["motion"] = nlohmann::ordered_json::array();
  for (r2diff::Index t = 0; t < p.states; ++t) {
    const std::vector<double> values = row(adapter, p, t);
    nlohmann::ordered_json state;
    for (std::size_t c = 0; c < values.size(); ++c) state[kColumns[c]] = values[c];
    state["t"] = t;
    doc["motion"].push_back(state);
  }
  std::ofstream out(path);
  out << doc.dump(2) << "\n";
  if (!out) throw std::runtime_error("cannot write '" + path + "'");
}

int run(const Options& o) {
  r2diff::Predictor<float> predictor(o.model, o.predictor);
  Adapter adapter(predictor);
  const examples::RgbdFrame frame = examples::read_rgbd(o.rgb, o.depth, o.depth_scale);

  const r2diff::Prediction<float>& p = adapter.predict(frame.bgr, frame.depth);
  if (p.status != r2diff::Status::kOk) {
    const int side = static_cast<int>(predictor.model().preprocessor().stored_size);
    std::fprintf(stderr, "predict: %s (the frame is %dx%d, the model's image %dx%d)\n", r2diff::to_string(p.status),
                 frame.bgr.cols, frame.bgr.rows, side, side);
    return 1;
  }
  if (ends_with(o.out, ".csv")) write_csv(o.out, adapter, p);
  else if (ends_with(o.out, ".json")) write_json(o.out, adapter, p);
  if (!o.overlay.empty()) {
    const cv::Mat canvas = r2diff::overlay_image(frame.bgr, adapter, p);
    if (!cv::imwrite(o.overlay, canvas)) throw std::runtime_error("cannot write the overlay '" + o.overlay + "'");
  }

  const Waypoint first = waypoint(p, 0), last = waypoint(p, p.states - 1);
  if (p.neighbours.empty()) {
    std::printf("retrieved index entry %lld (STE distance %.6g), refined from step %d\n",
                static_cast<long long>(p.retrieved[0]), static_cast<double>(p.distances[0]), predictor.start_step());
  } else {
    std::printf("start the mean of index entries");
    for (const r2diff::Index entry : p.neighbours) std::printf(" %lld", static_cast<long long>(entry));
    std::printf(" (nearest pooled feature maps), refined from step %d\n", predictor.start_step());
  }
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
