// Reading one input file (photo or scan) for cranio-cli, bounded and without blocking (issue #14): only
// regular files are read (a FIFO, /dev/zero, a socket or a directory is refused at once: the file is
// opened O_NONBLOCK and checked with fstat before any read), and never more than a fixed number of bytes.
#pragma once

#include <cstdint>
#include <stdexcept>
#include <string>
#include <vector>

namespace cranio_io {

// 1 GiB, as the bundle's per-file limit (cranio::kMaxBundleFileBytes) and sdk/cranio's input read limit.
constexpr uint64_t kMaxInputBytes = uint64_t(1) << 30;

class InputFileError : public std::runtime_error {
 public:
  using std::runtime_error::runtime_error;
};

// The file's bytes. Throws InputFileError "<path>: <problem>" (file not found, broken symbolic link,
// symbolic link loop, is a directory, not a regular file, larger than the limit, cannot read ...).
std::vector<uint8_t> ReadInputFile(const std::string& path, uint64_t limit = kMaxInputBytes);

// Why `path` cannot be read as an input, or "" if it is (or leads to) a regular file. No bytes are read.
std::string InputProblem(const std::string& path);

}  // namespace cranio_io
