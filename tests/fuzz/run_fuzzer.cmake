# Runs the fuzzer for SECONDS from the seeds (and the corpus of earlier runs), fails on any finding.
file(MAKE_DIRECTORY ${WORK}/corpus ${WORK}/findings)
file(GLOB seeds ${WORK}/seeds/*.safetensors)
if(NOT seeds)
  message(FATAL_ERROR "no seed model files in ${WORK}/seeds: the fuzz_seeds fixture did not run")
endif()
execute_process(
  COMMAND ${FUZZER} -max_total_time=${SECONDS} -max_len=65536 -rss_limit_mb=2048 -timeout=10
          -artifact_prefix=${WORK}/findings/ -print_final_stats=1 ${WORK}/corpus ${WORK}/seeds
  RESULT_VARIABLE rc)
if(NOT rc EQUAL 0)
  message(FATAL_ERROR "the fuzzer found an input the loader mishandles (exit ${rc}); it is in ${WORK}/findings")
endif()
