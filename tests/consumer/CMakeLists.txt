# A project outside the r2diff tree: it only knows the installed package. It builds with warnings as errors, so
# the installed headers stay clean for consumers who do the same.
cmake_minimum_required(VERSION 3.20)
project(r2diff_consumer LANGUAGES CXX)
find_package(r2diff 0.1 CONFIG REQUIRED)
add_executable(consumer main.cpp)
target_link_libraries(consumer PRIVATE r2diff::r2diff)
if(CMAKE_CXX_COMPILER_ID MATCHES "GNU|Clang")
  target_compile_options(consumer PRIVATE -Wall -Wextra -Wpedantic -Werror)
endif()
