// One ONNX model of a bundle: an ONNX Runtime session with the contract's settings, its I/O checked
// against the manifest. Run() is thread-safe (OrtSession::Run is).
#pragma once

#include <cstdint>
#include <string>
#include <vector>

#include <onnxruntime_cxx_api.h>

#include "bundle.h"

namespace cranio {

// A float32 / uint8 / uint32 output copied out of ONNX Runtime with its shape.
struct Tensor {
  std::vector<int64_t> shape;
  std::vector<float> f32;
  int64_t numel() const {
    int64_t n = 1;
    for (int64_t d : shape) n *= d;
    return n;
  }
};

Ort::Env& OrtEnvironment();

class SessionCache;

// How a model's session opens: intra-op threads, and the optional session cache (session_cache.h; not
// owned, it outlives the constructor call). Converts from a thread count.
struct ModelOptions {
  ModelOptions(int threads = 1, SessionCache* session_cache = nullptr) : num_threads(threads), cache(session_cache) {}
  int num_threads;
  SessionCache* cache;
};

class Model {
 public:
  Model(const Bundle& bundle, const std::string& key, const ModelOptions& options);
  const std::string& key() const { return spec_.key; }
  // The ONNX file's metadata_props value for `name`, "" if absent.
  std::string Metadata(const char* name) const;
  // Inputs in the order of `names`; returns the float32 outputs named, in order, checked against their
  // manifest rank and fixed dims.
  std::vector<Tensor> Run(const std::vector<const char*>& names, std::vector<Ort::Value>& inputs,
                          const std::vector<const char*>& outputs) const;

 private:
  void CheckSession() const;  // I/O names, dtypes and fixed dims against the manifest (throws kBundle)
  ModelSpec spec_;
  std::unique_ptr<Ort::Session> session_;
};

Ort::MemoryInfo& CpuMemory();

}  // namespace cranio
