// The engine's stages one by one, as a caller that wants more than Predictor::predict uses them (its own noise,
// several candidates, several cameras): encode -> retrieve -> refine -> denormalise. The caller owns each encoded
// image and names it in every stage; sizing one allocates, the stages after it do not.
#include <cstdint>
#include <cstdio>
#include <exception>
#include <vector>

#include "r2diff/r2diff.hpp"

int main(int argc, char** argv) {
  if (argc != 2) {
    std::fprintf(stderr, "usage: stages MODEL.safetensors\n");
    return 2;
  }
  try {
    r2diff::Model<float> model(argv[1]);  // loads, validates, runs the self-test
    const r2diff::Index side = model.preprocessor().stored_size, states = model.config().motion_length,
                        count = states * r2diff::kStateDim;

    // Two cameras' frames of the stored size (stand-ins: mid-grey and light grey, 1 m away), one encoded image each.
    const std::vector<float> depth(side * side, 1.0f);
    std::vector<r2diff::EncodedImage<float>> images;
    for (std::uint8_t grey : {128, 200}) {
      const std::vector<std::uint8_t> rgb(side * side * 3, grey);
      images.push_back(model.make_encoded_image());
      if (const r2diff::Status status = model.encode(rgb.data(), depth.data(), side, side, images.back());
          status != r2diff::Status::kOk) {
        std::fprintf(stderr, "encode: %s\n", r2diff::to_string(status));
        return 1;
      }
    }

    std::vector<float> x(count);
    std::vector<double> waypoints(count);
    r2diff::NormalGenerator rng(0);  // noise(j, out): `count` standard normal draws for step j
    for (std::size_t camera = 0; camera < images.size(); ++camera) {
      r2diff::Index entry = 0;
      float distance = 0;
      model.retrieve(images[camera], 1, &entry, &distance);  // the nearest demonstration by STE distance
      std::copy_n(model.index().motion(entry), count, x.data());
      model.refine(images[camera], x.data(), 1, model.refine_step(), r2diff::Start::kRetrieved, r2diff::Sampler::kDdpm, 0,
                   [&](int, float* out) { rng.fill(out, count); });
      model.denormalise(x.data(), states, waypoints.data());  // pixels u, v, metres z, r6d, grasp
      std::printf("camera %zu: retrieved %lld (distance %.4g); first waypoint u %.1f px, v %.1f px, z %.4f m\n", camera,
                  static_cast<long long>(entry), distance, waypoints[0], waypoints[1], waypoints[2]);
    }
  } catch (const std::exception& e) {  // r2diff::Error: the model file and the tensor or field at fault
    std::fprintf(stderr, "%s\n", e.what());
    return 1;
  }
  return 0;
}
