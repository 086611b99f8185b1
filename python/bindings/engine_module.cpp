// Python bindings of the header-only engine: the toolchain calls the same C++ code a controller does.
#include <pybind11/pybind11.h>

#include "r2diff/r2diff.hpp"

namespace py = pybind11;

PYBIND11_MODULE(_engine, m) {
  m.doc() = "r2diff C++ inference engine";
  m.attr("__version__") = r2diff::kVersionString;
}
