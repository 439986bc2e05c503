#include "model.h"

#include <algorithm>

#include "session_cache.h"

namespace cranio {
namespace {

std::string OrtTypeName(ONNXTensorElementDataType t) {
  switch (t) {
    case ONNX_TENSOR_ELEMENT_DATA_TYPE_UINT8: return "uint8";
    case ONNX_TENSOR_ELEMENT_DATA_TYPE_UINT32: return "uint32";
    case ONNX_TENSOR_ELEMENT_DATA_TYPE_FLOAT: return "float32";
    case ONNX_TENSOR_ELEMENT_DATA_TYPE_INT64: return "int64";
    case ONNX_TENSOR_ELEMENT_DATA_TYPE_INT32: return "int32";
    case ONNX_TENSOR_ELEMENT_DATA_TYPE_DOUBLE: return "float64";
    case ONNX_TENSOR_ELEMENT_DATA_TYPE_FLOAT16: return "float16";
    case ONNX_TENSOR_ELEMENT_DATA_TYPE_BOOL: return "bool";
    default: return "type" + std::to_string(int(t));
  }
}

std::string Join(std::vector<std::string> v) {
  std::sort(v.begin(), v.end());
  std::string s = "[";
  for (std::size_t i = 0; i < v.size(); ++i) s += (i ? ", '" : "'") + v[i] + "'";
  return s + "]";
}

std::string ShapeStr(const std::vector<int64_t>& s) {
  std::string o = "[";
  for (std::size_t i = 0; i < s.size(); ++i) o += (i ? ", " : "") + std::to_string(s[i]);
  return o + "]";
}

[[noreturn]] void Fail(const std::string& where, const std::string& problem) {
  throw Error(ErrorCode::kBundle, where + ": " + problem);
}

// Model input/output names, dtypes and fixed dims must match what ONNX Runtime reports (as bundle.py).
void CheckIo(const ModelSpec& spec, const char* kind, const std::vector<TensorSpec>& declared,
             const std::vector<std::string>& names, const std::vector<Ort::TypeInfo>& types) {
  std::vector<std::string> want;
  for (const auto& t : declared) want.push_back(t.name);
  std::vector<std::string> a = names, b = want;
  std::sort(a.begin(), a.end());
  std::sort(b.begin(), b.end());
  if (a != b)
    Fail(spec.file, std::string(kind) + "s are " + Join(names) + " in the ONNX model but " + Join(want) + " in the manifest");
  for (const auto& t : declared) {
    std::size_t i = std::find(names.begin(), names.end(), t.name) - names.begin();
    if (types[i].GetONNXType() != ONNX_TYPE_TENSOR)
      Fail(spec.file, std::string(kind) + " '" + t.name + "' is not a tensor in the ONNX model");
    auto info = types[i].GetTensorTypeAndShapeInfo();
    std::string dtype = OrtTypeName(info.GetElementType());
    if (dtype != t.dtype)
      Fail(spec.file, std::string(kind) + " '" + t.name + "' is " + dtype + " in the ONNX model, manifest says " + t.dtype);
    std::vector<int64_t> shape = info.GetShape();
    if (shape.size() != t.dims.size())
      Fail(spec.file, std::string(kind) + " '" + t.name + "' has rank " + std::to_string(shape.size()) +
                          " in the ONNX model, manifest says " + std::to_string(t.dims.size()));
    for (std::size_t d = 0; d < shape.size(); ++d) {
      bool model_fixed = shape[d] >= 0;
      if (t.dims[d] >= 0 && model_fixed && shape[d] != t.dims[d])
        Fail(spec.file, std::string(kind) + " '" + t.name + "' dim " + std::to_string(d) + " is " + std::to_string(shape[d]) +
                            " in the ONNX model, manifest says " + std::to_string(t.dims[d]));
      if (t.dims[d] < 0 && model_fixed)
        Fail(spec.file, std::string(kind) + " '" + t.name + "' dim " + std::to_string(d) + " is fixed to " +
                            std::to_string(shape[d]) + " in the ONNX model, manifest says it is dynamic ('" + t.dim_names[d] + "')");
    }
  }
}

}  // namespace

Ort::Env& OrtEnvironment() {
  static Ort::Env env(ORT_LOGGING_LEVEL_ERROR, "cranio");
  return env;
}

Ort::MemoryInfo& CpuMemory() {
  static Ort::MemoryInfo info = Ort::MemoryInfo::CreateCpu(OrtArenaAllocator, OrtMemTypeDefault);
  return info;
}

namespace {
Ort::SessionOptions ContractOptions(int num_threads) {
  // Contract: ORT_ENABLE_ALL, CPU provider, intra-op threads from options, inter-op 1, sequential.
  Ort::SessionOptions so;
  so.SetGraphOptimizationLevel(GraphOptimizationLevel::ORT_ENABLE_ALL);
  so.SetIntraOpNumThreads(num_threads);
  so.SetInterOpNumThreads(1);
  so.SetExecutionMode(ExecutionMode::ORT_SEQUENTIAL);
  so.SetLogSeverityLevel(3);
  // As sdk/cranio/session.py: workers block instead of busy-waiting (numerics unchanged; spinning hurts
  // on shared CPUs and phones). Python also turns off ORT's buffer-reuse planning for the small-tensor
  // models (enable_mem_reuse, a load-time cost on the 8k-node face_fit graph); the C/C++ and Java APIs
  // expose no such setting, so it stays on here -- allocation only, the outputs are bitwise the same.
  so.AddConfigEntry("session.intra_op.allow_spinning", "0");
  return so;
}
}  // namespace

Model::Model(const Bundle& bundle, const std::string& key, const ModelOptions& options) {
  auto it = bundle.models.find(key);
  if (it == bundle.models.end()) Fail(bundle.info.path, "bundle has no model '" + key + "'");
  spec_ = it->second;
  const std::vector<uint8_t>& bytes = *bundle.model_bytes.at(key);
  const int num_threads = options.num_threads;
  SessionCache* cache = options.cache;
  std::string sha256;
  for (const ModelInfo& m : bundle.info.models)
    if (m.name == key) sha256 = m.sha256;
  if (cache && sha256.empty()) cache = nullptr;
  if (cache) {  // a valid cached optimised graph opens at ORT_DISABLE_ALL: the optimiser already ran
    std::vector<uint8_t> graph;
    if (cache->Lookup(key, sha256, num_threads, bytes, &graph)) {
      Ort::SessionOptions so = ContractOptions(num_threads);
      so.SetGraphOptimizationLevel(GraphOptimizationLevel::ORT_DISABLE_ALL);
      try {
        session_ = std::make_unique<Ort::Session>(OrtEnvironment(), graph.data(), graph.size(), so);
        CheckSession();
        cache->MarkHit(key);
        return;
      } catch (const std::exception&) {  // a graph this ONNX Runtime cannot open after all: rewrite it
        session_.reset();
      }
    }
  }
  Ort::SessionOptions so = ContractOptions(num_threads);
  const std::string tmp = cache ? cache->BeginWrite(key, sha256, num_threads, bytes) : std::string();
  if (!tmp.empty()) so.SetOptimizedModelFilePath(tmp.c_str());
  try {
    try {
      session_ = std::make_unique<Ort::Session>(OrtEnvironment(), bytes.data(), bytes.size(), so);
    } catch (const Ort::Exception& e) {
      Fail(spec_.file, "ONNX Runtime cannot load model '" + key + "': " + e.what());
    }
    CheckSession();
  } catch (...) {
    SessionCache::Discard(tmp);
    throw;
  }
  if (!tmp.empty()) cache->FinishWrite(key, sha256, num_threads, tmp);
}

void Model::CheckSession() const {
  Ort::AllocatorWithDefaultOptions alloc;
  for (int pass = 0; pass < 2; ++pass) {
    std::size_t n = pass == 0 ? session_->GetInputCount() : session_->GetOutputCount();
    std::vector<std::string> names;
    std::vector<Ort::TypeInfo> types;
    for (std::size_t i = 0; i < n; ++i) {
      names.emplace_back(pass == 0 ? session_->GetInputNameAllocated(i, alloc).get()
                                   : session_->GetOutputNameAllocated(i, alloc).get());
      types.push_back(pass == 0 ? session_->GetInputTypeInfo(i) : session_->GetOutputTypeInfo(i));
    }
    CheckIo(spec_, pass == 0 ? "input" : "output", pass == 0 ? spec_.inputs : spec_.outputs, names, types);
  }
}

std::string Model::Metadata(const char* name) const {
  Ort::AllocatorWithDefaultOptions alloc;
  Ort::ModelMetadata meta = session_->GetModelMetadata();
  Ort::AllocatedStringPtr v = meta.LookupCustomMetadataMapAllocated(name, alloc);
  return v ? std::string(v.get()) : std::string();
}

std::vector<Tensor> Model::Run(const std::vector<const char*>& names, std::vector<Ort::Value>& inputs,
                               const std::vector<const char*>& outputs) const {
  std::vector<Ort::Value> out;
  try {
    out = session_->Run(Ort::RunOptions{nullptr}, names.data(), inputs.data(), inputs.size(), outputs.data(),
                        outputs.size());
  } catch (const Ort::Exception& e) {
    throw Error(ErrorCode::kRuntime, spec_.file + ": inference failed: " + e.what());
  }
  std::vector<Tensor> result(outputs.size());
  for (std::size_t i = 0; i < outputs.size(); ++i) {
    auto info = out[i].GetTensorTypeAndShapeInfo();
    if (info.GetElementType() != ONNX_TENSOR_ELEMENT_DATA_TYPE_FLOAT)
      throw Error(ErrorCode::kRuntime, spec_.file + ": output '" + outputs[i] + "' is not float32");
    Tensor& t = result[i];
    t.shape = info.GetShape();
    const TensorSpec* decl = nullptr;
    for (const auto& s : spec_.outputs)
      if (s.name == outputs[i]) decl = &s;
    bool ok = decl && decl->dims.size() == t.shape.size();
    for (std::size_t d = 0; ok && d < t.shape.size(); ++d) ok = decl->dims[d] < 0 || decl->dims[d] == t.shape[d];
    if (!ok)
      throw Error(ErrorCode::kRuntime, spec_.file + ": output '" + outputs[i] + "' has shape " + ShapeStr(t.shape) +
                                           ", which the manifest does not allow");
    const float* p = out[i].GetTensorData<float>();
    t.f32.assign(p, p + info.GetElementCount());
  }
  return result;
}

}  // namespace cranio
