// The session cache (PredictorOptions::session_cache_dir; docs/session_cache.md): each model's
// ORT_ENABLE_ALL-optimised graph saved once per machine and opened later at ORT_DISABLE_ALL, which skips
// ONNX Runtime's graph optimiser (about half of opening a session) with bitwise the same outputs. The same
// keys and file names as sdk/cranio/session.py, so both runtimes share one directory:
//   <dir>/<model>-<key16>.onnx          the optimised graph (ONNX Runtime's optimized_model_filepath)
//   <dir>/<model>-<key16>.onnx.sha256   its SHA-256, sha256sum format
// key16 = the first 16 hex digits of SHA-256(CacheKeyText(...)). A missing, truncated, corrupt or tampered
// entry is ignored and rewritten; symlinks are never followed (entries are read with O_NOFOLLOW, and
// rename(2) replaces a link, not its target); a directory that cannot be written gives one warning on
// stderr and the sessions open as without the cache. Never an error to the caller.
#pragma once

#include <cstdint>
#include <map>
#include <string>
#include <vector>

namespace cranio {

// "<machine>:<flag>,<flag>,..." from /proc/cpuinfo's first "flags" / "Features" line, only the flags that
// ONNX Runtime dispatches on (the same list as Python's cranio.session.CPU_FLAGS); "" where there is none
// (not Linux / Android: the cache is then off).
std::string CpuSignature(const std::string& cpuinfo_path = "/proc/cpuinfo");
std::string CacheKeyText(const std::string& model_sha256, const std::string& ort_version, int num_threads,
                         const std::string& cpu);
// An ORT-format (flatbuffer) model: already optimised, ONNX Runtime cannot save it as ONNX; not cached.
bool IsOrtFormat(const std::vector<uint8_t>& bytes);

class SessionCache {
 public:
  explicit SessionCache(std::string dir);
  // The cached graph of `model` (name `key`, manifest SHA-256 `sha256`) when its checksum holds.
  bool Lookup(const std::string& key, const std::string& sha256, int num_threads, const std::vector<uint8_t>& model,
              std::vector<uint8_t>* graph);
  // A temporary path in the directory for ONNX Runtime to save the optimised graph to; "" = do not write.
  std::string BeginWrite(const std::string& key, const std::string& sha256, int num_threads,
                         const std::vector<uint8_t>& model);
  // Checks the saved graph, writes its checksum and renames both into place; removes the temporary file.
  void FinishWrite(const std::string& key, const std::string& sha256, int num_threads, const std::string& tmp);
  static void Discard(const std::string& tmp);
  void MarkHit(const std::string& key) { events_[key] = "hit"; }
  // per model key: "hit", "miss" (written), "rewritten" (a bad entry replaced) or "off" (not cached)
  const std::map<std::string, std::string>& events() const { return events_; }

 private:
  std::string Final(const std::string& key, const std::string& sha256, int num_threads) const;
  void Warn(const std::string& why);
  std::string dir_, cpu_;
  bool writable_ = true;  // false after the one warning
  std::map<std::string, std::string> events_;
};

}  // namespace cranio
