// libFuzzer target of the model-file loader: any byte string, loaded as a model file, must either give a
// Model or throw r2diff::Error naming what is wrong. A crash, a sanitizer report, a hang, running out of
// memory or any other exception is a finding. docs/fuzzing.md has the commands and the last result.
#include <fcntl.h>
#include <unistd.h>

#include <cstddef>
#include <cstdint>
#include <cstdlib>
#include <string>

#include "r2diff/model.hpp"

namespace {

// The loader reads a path (it maps the file); a file in memory-backed /dev/shm keeps each run cheap.
const std::string& input_path() {
  static const std::string path = [] {
    const char* folder = std::getenv("R2DIFF_FUZZ_DIR");
    if (!folder) folder = access("/dev/shm", W_OK) == 0 ? "/dev/shm" : "/tmp";
    return std::string(folder) + "/r2diff-fuzz-" + std::to_string(getpid()) + ".safetensors";
  }();
  static const bool removed_at_exit = std::atexit([] { unlink(path.c_str()); }) == 0;
  (void)removed_at_exit;
  return path;
}

void write_input(const std::uint8_t* data, std::size_t size) {
  const int fd = open(input_path().c_str(), O_WRONLY | O_CREAT | O_TRUNC, 0600);
  if (fd < 0) std::abort();
  for (std::size_t done = 0; done < size;) {
    const ssize_t n = write(fd, data + done, size - done);
    if (n <= 0) std::abort();
    done += static_cast<std::size_t>(n);
  }
  close(fd);
}

}  // namespace

extern "C" int LLVMFuzzerTestOneInput(const std::uint8_t* data, std::size_t size) {
  write_input(data, size);
  r2diff::LoadOptions options;
  // The self-test runs the whole network: on a file that loads it is the numeric check the parity tests
  // cover, and it would cost milliseconds per input. Mutations reach the loader's parsing and checks.
  options.run_self_test = std::getenv("R2DIFF_FUZZ_SELF_TEST") != nullptr;
  try {
    r2diff::Model<float> model(input_path(), options);
  } catch (const r2diff::Error&) {
  }
  return 0;
}
