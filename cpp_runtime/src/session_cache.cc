#include "session_cache.h"

#include <algorithm>
#include <cerrno>
#include <cstdio>
#include <cstring>
#include <fstream>
#include <set>
#include <sstream>

#ifndef _WIN32
#include <fcntl.h>
#include <sys/stat.h>
#include <sys/utsname.h>
#include <unistd.h>
#endif

#include <onnxruntime_cxx_api.h>

#include "sha256.h"

namespace cranio {
namespace {

// The same list, in the same order, as sdk/cranio/session.py CPU_FLAGS.
const char* const kCpuFlags[] = {
    // x86
    "pni", "ssse3", "sse4_1", "sse4_2", "avx", "avx2", "fma", "f16c", "bmi2", "avx512f", "avx512dq", "avx512cd",
    "avx512bw", "avx512vl", "avx512_vnni", "avx512_bf16", "avx512_fp16", "avx512vbmi", "avx_vnni", "avx_vnni_int8",
    "amx_tile", "amx_int8", "amx_bf16", "amx_fp16",
    // ARM
    "fp", "asimd", "asimdhp", "fphp", "asimddp", "asimdfhm", "asimdrdm", "i8mm", "bf16", "sve", "sve2", "sme"};

constexpr uint64_t kMaxCachedBytes = uint64_t(1) << 30;  // as Python's MAX_CACHED_BYTES

std::string Trim(const std::string& s) {
  std::size_t a = s.find_first_not_of(" \t\r"), b = s.find_last_not_of(" \t\r");
  return a == std::string::npos ? "" : s.substr(a, b - a + 1);
}

#ifndef _WIN32
// The bytes of `path` if it is a regular file (not through a symlink) of at most `limit` bytes.
bool ReadRegular(const std::string& path, uint64_t limit, std::vector<uint8_t>* out) {
  int fd = ::open(path.c_str(), O_RDONLY | O_NOFOLLOW | O_CLOEXEC);
  if (fd < 0) return false;
  struct stat st;
  bool ok = ::fstat(fd, &st) == 0 && S_ISREG(st.st_mode) && uint64_t(st.st_size) <= limit;
  out->clear();
  if (ok) {
    out->resize(std::size_t(st.st_size));
    std::size_t got = 0;
    while (got < out->size()) {
      ssize_t r = ::read(fd, out->data() + got, out->size() - got);
      if (r < 0 && errno == EINTR) continue;
      if (r <= 0) break;
      got += std::size_t(r);
    }
    ok = got == out->size();
  }
  ::close(fd);
  return ok;
}

// A new empty file "<dir>/.<prefix>-XXXXXX.tmp" (mkstemps: O_EXCL, mode 0600); "" on failure (errno set).
std::string MakeTemp(const std::string& dir, const std::string& prefix) {
  std::string t = dir + "/." + prefix + "-XXXXXX.tmp";
  std::vector<char> buf(t.begin(), t.end());
  buf.push_back('\0');
  int fd = ::mkstemps(buf.data(), 4);
  if (fd < 0) return "";
  ::close(fd);
  return std::string(buf.data());
}

bool MakeDirs(const std::string& dir) {
  struct stat st;
  if (::stat(dir.c_str(), &st) == 0) {
    if (S_ISDIR(st.st_mode)) return true;
    errno = ENOTDIR;
    return false;
  }
  std::size_t slash = dir.find_last_of('/');
  if (slash != std::string::npos && slash > 0 && !MakeDirs(dir.substr(0, slash))) return false;
  return ::mkdir(dir.c_str(), 0777) == 0 || errno == EEXIST;
}
#endif

}  // namespace

std::string CpuSignature(const std::string& cpuinfo_path) {
#ifdef _WIN32
  (void)cpuinfo_path;
  return "";
#else
  std::ifstream f(cpuinfo_path);
  if (!f) return "";
  struct utsname u;
  if (::uname(&u) != 0) return "";
  std::string line;
  std::size_t read = 0;
  while (std::getline(f, line) && (read += line.size()) < (1u << 20)) {
    std::size_t colon = line.find(':');
    if (colon == std::string::npos) continue;
    std::string name = Trim(line.substr(0, colon));
    if (name != "flags" && name != "Features") continue;
    std::set<std::string> have;
    std::istringstream words(line.substr(colon + 1));
    for (std::string w; words >> w;) have.insert(w);
    std::vector<std::string> kept;
    for (const char* flag : kCpuFlags)
      if (have.count(flag)) kept.push_back(flag);
    std::sort(kept.begin(), kept.end());
    std::string sig = std::string(u.machine) + ":";
    for (std::size_t i = 0; i < kept.size(); ++i) sig += (i ? "," : "") + kept[i];
    return sig;
  }
  return "";
#endif
}

std::string CacheKeyText(const std::string& model_sha256, const std::string& ort_version, int num_threads,
                         const std::string& cpu) {
  return "cranio-session-cache 1\nmodel_sha256 " + model_sha256 + "\nonnxruntime " + ort_version +
         "\ngraph_optimization_level all\nintra_op_num_threads " + std::to_string(num_threads) + "\ncpu " + cpu + "\n";
}

bool IsOrtFormat(const std::vector<uint8_t>& b) {
  return b.size() >= 8 && std::memcmp(b.data() + 4, "ORTM", 4) == 0;
}

SessionCache::SessionCache(std::string dir) : dir_(std::move(dir)), cpu_(CpuSignature()) {
  while (dir_.size() > 1 && dir_.back() == '/') dir_.pop_back();
#ifdef _WIN32
  Warn("the session cache is not supported on Windows yet");
#else
  if (cpu_.empty()) Warn("this platform has no /proc/cpuinfo feature flags to key the cache on");
#endif
}

void SessionCache::Warn(const std::string& why) {
  if (!writable_) return;  // one warning; nothing is written after it
  writable_ = false;
  std::fprintf(stderr, "cranio: warning: session_cache_dir '%s': %s; sessions open without the cache\n", dir_.c_str(),
               why.c_str());
}

std::string SessionCache::Final(const std::string& key, const std::string& sha256, int num_threads) const {
  const std::string text = CacheKeyText(sha256, Ort::GetVersionString(), num_threads, cpu_);
  return dir_ + "/" + key + "-" + Sha256Hex(text.data(), text.size()).substr(0, 16) + ".onnx";
}

bool SessionCache::Lookup(const std::string& key, const std::string& sha256, int num_threads,
                          const std::vector<uint8_t>& model, std::vector<uint8_t>* graph) {
#ifdef _WIN32
  (void)key, (void)sha256, (void)num_threads, (void)model, (void)graph;
  events_[key] = "off";
  return false;
#else
  if (cpu_.empty() || IsOrtFormat(model)) {
    events_[key] = "off";
    return false;
  }
  const std::string final_path = Final(key, sha256, num_threads);
  struct stat st;
  if (::lstat(final_path.c_str(), &st) == 0) events_[key] = "rewritten";  // unless it checks out (then MarkHit)
  if (!ReadRegular(final_path, kMaxCachedBytes, graph)) return false;
  std::vector<uint8_t> side;
  if (!ReadRegular(final_path + ".sha256", 4096, &side)) return false;
  std::string s(side.begin(), side.end());
  std::string want = Sha256Hex(graph->data(), graph->size());
  return s.size() >= 64 && s.compare(0, 64, want) == 0 && (s.size() == 64 || s[64] == ' ' || s[64] == '\n');
#endif
}

std::string SessionCache::BeginWrite(const std::string& key, const std::string& sha256, int num_threads,
                                     const std::vector<uint8_t>& model) {
#ifdef _WIN32
  (void)key, (void)sha256, (void)num_threads, (void)model;
  return "";
#else
  (void)sha256, (void)num_threads;
  if (!writable_ || cpu_.empty() || IsOrtFormat(model)) {
    events_[key] = "off";
    return "";
  }
  std::string tmp;
  if (MakeDirs(dir_)) tmp = MakeTemp(dir_, key);
  if (tmp.empty()) {
    Warn(std::string("cannot write there (") + std::strerror(errno) + ")");
    events_[key] = "off";
  }
  return tmp;
#endif
}

void SessionCache::Discard(const std::string& tmp) {
#ifndef _WIN32
  if (!tmp.empty()) ::unlink(tmp.c_str());
#else
  (void)tmp;
#endif
}

void SessionCache::FinishWrite(const std::string& key, const std::string& sha256, int num_threads,
                               const std::string& tmp) {
#ifndef _WIN32
  const std::string final_path = Final(key, sha256, num_threads);
  std::vector<uint8_t> graph;
  std::string why;
  std::string side_tmp;
  if (!ReadRegular(tmp, kMaxCachedBytes, &graph) || graph.empty()) {
    why = "ONNX Runtime saved no optimised graph";
  } else if ((side_tmp = MakeTemp(dir_, "sha256")).empty()) {
    why = std::strerror(errno);
  } else {
    std::string base = final_path.substr(final_path.find_last_of('/') + 1);
    std::string line = Sha256Hex(graph.data(), graph.size()) + "  " + base + "\n";
    std::FILE* f = std::fopen(side_tmp.c_str(), "wb");
    bool ok = f && std::fwrite(line.data(), 1, line.size(), f) == line.size();
    if (f) ok = std::fclose(f) == 0 && ok;
    if (!ok || std::rename(side_tmp.c_str(), (final_path + ".sha256").c_str()) != 0) {
      why = std::strerror(errno);
    } else {
      side_tmp.clear();
      if (std::rename(tmp.c_str(), final_path.c_str()) != 0) why = std::strerror(errno);
    }
  }
  if (why.empty()) {
    if (events_[key] != "rewritten") events_[key] = "miss";
  } else {
    Warn("cannot write there (" + why + ")");
    events_[key] = "off";
  }
  Discard(tmp);
  Discard(side_tmp);
#else
  (void)key, (void)sha256, (void)num_threads;
  Discard(tmp);
#endif
}

}  // namespace cranio
