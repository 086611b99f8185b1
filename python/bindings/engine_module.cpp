// Python bindings of the header-only engine: the toolchain calls the same C++ code a controller does.
#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>

#include <algorithm>
#include <cstdint>
#include <string>
#include <vector>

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

r2diff::TargetFormula parse_formula(const std::string& name) {
  if (name == "paper") return r2diff::TargetFormula::kPaper;
  if (name == "code") return r2diff::TargetFormula::kCode;
  throw r2diff::Error("schedule: formula must be paper or code, got '" + name + "'");
}

r2diff::TargetStatistic parse_statistic(const std::string& name) {
  if (name == "max") return r2diff::TargetStatistic::kMax;
  if (name == "mean") return r2diff::TargetStatistic::kMean;
  if (name == "median") return r2diff::TargetStatistic::kMedian;
  if (name == "mean+2std") return r2diff::TargetStatistic::kMeanPlus2Std;
  throw r2diff::Error("schedule: statistic must be max, mean, median or mean+2std, got '" + name + "'");
}

py::dict ddpm_dict(const r2diff::DdpmSchedule<double>& ddpm) {
  py::dict out;
  out["betas"] = to_array(ddpm.betas());
  out["alphas"] = to_array(ddpm.alphas());
  out["alpha_bars"] = to_array(ddpm.alpha_bars());
  out["posterior_variances"] = to_array(ddpm.posterior_variances());
  out["sqrt_alpha_bars"] = to_array(ddpm.sqrt_alpha_bars());
  out["sqrt_one_minus_alpha_bars"] = to_array(ddpm.sqrt_one_minus_alpha_bars());
  out["sqrt_recip_alphas"] = to_array(ddpm.sqrt_recip_alphas());
  out["eps_coefs"] = to_array(ddpm.eps_coefs());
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
      [](const DoubleArray& motions, int rank, double w_rot, double w_grasp, const std::string& formula,
         const std::string& statistic, double sigma) {
        const auto which = parse_formula(formula);
        const auto reduce = parse_statistic(statistic);
        const auto stats = neighbours(motions, rank, w_rot, w_grasp);
        const double distance = r2diff::reduce_statistic(r2diff::statistic_values(stats, which), reduce);
        py::dict out;
        out["distance"] = distance;
        out["alpha_bar_N"] = r2diff::target_alpha_bar(distance, which, sigma);
        return out;
      },
      "motions"_a, "rank"_a = 1, "w_rot"_a = 0.01, "w_grasp"_a = 0.0, "formula"_a = "paper", "statistic"_a = "max",
      "sigma"_a = 2.0, "target distance D and alpha_bar_N of normalised (J, T, 10) motions");
  m.def("schedule_reduce_statistic",
        [](const DoubleArray& values, const std::string& statistic) {
          return r2diff::reduce_statistic(to_vector(values), parse_statistic(statistic));
        },
        "values"_a, "statistic"_a, "max, mean, median or mean+2std of values");
}

}  // namespace schedule_bindings
// ---------------------------------------------------------------------------------------------------

PYBIND11_MODULE(_engine, m) {
  m.doc() = "r2diff C++ inference engine";
  m.attr("__version__") = r2diff::kVersionString;
  schedule_bindings::bind(m);
}
