find_package(GTest REQUIRED)
include(GoogleTest)

# Every public header must compile on its own: one translation unit per header. A compile-only check, so the
# sanitizer presets, whose flags cannot change its answer, turn it off.
option(R2DIFF_HEADER_CHECK "Compile each public header in a translation unit of its own" ON)
if(R2DIFF_HEADER_CHECK)
  file(GLOB_RECURSE R2DIFF_PUBLIC_HEADERS RELATIVE ${PROJECT_SOURCE_DIR}/include CONFIGURE_DEPENDS
       ${PROJECT_SOURCE_DIR}/include/r2diff/*.hpp)
  if(NOT OpenCV_FOUND)
    list(REMOVE_ITEM R2DIFF_PUBLIC_HEADERS r2diff/opencv.hpp)
  endif()
  # instantiate.hpp compiles the whole float model; the consumer test builds it, once is enough.
  list(REMOVE_ITEM R2DIFF_PUBLIC_HEADERS r2diff/instantiate.hpp)
  set(R2DIFF_HEADER_TUS)
  foreach(header IN LISTS R2DIFF_PUBLIC_HEADERS)
    string(MAKE_C_IDENTIFIER ${header} stem)
    set(tu ${CMAKE_CURRENT_BINARY_DIR}/header_tus/${stem}.cpp)
    file(CONFIGURE OUTPUT ${tu} CONTENT "#include \"${header}\"\n#include \"${header}\"  // include guard\n")
    list(APPEND R2DIFF_HEADER_TUS ${tu})
  endforeach()
  add_library(r2diff_header_check OBJECT ${R2DIFF_HEADER_TUS})
  target_link_libraries(r2diff_header_check PRIVATE r2diff::r2diff)
  if(OpenCV_FOUND)
    target_link_libraries(r2diff_header_check PRIVATE ${OpenCV_LIBS})
  endif()
endif()

# The kernels pick their panel widths from the SIMD level they are compiled for (docs/engine.md): the
# release preset builds the tests with -march=native (AVX-512 here) and the sanitizer presets at the
# compiler's default (SSE2), so both widths are held to PyTorch.
option(R2DIFF_TESTS_NATIVE "Compile the C++ tests with -march=native" OFF)

# One GoogleTest program per tests/cpp/test_<topic>.cpp, so a topic builds and runs on its own.
# Golden vectors (reference outputs of the PyTorch model) are read from R2DIFF_GOLDEN_DIR.
set(R2DIFF_GOLDEN_DIR "${PROJECT_BINARY_DIR}/golden" CACHE PATH "Golden vectors written by the Python reference")
# ctest writes the golden vectors first (a fixture), with the Python that has the reference installed.
find_program(R2DIFF_PYTHON NAMES python PATHS ${PROJECT_SOURCE_DIR}/.venv/bin NO_DEFAULT_PATH)
find_program(R2DIFF_PYTHON NAMES python3 python REQUIRED)
add_test(NAME golden_ops COMMAND ${R2DIFF_PYTHON} ${PROJECT_SOURCE_DIR}/tests/golden/make_op_goldens.py ${R2DIFF_GOLDEN_DIR})
add_test(NAME golden_model COMMAND ${R2DIFF_PYTHON} -m r2diff.cli export --golden ${R2DIFF_GOLDEN_DIR})
add_test(NAME golden_malformed COMMAND ${R2DIFF_PYTHON} ${PROJECT_SOURCE_DIR}/tests/golden/make_malformed_models.py
         ${R2DIFF_GOLDEN_DIR}/model.safetensors ${R2DIFF_GOLDEN_DIR}/malformed ${R2DIFF_GOLDEN_DIR}/model_mean.safetensors
         ${R2DIFF_GOLDEN_DIR}/model_pixels.safetensors)
set_tests_properties(golden_malformed PROPERTIES DEPENDS golden_model)
set_tests_properties(golden_ops golden_model golden_malformed PROPERTIES FIXTURES_SETUP golden TIMEOUT 300)

file(GLOB R2DIFF_TEST_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/test_*.cpp)
if(NOT OpenCV_FOUND)
  list(REMOVE_ITEM R2DIFF_TEST_SOURCES ${CMAKE_CURRENT_SOURCE_DIR}/test_opencv.cpp)
endif()
foreach(source IN LISTS R2DIFF_TEST_SOURCES)
  get_filename_component(topic ${source} NAME_WE)
  add_executable(r2diff_${topic} ${source})
  target_include_directories(r2diff_${topic} PRIVATE ${CMAKE_CURRENT_SOURCE_DIR})
  target_link_libraries(r2diff_${topic} PRIVATE r2diff::r2diff GTest::gtest_main GTest::gmock)
  target_compile_definitions(r2diff_${topic} PRIVATE
    R2DIFF_CMAKE_VERSION="${PROJECT_VERSION}" R2DIFF_GOLDEN_DIR="${R2DIFF_GOLDEN_DIR}"
    R2DIFF_SOURCE_DIR="${PROJECT_SOURCE_DIR}")
  if(R2DIFF_HEADER_CHECK)
    add_dependencies(r2diff_${topic} r2diff_header_check)
  endif()
  if(R2DIFF_TESTS_NATIVE)
    target_compile_options(r2diff_${topic} PRIVATE -march=native)
  endif()
  if(topic STREQUAL "test_opencv")
    target_link_libraries(r2diff_${topic} PRIVATE ${OpenCV_LIBS})
  endif()
  gtest_discover_tests(r2diff_${topic} DISCOVERY_TIMEOUT 60 PROPERTIES FIXTURES_REQUIRED golden)
endforeach()

# An outside project finds the installed package with find_package(r2diff CONFIG) and builds against it.
add_test(NAME consumer_find_package
  COMMAND ${CMAKE_COMMAND}
    -DSOURCE_DIR=${PROJECT_SOURCE_DIR}
    -DWORK_DIR=${CMAKE_CURRENT_BINARY_DIR}/consumer
    -DGENERATOR=${CMAKE_GENERATOR}
    -DCXX=${CMAKE_CXX_COMPILER}
    -P ${PROJECT_SOURCE_DIR}/tests/consumer/run_consumer_test.cmake)
set_tests_properties(consumer_find_package PROPERTIES TIMEOUT 300)
