// Tunes R2-Diff's DDPM schedule from demonstration motions in C++, as `r2diff schedule` does in Python
// (docs/schedule.md): each motion's nearest other motion -> the target distance D (the paper's max of D_0) ->
// alpha_bar_N = 1 / (1 + D) -> beta_n = beta0 + gamma n with prod (1 - beta_n) = alpha_bar_N.
// The motions here are a model file's retrieval index (its training motions, normalised to [-1, 1] per
// dimension); a controller author passes their own J x T x 10 array, normalised the same way.
// usage: tune_schedule MODEL.safetensors [STEPS]
#include <cstdio>
#include <cstdlib>
#include <exception>
#include <string>

#include "r2diff/r2diff.hpp"
#include "r2diff/safetensors.hpp"

int main(int argc, char** argv) {
  if (argc < 2 || argc > 3) {
    std::fprintf(stderr, "usage: %s MODEL.safetensors [STEPS]\n", argv[0]);
    return 2;
  }
  try {
    char* end = nullptr;
    const long steps = argc == 3 ? std::strtol(argv[2], &end, 10) : 1000;
    if (argc == 3 && (end == argv[2] || *end != '\0' || steps < 1 || steps > 100000))
      throw r2diff::Error(std::string("STEPS '") + argv[2] + "' is not an integer in 1..100000");
    const r2diff::SafetensorsFile file(argv[1]);
    const auto& shape = file.tensor("retrieval.motions").shape;  // J x T x 10
    if (shape.size() != 3 || shape[2] != r2diff::kStateDim) throw r2diff::Error("retrieval.motions is not J x T x 10");
    const auto motions = file.read<double>("retrieval.motions", shape);

    const auto neighbours = r2diff::nearest_neighbours(motions.data(), shape[0], shape[1], /*rank=*/1,
                                                       /*w_rot=*/0.01, /*w_grasp=*/0.0);
    const double distance = r2diff::reduce_statistic(
        r2diff::statistic_values(neighbours, r2diff::TargetFormula::kPaper), r2diff::TargetStatistic::kMax);
    const double target = r2diff::target_alpha_bar(distance, r2diff::TargetFormula::kPaper);
    const auto tuned = r2diff::tuned_schedule(target, static_cast<int>(steps), /*beta0=*/1e-5, /*lower_beta0=*/true);

    std::printf("%lld motions of %lld states: target distance D = %.12g\n", static_cast<long long>(shape[0]),
                static_cast<long long>(shape[1]), distance);
    std::printf("N = %d, beta0 = %.12g%s, gamma = %.12g, alpha_bar_N = %.12g\n", tuned.ddpm.steps(), tuned.beta0,
                tuned.beta0_lowered ? " (lowered)" : "", tuned.gamma, tuned.ddpm.alpha_bar_N());
    return 0;
  } catch (const std::exception& error) {
    std::fprintf(stderr, "tune_schedule: %s\n", error.what());
    return 1;
  }
}
