cmake_minimum_required(VERSION 3.20)
project(r2diff VERSION 0.1.0 DESCRIPTION "R2-Diff motion prediction: header-only C++ inference engine" LANGUAGES CXX)

# Top-level builds get the developer switches; as a subproject only the target is defined.
set(R2DIFF_IS_TOP_LEVEL ${PROJECT_IS_TOP_LEVEL})
option(R2DIFF_BUILD_TESTS "Build the C++ tests (GoogleTest, ctest)" ${R2DIFF_IS_TOP_LEVEL})
option(R2DIFF_BUILD_EXAMPLES "Build the example programs" ${R2DIFF_IS_TOP_LEVEL})
option(R2DIFF_BUILD_BENCHMARKS "Build the Google Benchmark microbenchmarks" OFF)
option(R2DIFF_BUILD_PYTHON "Build the Python bindings (pybind11)" OFF)
option(R2DIFF_BUILD_FUZZERS "Build the libFuzzer target of the model-file loader (clang; needs the tests' golden files)" OFF)
option(R2DIFF_INSTALL "Generate the install and package-config rules" ${R2DIFF_IS_TOP_LEVEL})

include(GNUInstallDirs)
include(CMakePackageConfigHelpers)

find_package(Eigen3 3.3 REQUIRED NO_MODULE)
find_package(nlohmann_json 3.9 REQUIRED)
find_package(Threads REQUIRED)  # the predictor's worker threads

# The engine: headers only. Consumers choose their own optimisation and SIMD flags.
add_library(r2diff INTERFACE)
add_library(r2diff::r2diff ALIAS r2diff)
target_compile_features(r2diff INTERFACE cxx_std_17)
target_include_directories(r2diff INTERFACE
  $<BUILD_INTERFACE:${PROJECT_SOURCE_DIR}/include>
  $<INSTALL_INTERFACE:${CMAKE_INSTALL_INCLUDEDIR}>)
target_link_libraries(r2diff INTERFACE Eigen3::Eigen nlohmann_json::nlohmann_json Threads::Threads)

# OpenCV is optional: only the adapter header (r2diff/opencv.hpp) and the examples use it.
find_package(OpenCV QUIET COMPONENTS core imgproc imgcodecs)

if(R2DIFF_BUILD_TESTS)
  enable_testing()
  add_subdirectory(tests/cpp)
endif()
if(R2DIFF_BUILD_FUZZERS)
  if(NOT R2DIFF_BUILD_TESTS)
    message(FATAL_ERROR "R2DIFF_BUILD_FUZZERS needs R2DIFF_BUILD_TESTS (the seed corpus is the tests' golden files)")
  endif()
  add_subdirectory(tests/fuzz)
endif()
if(R2DIFF_BUILD_EXAMPLES)
  add_subdirectory(examples)
endif()
if(R2DIFF_BUILD_BENCHMARKS)
  add_subdirectory(benchmarks)
endif()
if(R2DIFF_BUILD_PYTHON)
  add_subdirectory(python/bindings)
endif()

if(R2DIFF_INSTALL)
  set(R2DIFF_CMAKE_DIR ${CMAKE_INSTALL_DATADIR}/cmake/r2diff)
  install(DIRECTORY include/r2diff DESTINATION ${CMAKE_INSTALL_INCLUDEDIR})
  install(TARGETS r2diff EXPORT r2diffTargets)
  install(EXPORT r2diffTargets NAMESPACE r2diff:: DESTINATION ${R2DIFF_CMAKE_DIR})
  configure_package_config_file(cmake/r2diffConfig.cmake.in
    ${PROJECT_BINARY_DIR}/r2diffConfig.cmake INSTALL_DESTINATION ${R2DIFF_CMAKE_DIR})
  # Header-only and architecture independent: one package serves 32- and 64-bit consumers.
  write_basic_package_version_file(${PROJECT_BINARY_DIR}/r2diffConfigVersion.cmake
    COMPATIBILITY SameMinorVersion ARCH_INDEPENDENT)
  install(FILES ${PROJECT_BINARY_DIR}/r2diffConfig.cmake ${PROJECT_BINARY_DIR}/r2diffConfigVersion.cmake
    DESTINATION ${R2DIFF_CMAKE_DIR})
endif()
