// The reverse process: `batch` motions from step n to 0 over the Scheduler's timesteps, the network's
// output turned into each step by Scheduler::step, every result projected onto the motion basis (the
// identity without one). docs/model-format.md (Refinement) fixes the order of the noise draws.
#pragma once

#include "r2diff/denoiser.hpp"
#include "r2diff/scheduler.hpp"

namespace r2diff {

// Scratch a refinement reads and writes, sized at load for the largest batch.
template <typename T>
struct RefinementWorkspace {
  Buffer<T> output, noise;  // max_batch x T x 10 each
  std::vector<int> taus;    // N + 1 steps
};

// x (batch x T x 10, at step n) -> step 0 in place. noise(j, out) writes batch x T x 10 draws for the j-th
// step, j = 1.. (DDPM draws one for every step, the last one unused, as the reference's noise tensor has).
// Preconditions (the predictor checks): 0 <= n <= N; for DDIM 1 <= ddim_steps <= n.
template <typename T, typename Noise>
void refine(Denoiser<T>& denoiser, const Scheduler<T>& scheduler, const T* feature_map, T* x, Index batch, int n,
            Sampler sampler, int ddim_steps, Noise&& noise, RefinementWorkspace<T>& work) noexcept {
  const Index count = batch * denoiser.config().motion_length * denoiser.config().state_dim;
  int* taus = work.taus.data();
  const int visits = n == 0 ? 1 : Scheduler<T>::timesteps(n, sampler, ddim_steps, taus);
  for (int j = 0; j + 1 < visits; ++j) {
    const int t = taus[j], prev = taus[j + 1];
    denoiser(feature_map, x, batch, t, work.output.data());
    if (sampler == Sampler::kDdpm) {
      noise(j + 1, work.noise.data());
      denoiser.shape_noise(work.noise.data(), batch);
    }
    scheduler.step(work.output.data(), t, prev, x, work.noise.data(), count, sampler);
    denoiser.project(x, batch);
  }
}

}  // namespace r2diff
