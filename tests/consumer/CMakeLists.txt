# A project outside the r2diff tree: it only knows the installed package. It builds with warnings as errors, so
# the installed headers stay clean for consumers who do the same, and the opt-in way (docs/engine.md, "Build
# time"): main.cpp declares the float templates extern, the one translation unit of consumer_instances defines
# them (r2diff/instantiate.hpp). The examples build the plain way, where every translation unit instantiates.
cmake_minimum_required(VERSION 3.20)
project(r2diff_consumer LANGUAGES CXX)
find_package(r2diff 0.1 CONFIG REQUIRED)
add_library(consumer_instances STATIC instances.cpp)
add_executable(consumer main.cpp)
target_compile_definitions(consumer PRIVATE R2DIFF_EXTERN_TEMPLATES)
target_link_libraries(consumer PRIVATE consumer_instances)
foreach(target consumer_instances consumer)
  target_link_libraries(${target} PRIVATE r2diff::r2diff)
  if(CMAKE_CXX_COMPILER_ID MATCHES "GNU|Clang")
    target_compile_options(${target} PRIVATE -Wall -Wextra -Wpedantic -Werror)
  endif()
endforeach()
