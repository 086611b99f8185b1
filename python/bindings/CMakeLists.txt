find_package(Python 3.10 REQUIRED COMPONENTS Interpreter Development.Module)
find_package(pybind11 CONFIG REQUIRED)

pybind11_add_module(_engine engine_module.cpp)
target_link_libraries(_engine PRIVATE r2diff::r2diff)

# The bindings are what `r2diff eval`, `demo` and `predict` run, built where they run: for this machine's SIMD
# level by default. Portable wheels opt out: pip wheel . -C cmake.define.R2DIFF_PYTHON_NATIVE=OFF.
# (The installed engine target leaves its flags to the consumer; this applies to the extension module only.)
option(R2DIFF_PYTHON_NATIVE "Compile the Python bindings with -march=native" ON)
set(R2DIFF_SIMD_FLAGS "")
if(R2DIFF_PYTHON_NATIVE)
  include(CheckCXXCompilerFlag)
  check_cxx_compiler_flag(-march=native R2DIFF_HAS_MARCH_NATIVE)
  if(R2DIFF_HAS_MARCH_NATIVE)
    set(R2DIFF_SIMD_FLAGS "-march=native")
  else()
    message(WARNING "the compiler does not take -march=native; the bindings get its default SIMD level")
  endif()
endif()
target_compile_options(_engine PRIVATE ${R2DIFF_SIMD_FLAGS})
target_compile_definitions(_engine PRIVATE R2DIFF_SIMD_FLAGS="${R2DIFF_SIMD_FLAGS}")
install(TARGETS _engine LIBRARY DESTINATION .)
