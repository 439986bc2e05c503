#include "input_file.h"

#include <fcntl.h>
#include <sys/stat.h>
#include <unistd.h>

#include <algorithm>
#include <cerrno>
#include <cstring>

namespace cranio_io {
namespace {

std::string OpenProblem(const std::string& path, int err) {
  struct stat lst;
  if (err == ENOENT || err == ENOTDIR)
    return lstat(path.c_str(), &lst) == 0 && S_ISLNK(lst.st_mode) ? "broken symbolic link (its target does not exist)"
                                                                   : "file not found";
  if (err == ELOOP) return "symbolic link loop";
  if (err == EACCES) return "cannot read file (permission denied)";
  return std::string("cannot read file (") + std::strerror(err) + ")";
}

std::string TypeProblem(const struct stat& st) {
  if (S_ISREG(st.st_mode)) return "";
  if (S_ISDIR(st.st_mode)) return "is a directory, not a regular file";
  if (S_ISFIFO(st.st_mode)) return "not a regular file (a FIFO / named pipe)";
  if (S_ISCHR(st.st_mode) || S_ISBLK(st.st_mode)) return "not a regular file (a device)";
  if (S_ISSOCK(st.st_mode)) return "not a regular file (a socket)";
  return "not a regular file";
}

struct Fd {
  int fd;
  ~Fd() {
    if (fd >= 0) close(fd);
  }
};

}  // namespace

std::string InputProblem(const std::string& path) {
  struct stat st;
  if (stat(path.c_str(), &st) != 0) return OpenProblem(path, errno);
  return TypeProblem(st);
}

std::vector<uint8_t> ReadInputFile(const std::string& path, uint64_t limit) {
  auto fail = [&](const std::string& why) -> InputFileError { return InputFileError(path + ": " + why); };
  // O_NONBLOCK: opening a FIFO with no writer would otherwise block before fstat could refuse it.
  Fd f{open(path.c_str(), O_RDONLY | O_NONBLOCK | O_NOCTTY | O_CLOEXEC)};
  if (f.fd < 0) throw fail(OpenProblem(path, errno));
  struct stat st;
  if (fstat(f.fd, &st) != 0) throw fail(std::string("cannot read file (") + std::strerror(errno) + ")");
  const std::string type = TypeProblem(st);
  if (!type.empty()) throw fail(type);
  if (uint64_t(st.st_size) > limit)
    throw fail("file is " + std::to_string(st.st_size) + " bytes, larger than the " + std::to_string(limit) +
               "-byte input limit");
  // Regular files never return EAGAIN; clear O_NONBLOCK anyway so reads behave as usual on odd filesystems.
  fcntl(f.fd, F_SETFL, fcntl(f.fd, F_GETFL) & ~O_NONBLOCK);
  std::vector<uint8_t> data(std::size_t(st.st_size));
  std::size_t got = 0;
  // Read at most limit + 1 bytes: a file that grows while it is read is still refused, not followed.
  while (true) {
    if (got == data.size()) {
      if (data.size() > limit) throw fail("file grew past the " + std::to_string(limit) + "-byte input limit while being read");
      data.resize(std::min<uint64_t>(limit + 1, std::max<std::size_t>(data.size() * 2, 1 << 16)));
    }
    const ssize_t n = read(f.fd, data.data() + got, data.size() - got);
    if (n < 0) {
      if (errno == EINTR) continue;
      throw fail(std::string("cannot read file (") + std::strerror(errno) + ")");
    }
    if (n == 0) break;
    got += std::size_t(n);
  }
  data.resize(got);
  return data;
}

}  // namespace cranio_io
