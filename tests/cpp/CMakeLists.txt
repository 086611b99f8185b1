find_package(GTest REQUIRED)
include(GoogleTest)

# Every public header must compile on its own: one translation unit per header.
file(GLOB R2DIFF_PUBLIC_HEADERS RELATIVE ${PROJECT_SOURCE_DIR}/include CONFIGURE_DEPENDS
     ${PROJECT_SOURCE_DIR}/include/r2diff/*.hpp)
if(NOT OpenCV_FOUND)
  list(REMOVE_ITEM R2DIFF_PUBLIC_HEADERS r2diff/opencv.hpp)
endif()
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

add_executable(r2diff_tests test_version.cpp)
target_link_libraries(r2diff_tests PRIVATE r2diff::r2diff GTest::gtest_main)
target_compile_definitions(r2diff_tests PRIVATE R2DIFF_CMAKE_VERSION="${PROJECT_VERSION}")
add_dependencies(r2diff_tests r2diff_header_check)
gtest_discover_tests(r2diff_tests DISCOVERY_TIMEOUT 60)

# An outside project finds the installed package with find_package(r2diff CONFIG) and builds against it.
add_test(NAME consumer_find_package
  COMMAND ${CMAKE_COMMAND}
    -DSOURCE_DIR=${PROJECT_SOURCE_DIR}
    -DWORK_DIR=${CMAKE_CURRENT_BINARY_DIR}/consumer
    -DGENERATOR=${CMAKE_GENERATOR}
    -DCXX=${CMAKE_CXX_COMPILER}
    -P ${PROJECT_SOURCE_DIR}/tests/consumer/run_consumer_test.cmake)
set_tests_properties(consumer_find_package PROPERTIES TIMEOUT 300)
