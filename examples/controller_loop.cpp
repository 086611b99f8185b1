// controller_loop: how a control stack embeds the engine.
//  - load once, at start-up (the only place that throws), and warm up with one prediction;
//  - predict on a worker thread, outside the real-time path, whenever a new image arrives;
//  - hand each finished motion to a fixed-rate tracking loop through a mutex-protected double buffer:
//    the loop never waits (try_lock) and never allocates, it only copies into storage sized up front;
//  - the loop interpolates the world-frame waypoints over the motion's duration and emits setpoints: the
//    prediction's duration (controller steps: its retrieved demonstration's length) times the control
//    period the demonstrations were recorded at (--step-s), or a fixed --duration-s.
#include <Eigen/Geometry>
#include <algorithm>
#include <atomic>
#include <chrono>
#include <cstdio>
#include <mutex>
#include <sstream>
#include <stdexcept>
#include <string>
#include <thread>
#include <vector>

#include "r2diff/opencv.hpp"
#include "r2diff/r2diff.hpp"
#include "rgbd_image.hpp"

namespace {

using Clock = std::chrono::steady_clock;

struct Options {
  std::string model, rgb, depth;
  double rate_hz = 100;
  double step_s = 0.0125;  // Meta-World's control period: 5 MuJoCo steps of 2.5 ms
  double duration_s = 0;   // > 0: every motion over this many seconds instead of its own duration
  int threads = 1, cycles = 3;
};

Options parse(int argc, char** argv) {
  Options o;
  for (int i = 1; i + 1 < argc; i += 2) {
    const std::string arg = argv[i];
    std::istringstream value(argv[i + 1]);
    bool ok = true;
    if (arg == "--model") o.model = value.str();
    else if (arg == "--rgb") o.rgb = value.str();
    else if (arg == "--depth") o.depth = value.str();
    else if (arg == "--rate-hz") ok = static_cast<bool>(value >> o.rate_hz) && o.rate_hz > 0;
    else if (arg == "--duration-s") ok = static_cast<bool>(value >> o.duration_s) && o.duration_s > 0;
    else if (arg == "--step-s") ok = static_cast<bool>(value >> o.step_s) && o.step_s > 0;
    else if (arg == "--threads") ok = static_cast<bool>(value >> o.threads) && o.threads > 0;
    else if (arg == "--cycles") ok = static_cast<bool>(value >> o.cycles) && o.cycles > 0;
    else throw std::runtime_error("unknown option '" + arg + "'");
    if (!ok) throw std::runtime_error("bad value '" + value.str() + "' for " + arg);
  }
  if (argc % 2 == 0 || o.model.empty() || o.rgb.empty() || o.depth.empty())
    throw std::runtime_error(
        "usage: controller_loop --model M --rgb RGB --depth DEPTH [--rate-hz 100] [--step-s 0.0125] [--duration-s S] "
        "[--threads 1] [--cycles 3]");
  return o;
}

// The world-frame part of a motion that the tracking loop needs; sized once, copied without allocating.
struct Trajectory {
  explicit Trajectory(r2diff::Index count)
      : states(count), position(count * 3), quaternion(count * 4), grasp(count) {}
  // The best candidate, same sizes: no allocation.
  void assign(const r2diff::Prediction<float>& p, const Options& o) {
    duration_s = o.duration_s > 0 ? o.duration_s : p.duration[0] * o.step_s;
    std::copy_n(p.position.begin(), position.size(), position.begin());
    std::copy_n(p.quaternion.begin(), quaternion.size(), quaternion.begin());
    std::copy_n(p.grasp.begin(), grasp.size(), grasp.begin());
  }
  void assign(const Trajectory& other) {
    duration_s = other.duration_s;
    std::copy(other.position.begin(), other.position.end(), position.begin());
    std::copy(other.quaternion.begin(), other.quaternion.end(), quaternion.begin());
    std::copy(other.grasp.begin(), other.grasp.end(), grasp.begin());
  }
  r2diff::Index states;
  double duration_s = 0;
  std::vector<double> position, quaternion, grasp;
};

// The worker's side of the double buffer; the loop keeps the other side (its active trajectory).
struct Mailbox {
  explicit Mailbox(r2diff::Index states) : latest(states) {}
  std::mutex mutex;
  Trajectory latest;              // guarded by mutex
  int cycle = -1;                 // guarded by mutex: which prediction `latest` holds
  std::atomic<int> published{-1}; // lets the loop skip the lock when nothing is new
};

struct Setpoint {
  Eigen::Vector3d position;
  Eigen::Quaterniond orientation;
  double grasp;
};

// Waypoints evenly spread over the duration: position lerp, orientation slerp, grasp held.
Setpoint interpolate(const Trajectory& m, double s) {
  const double x = std::clamp(s, 0.0, 1.0) * static_cast<double>(m.states - 1);
  const r2diff::Index i = std::min<r2diff::Index>(static_cast<r2diff::Index>(x), m.states - 2);
  const double f = x - static_cast<double>(i);
  const Eigen::Vector3d p0(&m.position[i * 3]), p1(&m.position[(i + 1) * 3]);
  auto quaternion = [&](r2diff::Index k) {
    const double* q = &m.quaternion[k * 4];
    return Eigen::Quaterniond(q[0], q[1], q[2], q[3]);
  };
  return {p0 + f * (p1 - p0), quaternion(i).slerp(f, quaternion(i + 1)), m.grasp[f < 1 ? i : i + 1]};
}

int run(const Options& o) {
  r2diff::PredictorOptions options;
  options.threads = o.threads;
  r2diff::Predictor<float> predictor(o.model, options);  // throws r2diff::Error on a bad file
  r2diff::OpenCvPredictor<float> adapter(predictor);      // camera frames of any (square) size
  const examples::RgbdFrame frame = examples::read_rgbd(o.rgb, o.depth, 0);
  const r2diff::Index states = predictor.model().config().motion_length;
  if (states < 2) throw std::runtime_error("the model's motions have fewer than two waypoints");

  // Warm-up: the first prediction sizes the adapter's tables for this frame size and touches every buffer
  // and weight once, so later ones run at steady speed without allocating.
  if (const r2diff::Status status = adapter.predict(frame.bgr, frame.depth).status; status != r2diff::Status::kOk)
    throw std::runtime_error(std::string("the image is not usable: ") + r2diff::to_string(status));

  Mailbox mailbox(states);
  std::atomic<bool> worker_done{false};
  std::thread worker([&] {
    double duration_s = 0;  // of the last motion published
    for (int cycle = 0; cycle < o.cycles; ++cycle) {
      // Stands in for waiting on the camera: here the same image arrives once per motion duration.
      if (cycle > 0) std::this_thread::sleep_for(std::chrono::duration<double>(duration_s));
      const auto& p = adapter.predict(frame.bgr, frame.depth);
      if (p.status != r2diff::Status::kOk) {
        std::printf("worker: cycle %d: %s, motion kept\n", cycle, r2diff::to_string(p.status));
        continue;
      }
      {
        std::lock_guard<std::mutex> lock(mailbox.mutex);
        mailbox.latest.assign(p, o);
        duration_s = mailbox.latest.duration_s;
        mailbox.cycle = cycle;
      }
      mailbox.published.store(cycle, std::memory_order_release);
      std::printf("worker: cycle %d: retrieved %lld, predicted in %.2f ms, to run over %.0f steps (%.2f s)\n", cycle,
                  static_cast<long long>(p.retrieved[0]), p.timing.total_ms, p.duration[0], duration_s);
    }
    worker_done = true;
  });

  // The real-time loop: fixed period, no allocation, never blocks on the worker.
  Trajectory active(states);
  int active_cycle = -1;
  Clock::time_point motion_start{};
  const auto period = std::chrono::duration_cast<Clock::duration>(std::chrono::duration<double>(1.0 / o.rate_hz));
  auto next = Clock::now();
  long ticks = 0;
  double worst_late_us = 0;
  for (;; ++ticks) {
    std::this_thread::sleep_until(next);
    const auto now = Clock::now();
    worst_late_us = std::max(worst_late_us, std::chrono::duration<double, std::micro>(now - next).count());
    next += period;

    if (mailbox.published.load(std::memory_order_acquire) != active_cycle && mailbox.mutex.try_lock()) {
      active.assign(mailbox.latest);
      active_cycle = mailbox.cycle;
      mailbox.mutex.unlock();
      motion_start = now;
      std::printf("loop: tick %ld: tracking the motion of cycle %d\n", ticks, active_cycle);
    }
    const bool last = worker_done && mailbox.published.load(std::memory_order_acquire) == active_cycle;
    if (active_cycle < 0) {
      if (last) break;  // the worker produced no motion at all
      continue;
    }
    const double s = std::chrono::duration<double>(now - motion_start).count() / active.duration_s;
    const Setpoint target = interpolate(active, s);
    // A real controller sends `target` to the arm here; past the end it holds the last waypoint.
    if (s >= 1.0 && last) {
      std::printf("loop: motion of cycle %d done at (%.4f, %.4f, %.4f) m, grasp %.2f\n", active_cycle,
                  target.position.x(), target.position.y(), target.position.z(), target.grasp);
      break;
    }
  }
  worker.join();
  std::printf("loop: %ld ticks at %.0f Hz, worst wake-up lateness %.0f us\n", ticks, o.rate_hz, worst_late_us);
  return 0;
}

}  // namespace

int main(int argc, char** argv) {
  examples::enable_exr();
  try {
    return run(parse(argc, argv));
  } catch (const std::exception& e) {
    std::fprintf(stderr, "controller_loop: %s\n", e.what());
    return 1;
  }
}
