# Coverage-guided fuzzing of the model-file loader (libFuzzer: clang, with ASan and UBSan).
# cmake --preset fuzz && cmake --build --preset fuzz && ctest --preset fuzz     (docs/fuzzing.md)
if(NOT CMAKE_CXX_COMPILER_ID MATCHES "Clang")
  message(FATAL_ERROR "R2DIFF_BUILD_FUZZERS needs clang (libFuzzer); configure with the fuzz preset")
endif()

add_executable(r2diff_fuzz_model_file fuzz_model_file.cpp)
target_link_libraries(r2diff_fuzz_model_file PRIVATE r2diff::r2diff)
target_compile_options(r2diff_fuzz_model_file PRIVATE -fsanitize=fuzzer,address,undefined -fno-sanitize-recover=all
                       -fno-omit-frame-pointer)
target_link_options(r2diff_fuzz_model_file PRIVATE -fsanitize=fuzzer,address,undefined)

# The seed corpus: the smallest complete model file and its malformed variants (each wrong in one way, as the
# loader tests' cases), so the fuzzer starts from every error path the tests name.
set(R2DIFF_FUZZ_SECONDS 60 CACHE STRING "Length of the fuzz test in the test command, seconds")
set(R2DIFF_FUZZ_WORK "${PROJECT_BINARY_DIR}/fuzz" CACHE PATH "Seeds, corpus and findings of the fuzz test")
add_test(NAME fuzz_seeds
         COMMAND ${CMAKE_COMMAND} -E env PYTHONPATH=${PROJECT_SOURCE_DIR}/python
                 ${R2DIFF_PYTHON} ${CMAKE_CURRENT_SOURCE_DIR}/make_seed_model.py ${R2DIFF_FUZZ_WORK}/seeds/model.safetensors
                 ${R2DIFF_FUZZ_WORK}/seeds/model_pixels.safetensors)
add_test(NAME fuzz_seeds_malformed
         COMMAND ${R2DIFF_PYTHON} ${PROJECT_SOURCE_DIR}/tests/golden/make_malformed_models.py
                 ${R2DIFF_FUZZ_WORK}/seeds/model.safetensors ${R2DIFF_FUZZ_WORK}/seeds
                 ${R2DIFF_FUZZ_WORK}/seeds/model.safetensors ${R2DIFF_FUZZ_WORK}/seeds/model_pixels.safetensors)
set_tests_properties(fuzz_seeds_malformed PROPERTIES DEPENDS fuzz_seeds)
set_tests_properties(fuzz_seeds fuzz_seeds_malformed PROPERTIES FIXTURES_SETUP fuzz_seeds TIMEOUT 120)
add_test(NAME fuzz_model_file_short
         COMMAND ${CMAKE_COMMAND} -DFUZZER=$<TARGET_FILE:r2diff_fuzz_model_file> -DWORK=${R2DIFF_FUZZ_WORK}
                 -DSECONDS=${R2DIFF_FUZZ_SECONDS} -P ${CMAKE_CURRENT_SOURCE_DIR}/run_fuzzer.cmake)
set_tests_properties(fuzz_model_file_short PROPERTIES FIXTURES_REQUIRED fuzz_seeds TIMEOUT 600)
