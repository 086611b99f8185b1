// What a motion's positions follow and over how many controller steps it is executed (docs/model-format.md,
// "motion"). Motions of schema-2 datasets follow the commanded position (Meta-World's mocap, which the hand
// trails by centimetres while it moves and presses into contacts) and are replayed at their demonstration's
// pace: each index entry keeps its demonstration's length, and a prediction inherits that of the entry it
// was refined from. Files written before this section follow the hand and carry no lengths.
#pragma once

#include <algorithm>
#include <string>
#include <vector>

#include "r2diff/error.hpp"
#include "r2diff/safetensors.hpp"
#include "r2diff/tensor.hpp"

namespace r2diff {

enum class MotionPoint {
  kHand,   // the hand body: track it with a servo on the measured position
  kMocap,  // the commanded position: send it as the controller's set-point
};

class MotionTiming {
 public:
  // `motion` is the file's metadata section (null when absent); count J and motion length T of the index.
  static MotionTiming load(const SafetensorsFile& file, const nlohmann::json& motion, Index count, Index motion_length) {
    MotionTiming timing;
    timing.fallback_ = double(motion_length - 1);  // one waypoint a step
    if (motion.is_null()) return timing;
    const std::string where = file.path() + ": metadata field 'motion'";
    if (!motion.is_object()) throw Error(where + " is not a JSON object");
    const std::string point = motion.value("point", std::string("hand"));
    if (point == "mocap")
      timing.point_ = MotionPoint::kMocap;
    else if (point != "hand")
      throw Error(where + ".point is '" + point + "', expected 'mocap' or 'hand'");
    if (!motion.contains("durations")) return timing;
    if (!motion["durations"].is_string()) throw Error(where + ".durations must name a tensor");
    const auto durations = file.read<double>(motion["durations"].get<std::string>(), {count});
    timing.durations_.assign(durations.begin(), durations.end());
    for (double d : timing.durations_)
      if (!(d > 0)) throw Error(where + ": a duration is not a positive number of steps");
    std::vector<double> sorted = timing.durations_;
    const auto middle = sorted.begin() + static_cast<std::ptrdiff_t>(sorted.size() / 2);
    std::nth_element(sorted.begin(), middle, sorted.end());
    timing.fallback_ = *middle;
    return timing;
  }

  MotionPoint point() const { return point_; }
  // Controller steps index entry `entry` spans (its demonstration's length), or the fallback without lengths.
  double duration(Index entry) const {
    return durations_.empty() ? fallback_ : durations_[static_cast<std::size_t>(entry)];
  }
  // Of a motion started from the mean of k entries: the mean of their durations.
  double mean_duration(const Index* entries, Index k) const {
    double sum = 0;
    for (Index c = 0; c < k; ++c) sum += duration(entries[c]);
    return sum / double(k);
  }
  // For a motion that starts from no entry (random start): the index's median length, or T - 1.
  double fallback() const { return fallback_; }

 private:
  MotionPoint point_ = MotionPoint::kHand;
  std::vector<double> durations_;
  double fallback_ = 0;
};

}  // namespace r2diff
