// Model bundle: manifest.json plus the files it names, validated before any model runs
// (docs/contract.md "manifest.json (schema version 1)"; mirrors sdk/cranio/bundle.py).
#pragma once

#include <cstdint>
#include <functional>
#include <map>
#include <memory>
#include <string>
#include <vector>

#include "cranio/cranio.h"

namespace cranio {

// Reads one bundle file by its manifest-relative path, refusing anything larger than `limit` bytes.
// Returns false if the file does not exist; throws Error(kBundle) for other problems.
class BundleSource {
 public:
  virtual ~BundleSource() = default;
  virtual bool Read(const std::string& rel, uint64_t limit, std::vector<uint8_t>* out) const = 0;
  virtual std::string Label() const = 0;
};

std::unique_ptr<BundleSource> DirectorySource(const std::string& dir);
// A .zip of a bundle (manifest.json at the top level or in one top-level folder), from a file or bytes.
std::unique_ptr<BundleSource> ZipFileSource(const std::string& path);
std::unique_ptr<BundleSource> ZipMemorySource(std::string label, std::vector<uint8_t> zip);
// An in-memory bundle (Android AssetManager, tests, fuzzing): relative path -> bytes.
std::unique_ptr<BundleSource> MemorySource(std::string label, std::map<std::string, std::vector<uint8_t>> files);

struct TensorSpec {
  std::string name, dtype;
  std::vector<int64_t> dims;  // -1 where the manifest gives a symbolic name
  std::vector<std::string> dim_names;  // "" for fixed dims
};

struct ModelSpec {
  std::string key, file;
  std::vector<TensorSpec> inputs, outputs;
};

struct RawArray {
  std::string key, file, dtype;
  std::vector<int64_t> shape;
  std::shared_ptr<const std::vector<uint8_t>> bytes;  // little-endian, C order (shared, not copied)
};

// An array's values decoded from its little-endian bytes (any host byte order).
std::vector<uint32_t> UInt32s(const RawArray& a);
std::vector<float> Float32s(const RawArray& a);

struct Bundle {
  BundleInfo info;
  std::map<std::string, ModelSpec> models;
  std::map<std::string, RawArray> arrays;
  std::map<std::string, std::shared_ptr<const std::vector<uint8_t>>> model_bytes;  // verified bytes by model key
};

constexpr uint64_t kMaxBundleFileBytes = uint64_t(1) << 30;
// All of a bundle's files together (a zip's central directory, the manifest's byte counts): no zip bomb
// of many entries each under the per-file limit.
constexpr uint64_t kMaxBundleTotalBytes = uint64_t(1) << 30;
// JSON nesting (arrays and objects) allowed in manifest.json; a real manifest needs 5.
constexpr int kMaxJsonDepth = 64;

// If the ONNX model (ModelProto bytes) keeps any tensor in external data (data_location EXTERNAL or
// external_data entries, in the graph, subgraphs, attributes or functions), why it is refused ("keeps
// tensor 'w' in ONNX external data ('weights.bin'), ..."); "" otherwise. ONNX Runtime would read those bytes from a
// path relative to the working directory, outside the bundle and its checksums. Malformed protobuf is
// left for ONNX Runtime to reject.
std::string OnnxExternalData(const uint8_t* data, std::size_t size);

// path: a bundle directory, a .zip of one, or a manifest.json inside a directory.
Bundle LoadBundle(const std::string& path);
Bundle LoadBundle(const BundleSource& source);

}  // namespace cranio
