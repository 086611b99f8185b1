# The example programs, each built and run by a test. minimal and stages need only the engine; predict and
# controller_loop read images with OpenCV and predict through its adapter (r2diff/opencv.hpp); they are
# skipped without it.
find_package(Threads REQUIRED)  # the engine's thread pool uses std::thread

add_executable(minimal minimal.cpp)
target_link_libraries(minimal PRIVATE r2diff::r2diff Threads::Threads)
add_executable(tune_schedule tune_schedule.cpp)
target_link_libraries(tune_schedule PRIVATE r2diff::r2diff)
add_executable(stages stages.cpp)
target_link_libraries(stages PRIVATE r2diff::r2diff Threads::Threads)

if(OpenCV_FOUND)
  add_executable(predict predict.cpp)
  target_link_libraries(predict PRIVATE r2diff::r2diff Threads::Threads ${OpenCV_LIBS})
  add_executable(controller_loop controller_loop.cpp)
  target_link_libraries(controller_loop PRIVATE r2diff::r2diff Threads::Threads ${OpenCV_LIBS})
else()
  message(STATUS "r2diff: OpenCV (core, imgproc, imgcodecs) not found, skipping the predict and controller_loop examples")
endif()

if(NOT R2DIFF_BUILD_TESTS)
  return()
endif()

# docs/engine.md quotes minimal.cpp, stages.cpp and tune_schedule.cpp; the quotes and the files must not drift apart.
add_test(NAME docs_engine_example
  COMMAND ${CMAKE_COMMAND} -DDOC=${PROJECT_SOURCE_DIR}/docs/engine.md -DSOURCE=${CMAKE_CURRENT_SOURCE_DIR}/minimal.cpp
          -P ${CMAKE_CURRENT_SOURCE_DIR}/check_docs_quote.cmake)
add_test(NAME docs_engine_stages
  COMMAND ${CMAKE_COMMAND} -DDOC=${PROJECT_SOURCE_DIR}/docs/engine.md -DSOURCE=${CMAKE_CURRENT_SOURCE_DIR}/stages.cpp
          -P ${CMAKE_CURRENT_SOURCE_DIR}/check_docs_quote.cmake)
add_test(NAME docs_engine_tune_schedule
  COMMAND ${CMAKE_COMMAND} -DDOC=${PROJECT_SOURCE_DIR}/docs/engine.md -DSOURCE=${CMAKE_CURRENT_SOURCE_DIR}/tune_schedule.cpp
          -P ${CMAKE_CURRENT_SOURCE_DIR}/check_docs_quote.cmake)
set(check ${R2DIFF_PYTHON} ${PROJECT_SOURCE_DIR}/tests/golden/check_example_outputs.py)
add_test(NAME example_minimal
  COMMAND ${check} succeeds "first waypoint \\([-0-9.]+, [-0-9.]+, [-0-9.]+\\) m"
          -- $<TARGET_FILE:minimal> ${R2DIFF_GOLDEN_DIR}/model.safetensors)
set_tests_properties(example_minimal PROPERTIES FIXTURES_REQUIRED golden TIMEOUT 60)
# Two encoded images of one model, each retrieved and refined on its own.
add_test(NAME example_stages
  COMMAND ${check} succeeds "camera 1: retrieved [0-9]+ \\(distance [-0-9.e+]+\\); first waypoint u [-0-9.]+ px"
          -- $<TARGET_FILE:stages> ${R2DIFF_GOLDEN_DIR}/model.safetensors)
set_tests_properties(example_stages PROPERTIES FIXTURES_REQUIRED golden TIMEOUT 60)
# The C++ solver against python/r2diff/schedule.py's tune() on the same motions.
add_test(NAME example_tune_schedule
  COMMAND ${check} schedule ${R2DIFF_GOLDEN_DIR}/model.safetensors 200
          -- $<TARGET_FILE:tune_schedule> ${R2DIFF_GOLDEN_DIR}/model.safetensors 200)
add_test(NAME example_tune_schedule_bad_model
  COMMAND ${check} fails "cannot open" -- $<TARGET_FILE:tune_schedule> ${R2DIFF_GOLDEN_DIR}/missing.safetensors)
set_tests_properties(example_tune_schedule example_tune_schedule_bad_model PROPERTIES FIXTURES_REQUIRED golden TIMEOUT 60)

if(NOT OpenCV_FOUND)
  return()
endif()

# The golden model's input image as files: RGB PNG, 16-bit millimetre PNG, float TIFF, twice the size, and
# another aspect.
set(images ${CMAKE_CURRENT_BINARY_DIR}/images)
set(out ${CMAKE_CURRENT_BINARY_DIR}/out)
set(model ${R2DIFF_GOLDEN_DIR}/model.safetensors)
add_test(NAME example_images
  COMMAND ${R2DIFF_PYTHON} ${PROJECT_SOURCE_DIR}/tests/golden/make_example_images.py
          ${R2DIFF_GOLDEN_DIR}/layers_f32.safetensors ${images})
set_tests_properties(example_images PROPERTIES FIXTURES_SETUP example_images FIXTURES_REQUIRED golden)

set(predict_png $<TARGET_FILE:predict> --model ${model} --rgb ${images}/rgb.png --depth ${images}/depth_mm.png)
add_test(NAME example_predict_csv
  COMMAND ${check} csv ${out}/motion.csv ${model} -- ${predict_png} --top-k 3 --out ${out}/motion.csv)
add_test(NAME example_predict_json
  COMMAND ${check} json ${out}/motion.json ${model} ${R2DIFF_GOLDEN_DIR}/layers_f32.safetensors
          -- ${predict_png} --out ${out}/motion.json)
add_test(NAME example_predict_tiff_ddim
  COMMAND ${check} json ${out}/motion_tiff.json ${model} ${R2DIFF_GOLDEN_DIR}/layers_f32.safetensors
          -- $<TARGET_FILE:predict> --model ${model} --rgb ${images}/rgb.png --depth ${images}/depth_m.tiff
             --sampler ddim --ddim-steps 2 --threads 2 --index-fp16 --out ${out}/motion_tiff.json)
add_test(NAME example_predict_overlay
  COMMAND ${check} overlay ${out}/overlay.png ${model} ${images}/rgb.png -- ${predict_png} --overlay ${out}/overlay.png)
add_test(NAME example_predict_large_frame
  COMMAND ${check} json ${out}/motion_x2.json ${model} ${R2DIFF_GOLDEN_DIR}/layers_f32.safetensors
          -- $<TARGET_FILE:predict> --model ${model} --rgb ${images}/rgb_x2.png --depth ${images}/depth_mm_x2.png
             --out ${out}/motion_x2.json)
add_test(NAME example_predict_large_frame_overlay
  COMMAND ${check} overlay ${out}/overlay_x2.png ${model} ${images}/rgb_x2.png
          -- $<TARGET_FILE:predict> --model ${model} --rgb ${images}/rgb_x2.png --depth ${images}/depth_mm_x2.png
             --overlay ${out}/overlay_x2.png)
add_test(NAME example_predict_wrong_aspect
  COMMAND ${check} fails "image aspect differs" -- $<TARGET_FILE:predict> --model ${model}
          --rgb ${images}/rgb_wide.png --depth ${images}/depth_mm_wide.png)
add_test(NAME example_predict_depth_size
  COMMAND ${check} fails "not the size of the colour image" -- $<TARGET_FILE:predict> --model ${model}
          --rgb ${images}/rgb_x2.png --depth ${images}/depth_mm.png)
add_test(NAME example_predict_bad_option
  COMMAND ${check} fails "unknown option '--top_k'" -- ${predict_png} --top_k 2)
add_test(NAME example_predict_bad_model
  COMMAND ${check} fails "cannot open model file" -- $<TARGET_FILE:predict> --model ${out}/missing.safetensors
          --rgb ${images}/rgb.png --depth ${images}/depth_mm.png)
add_test(NAME example_controller_loop
  COMMAND ${check} succeeds "motion of cycle 1 done" -- $<TARGET_FILE:controller_loop> --model ${model}
          --rgb ${images}/rgb.png --depth ${images}/depth_mm.png
          --rate-hz 1000 --duration-s 0.2 --cycles 2 --threads 2)
# Paced by the prediction: the golden scene retrieves entry 4, whose demonstration is 77 steps long
# (GOLDEN_DURATIONS of python/r2diff/model/golden.py), at 2 ms a step.
add_test(NAME example_controller_loop_paced
  COMMAND ${check} succeeds "over 77 steps [(]0[.]15 s[)]" -- $<TARGET_FILE:controller_loop> --model ${model}
          --rgb ${images}/rgb.png --depth ${images}/depth_mm.png --rate-hz 1000 --step-s 0.002 --cycles 2)
set_tests_properties(example_predict_csv example_predict_json example_predict_tiff_ddim example_predict_overlay
  example_predict_large_frame example_predict_large_frame_overlay example_predict_wrong_aspect example_predict_depth_size
  example_predict_bad_option example_predict_bad_model example_controller_loop example_controller_loop_paced
  PROPERTIES FIXTURES_REQUIRED "golden;example_images" TIMEOUT 60)
