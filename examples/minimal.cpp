// The smallest complete use of the engine: load a model file, predict once, print the first waypoint.
#include <cstdint>
#include <cstdio>
#include <exception>
#include <vector>

#include "r2diff/r2diff.hpp"

int main(int argc, char** argv) {
  if (argc != 2) {
    std::fprintf(stderr, "usage: minimal MODEL.safetensors\n");
    return 2;
  }
  try {
    r2diff::PredictorOptions options;  // defaults: 1 thread, seed 0, DDPM from the file's step n, top-1
    options.threads = 2;
    r2diff::Predictor<float> predictor(argv[1], options);  // loads, validates, runs the self-test

    // A stand-in for a camera frame of the size the model was exported for: mid-grey, 1 m away.
    const r2diff::Index side = predictor.model().preprocessor().stored_size;
    const std::vector<std::uint8_t> rgb(side * side * 3, 128);  // H x W x 3, RGB order
    const std::vector<float> depth(side * side, 1.0f);          // H x W, metres

    const r2diff::Prediction<float>& result = predictor.predict(rgb.data(), depth.data(), side, side);
    if (result.status != r2diff::Status::kOk) {
      std::fprintf(stderr, "predict: %s\n", r2diff::to_string(result.status));
      return 1;
    }
    const double* p = result.position.data();    // T x 3 world positions of the best candidate first
    const double* q = result.quaternion.data();  // T x 4 world orientations (w, x, y, z)
    std::printf("retrieved %lld; first waypoint (%.4f, %.4f, %.4f) m, q (%.4f, %.4f, %.4f, %.4f), grasp %.2f\n",
                static_cast<long long>(result.retrieved[0]), p[0], p[1], p[2], q[0], q[1], q[2], q[3],
                result.grasp[0]);
  } catch (const std::exception& e) {  // r2diff::Error: the model file and the tensor or field at fault
    std::fprintf(stderr, "%s\n", e.what());
    return 1;
  }
  return 0;
}
