find_package(benchmark REQUIRED)

# The benchmarks measure the engine at this machine's best SIMD level; the installed r2diff::r2diff
# target carries no such flag (the consumer's flags decide).
option(R2DIFF_BENCH_NATIVE "Compile the benchmarks with -march=native" ON)

add_executable(r2diff_bench bench_engine.cpp)
target_link_libraries(r2diff_bench PRIVATE r2diff::r2diff benchmark::benchmark)
if(R2DIFF_BENCH_NATIVE)
  target_compile_options(r2diff_bench PRIVATE -march=native)
endif()
