#include "bundle.h"

#include <sys/stat.h>

#include <cctype>
#include <cerrno>
#include <climits>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <set>

#include <nlohmann/json.hpp>

#include "sha256.h"

namespace cranio {
namespace {

using json = nlohmann::ordered_json;
const char* const kManifest = "manifest.json";
constexpr uint64_t kMaxDim = (uint64_t(1) << 31) - 1;  // array and tensor dims, as sdk/cranio/bundle.py MAX_DIM
const char* const kRequiredModels[] = {"detector", "landmarker", "face_fit", "skull_regressor", "skull_decoder"};
const char* const kRequiredArrays[] = {"skull_faces", "skull_parts"};

[[noreturn]] void Fail(const std::string& where, const std::string& problem) {
  throw Error(ErrorCode::kBundle, where + ": " + problem);
}

std::string Dump(const json& j) {
  std::string s = j.dump(-1, ' ', false, json::error_handler_t::replace);
  return s.size() > 80 ? s.substr(0, 77) + "..." : s;
}

bool IsUInt(const json& j) { return j.is_number_integer() && !j.is_boolean() && (j.is_number_unsigned() || j.get<int64_t>() >= 0); }

int ItemSize(const std::string& dtype) {
  if (dtype == "uint8") return 1;
  if (dtype == "uint32" || dtype == "float32") return 4;
  return 0;
}

// Relative POSIX path without '..' / '.' components, absolute parts, drive letters or backslashes.
std::string CheckRelPath(const std::string& where, const json& p) {
  if (!p.is_string() || p.get_ref<const std::string&>().empty())
    Fail(where, "path must be a non-empty string, got " + Dump(p));
  const std::string& s = p.get_ref<const std::string&>();
  bool drive = s.size() >= 2 && std::isalpha(static_cast<unsigned char>(s[0])) && s[1] == ':';
  if (s.find('\\') != std::string::npos || s.find('\0') != std::string::npos || s[0] == '/' || drive)
    Fail(where, "unsafe path " + Dump(p) + " (must be relative, '/'-separated, no drive or backslash)");
  if (s.back() == '/') Fail(where, "unsafe path " + Dump(p) + " (no '.' or '..' components allowed)");
  std::size_t start = 0;
  while (start <= s.size()) {
    std::size_t end = s.find('/', start);
    if (end == std::string::npos) end = s.size();
    std::string part = s.substr(start, end - start);
    if (part == "." || part == "..")
      Fail(where, "unsafe path " + Dump(p) + " (no '.' or '..' components allowed)");
    start = end + 1;
  }
  return s;
}

std::vector<TensorSpec> TensorSpecs(const std::string& where, const json& items) {
  if (!items.is_array() || items.empty()) Fail(where, "must be a non-empty list of {name, dtype, shape}");
  std::vector<TensorSpec> out;
  std::set<std::string> names;
  for (std::size_t i = 0; i < items.size(); ++i) {
    const json& t = items[i];
    std::string w = where + "[" + std::to_string(i) + "]";
    if (!t.is_object()) Fail(w, "must be an object, got " + Dump(t));
    TensorSpec spec;
    auto name = t.find("name");
    if (name == t.end() || !name->is_string() || name->get_ref<const std::string&>().empty())
      Fail(w, "name must be a non-empty string");
    spec.name = name->get<std::string>();
    auto dtype = t.find("dtype");
    if (dtype == t.end() || !dtype->is_string() || !ItemSize(dtype->get<std::string>()))
      Fail(w, "dtype of '" + spec.name + "' is not one of [float32, uint32, uint8]");
    spec.dtype = dtype->get<std::string>();
    auto shape = t.find("shape");
    const std::string shape_rule = "shape of '" + spec.name + "' must be a list of ints in [0, " + std::to_string(kMaxDim) +
                                   "] or symbolic names";
    if (shape == t.end() || !shape->is_array()) Fail(w, shape_rule);
    for (const json& d : *shape) {
      if (IsUInt(d) && d.get<uint64_t>() <= kMaxDim) {
        spec.dims.push_back(d.get<int64_t>());
        spec.dim_names.emplace_back();
      } else if (d.is_string() && !d.get_ref<const std::string&>().empty()) {
        spec.dims.push_back(-1);
        spec.dim_names.push_back(d.get<std::string>());
      } else {
        Fail(w, shape_rule + ", got " + Dump(*shape));
      }
    }
    if (!names.insert(spec.name).second) Fail(where, "duplicate tensor name '" + spec.name + "'");
    out.push_back(std::move(spec));
  }
  return out;
}

class DirSource : public BundleSource {
 public:
  explicit DirSource(std::string root) : root_(std::move(root)) {
    char buf[PATH_MAX];
    if (!realpath(root_.c_str(), buf)) Fail(root_, std::string("cannot resolve bundle directory (") + std::strerror(errno) + ")");
    real_root_ = buf;
  }
  std::string Label() const override { return root_; }
  bool Read(const std::string& rel, uint64_t limit, std::vector<uint8_t>* out) const override {
    std::string path = root_ + "/" + rel;
    char buf[PATH_MAX];
    if (!realpath(path.c_str(), buf)) return false;
    std::string real = buf;
    // Refuse symlinks that leave the bundle directory.
    if (real != real_root_ && real.compare(0, real_root_.size() + 1, real_root_ + "/") != 0)
      Fail(rel, "resolves outside the bundle directory (" + real + ")");
    struct stat st;
    if (stat(real.c_str(), &st) != 0 || !S_ISREG(st.st_mode)) Fail(rel, "is not a regular file");
    if (uint64_t(st.st_size) > limit)
      Fail(rel, "is " + std::to_string(st.st_size) + " bytes, more than expected (" + std::to_string(limit) + ")");
    FILE* f = std::fopen(real.c_str(), "rb");
    if (!f) Fail(rel, std::string("cannot open (") + std::strerror(errno) + ")");
    out->resize(std::size_t(st.st_size));
    std::size_t got = out->empty() ? 0 : std::fread(out->data(), 1, out->size(), f);
    // A file that grew since stat() is caught by the byte count check of the caller.
    int extra = std::fgetc(f);
    std::fclose(f);
    if (got != out->size()) Fail(rel, "read failed (file shrank while reading?)");
    if (extra != EOF) out->push_back(uint8_t(extra));
    return true;
  }

 private:
  std::string root_, real_root_;
};

class MemSource : public BundleSource {
 public:
  MemSource(std::string label, std::map<std::string, std::vector<uint8_t>> files)
      : label_(std::move(label)), files_(std::move(files)) {}
  std::string Label() const override { return label_; }
  bool Read(const std::string& rel, uint64_t limit, std::vector<uint8_t>* out) const override {
    auto it = files_.find(rel);
    if (it == files_.end()) return false;
    if (it->second.size() > limit)
      Fail(rel, "is " + std::to_string(it->second.size()) + " bytes, more than expected (" + std::to_string(limit) + ")");
    *out = it->second;
    return true;
  }

 private:
  std::string label_;
  std::map<std::string, std::vector<uint8_t>> files_;
};

template <typename T>
T ReadLE(const uint8_t* p) {
  T v{};
  for (std::size_t i = 0; i < sizeof(T); ++i) v |= T(p[i]) << (8 * i);
  return v;
}

}  // namespace

std::vector<uint32_t> UInt32s(const RawArray& a) {
  std::vector<uint32_t> out(a.bytes->size() / 4);
  for (std::size_t i = 0; i < out.size(); ++i) out[i] = ReadLE<uint32_t>(&(*a.bytes)[4 * i]);
  return out;
}

std::vector<float> Float32s(const RawArray& a) {
  std::vector<float> out(a.bytes->size() / 4);
  for (std::size_t i = 0; i < out.size(); ++i) {
    const uint32_t u = ReadLE<uint32_t>(&(*a.bytes)[4 * i]);
    std::memcpy(&out[i], &u, 4);
  }
  return out;
}

namespace {

void CheckSkullTopology(const json& m, const Bundle& b) {
  const RawArray& faces = b.arrays.at("skull_faces");
  const RawArray& parts = b.arrays.at("skull_parts");
  if (faces.dtype != "uint32" || faces.shape.size() != 2 || faces.shape[1] != 3)
    Fail("skull_faces", "must be uint32 [F, 3]");
  if (parts.dtype != "uint8" || parts.shape.size() != 1) Fail("skull_parts", "must be uint8 [V]");
  uint64_t nv = uint64_t(parts.shape[0]);
  for (std::size_t i = 0; i + 4 <= faces.bytes->size(); i += 4) {
    uint32_t idx = ReadLE<uint32_t>(&(*faces.bytes)[i]);
    if (idx >= nv) Fail("skull_faces", "index " + std::to_string(idx) + " out of range for " + std::to_string(nv) + " skull vertices");
  }
  std::size_t nparts = m["part_names"].size();
  for (uint8_t p : *parts.bytes)
    if (p >= nparts) Fail("skull_parts", "label " + std::to_string(p) + " has no entry in part_names");
  auto declared = m.find("num_skull_vertices");
  if (declared != m.end() && declared->is_number_integer() && declared->get<int64_t>() != 0 &&
      uint64_t(declared->get<int64_t>()) != nv)
    Fail(kManifest, "num_skull_vertices is " + std::to_string(declared->get<int64_t>()) + " but skull_parts has " +
                        std::to_string(nv) + " entries");
  for (const TensorSpec& t : b.models.at("skull_decoder").outputs)
    if (t.name == "vertices" && t.dims.size() == 3 && t.dims[1] >= 0 && uint64_t(t.dims[1]) != nv)
      Fail("skull_decoder", "declares " + std::to_string(t.dims[1]) + " output vertices but skull_parts has " + std::to_string(nv));
}

// Optional per-vertex SD of the predicted skull: both arrays or neither, float32 [V], finite and >= 0.
void CheckSkullSd(const Bundle& b) {
  static const char* const keys[] = {"skull_sd_reg_mm", "skull_sd_fit_mm"};
  const bool has0 = b.arrays.count(keys[0]) != 0, has1 = b.arrays.count(keys[1]) != 0;
  if (!has0 && !has1) return;
  if (has0 != has1)
    Fail(kManifest, std::string("arrays ['") + keys[has0 ? 1 : 0] +
                        "'] missing: the skull uncertainty needs both ['skull_sd_reg_mm', 'skull_sd_fit_mm']");
  const int64_t nv = b.arrays.at("skull_parts").shape[0];
  for (const char* k : keys) {
    const RawArray& a = b.arrays.at(k);
    if (a.dtype != "float32" || a.shape.size() != 1 || a.shape[0] != nv) {
      std::string shape;  // as Python's list(a.shape)
      for (std::size_t i = 0; i < a.shape.size(); ++i) shape += (i ? ", " : "") + std::to_string(a.shape[i]);
      Fail(k, "must be float32 [" + std::to_string(nv) + "] (one SD per skull vertex), got " + a.dtype + " [" + shape + "]");
    }
    for (float v : Float32s(a))
      if (!std::isfinite(v) || v < 0) Fail(k, "must hold finite SDs >= 0 (mm)");
  }
}

int IntOr(const json& m, const char* key, int dflt) {
  auto it = m.find(key);
  return (it != m.end() && it->is_number_integer() && it->get<int64_t>() >= 0 && it->get<int64_t>() <= INT_MAX)
             ? int(it->get<int64_t>()) : dflt;
}

}  // namespace

std::unique_ptr<BundleSource> DirectorySource(const std::string& dir) { return std::make_unique<DirSource>(dir); }
std::unique_ptr<BundleSource> MemorySource(std::string label, std::map<std::string, std::vector<uint8_t>> files) {
  return std::make_unique<MemSource>(std::move(label), std::move(files));
}

Bundle LoadBundle(const std::string& path) {
  struct stat st;
  if (path.empty()) Fail("bundle", "no bundle path given");
  if (stat(path.c_str(), &st) != 0)
    Fail(path, "bundle not found (expected a directory or a .zip with manifest.json)");
  if (S_ISDIR(st.st_mode)) return LoadBundle(*DirectorySource(path));
  std::string base = path.substr(path.find_last_of('/') + 1);
  if (S_ISREG(st.st_mode) && base == kManifest) {
    std::string dir = path.size() > base.size() ? path.substr(0, path.size() - base.size() - 1) : ".";
    return LoadBundle(*DirectorySource(dir.empty() ? "/" : dir));
  }
  if (S_ISREG(st.st_mode)) {
    std::string lower = base;
    for (char& c : lower) c = char(std::tolower(static_cast<unsigned char>(c)));
    bool zip_ext = lower.size() > 4 && lower.compare(lower.size() - 4, 4, ".zip") == 0;
    unsigned char magic[4] = {0, 0, 0, 0};
    if (FILE* f = std::fopen(path.c_str(), "rb")) {
      if (std::fread(magic, 1, 4, f) != 4) magic[0] = 0;
      std::fclose(f);
    }
    bool zip_magic = magic[0] == 'P' && magic[1] == 'K' && ((magic[2] == 3 && magic[3] == 4) || (magic[2] == 5 && magic[3] == 6));
    if (zip_ext || zip_magic) return LoadBundle(*ZipFileSource(path));
  }
  Fail(path, "not a bundle (expected a directory or a .zip with manifest.json)");
}

Bundle LoadBundle(const BundleSource& src) {
  std::vector<uint8_t> raw;
  if (!src.Read(kManifest, 16u << 20, &raw)) Fail(src.Label() + "/" + kManifest, "missing");
  json m;
  // Nesting is bounded while parsing (the callback sees each container's depth before it is built), so
  // a manifest of 200k '[' is a clear error, not a stack overflow later in dump() or the checks.
  struct TooDeep {};
  const auto depth_limit = [](int depth, json::parse_event_t event, json&) {
    if ((event == json::parse_event_t::object_start || event == json::parse_event_t::array_start) && depth >= kMaxJsonDepth)
      throw TooDeep{};
    return true;
  };
  try {
    m = json::parse(raw.begin(), raw.end(), depth_limit);
  } catch (const TooDeep&) {
    Fail(kManifest, "nested more than " + std::to_string(kMaxJsonDepth) + " levels deep (arrays and objects)");
  } catch (const json::exception& e) {
    Fail(kManifest, std::string("not valid UTF-8 JSON (") + e.what() + ")");
  }
  if (!m.is_object()) Fail(kManifest, "must be a JSON object");
  auto schema = m.find("schema");
  if (schema == m.end() || !schema->is_string() || *schema != "cranio.bundle")
    Fail(kManifest, "schema is " + (schema == m.end() ? std::string("missing") : Dump(*schema)) + ", expected 'cranio.bundle'");
  auto sv = m.find("schema_version");
  if (sv == m.end() || !sv->is_number_integer() || sv->get<int64_t>() != 1)
    Fail(kManifest, "schema_version " + (sv == m.end() ? std::string("missing") : Dump(*sv)) +
                        " is not supported (this runtime reads version 1)");
  struct { const char* key; json::value_t type; const char* name; } required[] = {
      {"name", json::value_t::string, "str"}, {"version", json::value_t::string, "str"},
      {"files", json::value_t::array, "list"}, {"models", json::value_t::object, "dict"},
      {"arrays", json::value_t::object, "dict"}, {"part_names", json::value_t::array, "list"}};
  for (const auto& r : required) {
    auto it = m.find(r.key);
    if (it == m.end() || it->type() != r.type)
      Fail(kManifest, std::string("'") + r.key + "' is missing or not a " + r.name);
  }
  auto units = m.find("units");
  if (units != m.end() && (!units->is_string() || *units != "mm"))
    Fail(kManifest, "units " + Dump(*units) + " unsupported (mm expected)");
  Bundle b;
  BundleInfo& info = b.info;
  info.path = src.Label();
  info.schema_version = 1;
  info.name = m["name"].get<std::string>();
  info.version = m["version"].get<std::string>();
  if (m.contains("description") && m["description"].is_string()) info.description = m["description"].get<std::string>();
  info.units = "mm";
  info.num_shape = IntOr(m, "num_shape", 0);
  info.num_expression = IntOr(m, "num_expression", 0);
  info.num_skull_coeffs = IntOr(m, "num_skull_coeffs", 0);
  info.num_skull_vertices = IntOr(m, "num_skull_vertices", 0);
  // Defaults when the manifest names no threshold (the contract's values).
  info.detection_score = 0.5f; info.nms_iou = 0.3f; info.presence = 0.5f;
  if (m.contains("thresholds")) {
    const json& th = m["thresholds"];
    if (!th.is_object()) Fail(kManifest, "thresholds must map names to numbers in [0, 1], got " + Dump(th));
    for (auto it = th.begin(); it != th.end(); ++it) {
      const json& v = it.value();
      if (!v.is_number() || !std::isfinite(v.get<double>()) || v.get<double>() < 0 || v.get<double>() > 1)
        Fail(kManifest, "thresholds must map names to numbers in [0, 1], got " + Dump(th));
      float f = float(v.get<double>());
      if (it.key() == "detection_score") info.detection_score = f;
      else if (it.key() == "nms_iou") info.nms_iou = f;
      else if (it.key() == "presence") info.presence = f;
    }
  }
  const json& pn = m["part_names"];
  if (pn.empty()) Fail(kManifest, "part_names must be a non-empty list of strings");
  for (const json& n : pn) {
    if (!n.is_string() || n.get_ref<const std::string&>().empty())
      Fail(kManifest, "part_names must be a non-empty list of strings, got " + Dump(pn));
    info.part_names.push_back(n.get<std::string>());
  }

  // files: safe paths, unique, byte counts and SHA-256 verified on the bytes we keep.
  // Each verified file is read once and shared by the models/arrays that name it (no copies).
  std::map<std::string, std::shared_ptr<const std::vector<uint8_t>>> data;
  std::map<std::string, std::string> sha_of;
  const json& files = m["files"];
  uint64_t declared_total = 0;  // checked before any file is read
  for (const json& f : files)
    if (f.is_object() && f.contains("bytes") && IsUInt(f["bytes"]) && f["bytes"].get<uint64_t>() <= kMaxBundleFileBytes)
      declared_total += f["bytes"].get<uint64_t>();
  if (declared_total > kMaxBundleTotalBytes)
    Fail(kManifest, "files add up to " + std::to_string(declared_total) + " bytes, more than the total limit of " +
                        std::to_string(kMaxBundleTotalBytes) + " bytes");
  for (std::size_t i = 0; i < files.size(); ++i) {
    const json& f = files[i];
    std::string w = std::string(kManifest) + " files[" + std::to_string(i) + "]";
    if (!f.is_object()) Fail(w, "must be an object {path, sha256, bytes}");
    std::string rel = CheckRelPath(w, f.contains("path") ? f["path"] : json());
    if (rel == kManifest) Fail(w, "manifest.json cannot list itself");
    if (data.count(rel)) Fail(w, "duplicate path '" + rel + "'");
    json sha = f.contains("sha256") ? f["sha256"] : json();
    json nbytes = f.contains("bytes") ? f["bytes"] : json();
    bool sha_ok = sha.is_string() && sha.get_ref<const std::string&>().size() == 64;
    if (sha_ok)
      for (char c : sha.get_ref<const std::string&>()) sha_ok = sha_ok && ((c >= '0' && c <= '9') || (c >= 'a' && c <= 'f'));
    if (!sha_ok) Fail(rel, "sha256 in the manifest must be 64 lowercase hex digits, got " + Dump(sha));
    if (!IsUInt(nbytes) || nbytes.get<uint64_t>() > kMaxBundleFileBytes)
      Fail(rel, "byte count in the manifest must be an integer in [0, " + std::to_string(kMaxBundleFileBytes) + "], got " + Dump(nbytes));
    uint64_t n = nbytes.get<uint64_t>();
    std::vector<uint8_t> blob;
    if (!src.Read(rel, n, &blob)) Fail(rel, "listed in the manifest but missing from the bundle (" + src.Label() + ")");
    if (blob.size() != n)
      Fail(rel, "is " + std::to_string(blob.size()) + " bytes, manifest says " + std::to_string(n) + " (truncated or replaced?)");
    std::string digest = Sha256Hex(blob.data(), blob.size());
    if (digest != sha.get<std::string>())
      Fail(rel, "SHA-256 mismatch: file has " + digest + ", manifest says " + sha.get<std::string>() + " (tampered or corrupt)");
    info.total_bytes += n;
    info.num_files += 1;
    sha_of[rel] = digest;
    data.emplace(rel, std::make_shared<const std::vector<uint8_t>>(std::move(blob)));
  }

  // models
  const json& models = m["models"];
  for (auto it = models.begin(); it != models.end(); ++it) {
    std::string w = std::string(kManifest) + " models." + it.key();
    const json& spec = it.value();
    if (!spec.is_object()) Fail(w, "must be an object {file, inputs, outputs}");
    ModelSpec ms;
    ms.key = it.key();
    ms.file = CheckRelPath(w + ".file", spec.contains("file") ? spec["file"] : json());
    if (!data.count(ms.file)) Fail(w, "file '" + ms.file + "' is not listed in 'files' (so it is not checksummed)");
    ms.inputs = TensorSpecs(w + ".inputs", spec.contains("inputs") ? spec["inputs"] : json());
    ms.outputs = TensorSpecs(w + ".outputs", spec.contains("outputs") ? spec["outputs"] : json());
    const auto& model = *data[ms.file];
    const std::string external = OnnxExternalData(model.data(), model.size());
    if (!external.empty()) Fail(ms.file, "model '" + ms.key + "' " + external);
    b.model_bytes[ms.key] = data[ms.file];
    ModelInfo mi;
    mi.name = ms.key;
    mi.file = ms.file;
    mi.sha256 = sha_of[ms.file];
    mi.bytes = data[ms.file]->size();
    for (auto& t : ms.inputs) mi.inputs.push_back(t.name);
    for (auto& t : ms.outputs) mi.outputs.push_back(t.name);
    info.models.push_back(mi);
    b.models.emplace(ms.key, std::move(ms));
  }
  for (const char* k : kRequiredModels)
    if (!b.models.count(k)) Fail(kManifest, std::string("model '") + k + "' is required but missing");

  // arrays
  const json& arrays = m["arrays"];
  for (auto it = arrays.begin(); it != arrays.end(); ++it) {
    std::string w = std::string(kManifest) + " arrays." + it.key();
    const json& spec = it.value();
    if (!spec.is_object()) Fail(w, "must be an object {file, dtype, shape}");
    RawArray a;
    a.key = it.key();
    a.file = CheckRelPath(w + ".file", spec.contains("file") ? spec["file"] : json());
    if (!data.count(a.file)) Fail(w, "file '" + a.file + "' is not listed in 'files' (so it is not checksummed)");
    json dtype = spec.contains("dtype") ? spec["dtype"] : json();
    if (!dtype.is_string() || !ItemSize(dtype.get<std::string>()))
      Fail(a.file, "dtype " + Dump(dtype) + " is not one of [float32, uint32, uint8]");
    a.dtype = dtype.get<std::string>();
    json shape = spec.contains("shape") ? spec["shape"] : json();
    const std::string shape_rule = "shape must be a list of at most 32 integers in [0, " + std::to_string(kMaxDim) + "], got ";
    if (!shape.is_array() || shape.size() > 32) Fail(a.file, shape_rule + Dump(shape));
    uint64_t expect = uint64_t(ItemSize(a.dtype));
    bool overflow = false;
    for (const json& d : shape) {
      if (!IsUInt(d) || d.get<uint64_t>() > kMaxDim) Fail(a.file, shape_rule + Dump(shape));
      uint64_t v = d.get<uint64_t>();
      if (v && expect > UINT64_MAX / v) overflow = true; else expect *= v;
      a.shape.push_back(int64_t(v));
    }
    const auto& bytes = *data[a.file];
    if (overflow || bytes.size() != expect)
      Fail(a.file, "is " + std::to_string(bytes.size()) + " bytes but " + a.dtype + " " + Dump(shape) + " needs " +
                       (overflow ? std::string("more than 2^64") : std::to_string(expect)));
    a.bytes = data[a.file];
    info.arrays.push_back({a.key, a.file, a.dtype, a.shape});
    b.arrays.emplace(a.key, std::move(a));
  }
  for (const char* k : kRequiredArrays)
    if (!b.arrays.count(k)) Fail(kManifest, std::string("array '") + k + "' is required but missing");
  CheckSkullTopology(m, b);
  CheckSkullSd(b);
  info.manifest_json = m.dump(2);
  return b;
}

}  // namespace cranio
