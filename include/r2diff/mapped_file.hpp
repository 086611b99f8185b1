// A read-only memory mapping of a whole file (POSIX). The model loader validates and reads from it.
#pragma once

#include <fcntl.h>
#include <sys/mman.h>
#include <sys/stat.h>
#include <unistd.h>

#include <cerrno>
#include <cstddef>
#include <cstring>
#include <string>
#include <utility>

#include "r2diff/error.hpp"

namespace r2diff {

class MappedFile {
 public:
  explicit MappedFile(const std::string& path) {
    const int fd = ::open(path.c_str(), O_RDONLY | O_CLOEXEC);
    if (fd < 0) throw Error("cannot open model file '" + path + "': " + std::strerror(errno));
    struct stat info {};
    if (::fstat(fd, &info) != 0) {
      const int saved = errno;
      ::close(fd);
      throw Error("cannot stat '" + path + "': " + std::strerror(saved));
    }
    if (!S_ISREG(info.st_mode)) {
      ::close(fd);
      throw Error(path + (S_ISDIR(info.st_mode) ? ": is a directory, not a model file" : ": is not a regular file"));
    }
    size_ = static_cast<std::size_t>(info.st_size);
    if (size_ > 0) {
      // MAP_POPULATE faults the whole file in at once: the loader reads all of it anyway.
      void* mapped = ::mmap(nullptr, size_, PROT_READ, MAP_PRIVATE | MAP_POPULATE, fd, 0);
      if (mapped == MAP_FAILED) {
        const int saved = errno;
        ::close(fd);
        throw Error("cannot map '" + path + "': " + std::strerror(saved));
      }
      data_ = static_cast<const std::byte*>(mapped);
    }
    ::close(fd);  // the mapping keeps the file's pages alive
  }

  MappedFile(const MappedFile&) = delete;
  MappedFile& operator=(const MappedFile&) = delete;
  MappedFile(MappedFile&& other) noexcept
      : data_(std::exchange(other.data_, nullptr)), size_(std::exchange(other.size_, 0)) {}
  MappedFile& operator=(MappedFile&& other) noexcept {
    if (this != &other) {
      unmap();
      data_ = std::exchange(other.data_, nullptr);
      size_ = std::exchange(other.size_, 0);
    }
    return *this;
  }
  ~MappedFile() { unmap(); }

  const std::byte* data() const { return data_; }
  std::size_t size() const { return size_; }

 private:
  void unmap() {
    if (data_ != nullptr) ::munmap(const_cast<std::byte*>(data_), size_);
    data_ = nullptr;
  }

  const std::byte* data_ = nullptr;
  std::size_t size_ = 0;
};

}  // namespace r2diff
