// Bundle loader: the fixture bundle loads; every tamper case fails with a message naming file and problem.
#include <gtest/gtest.h>

#include "bundle.h"
#include "test_util.h"

using namespace cranio_test;
using cranio::Error;
using cranio::ErrorCode;

namespace {

// Runs LoadBundle and returns the error message ("" if it loaded).
std::string LoadError(const fs::path& p) {
  try {
    cranio::LoadBundle(p.string());
    return "";
  } catch (const Error& e) {
    EXPECT_EQ(e.code(), ErrorCode::kBundle) << e.what();
    return e.what();
  }
}

#define EXPECT_HAS(msg, part) EXPECT_NE(std::string(msg).find(part), std::string::npos) << "message: " << (msg)

}  // namespace

TEST(Bundle, FixtureLoads) {
  BundleCopy b;
  cranio::Bundle bundle = cranio::LoadBundle(b.path().string());
  EXPECT_EQ(bundle.info.name, "test-fixture");
  EXPECT_EQ(bundle.info.schema_version, 1);
  EXPECT_EQ(bundle.info.part_names.size(), 4u);
  for (const char* k : {"detector", "landmarker", "face_fit", "skull_regressor", "skull_decoder"})
    EXPECT_TRUE(bundle.models.count(k)) << k;
  EXPECT_EQ(bundle.arrays.at("skull_parts").bytes->size(), size_t(bundle.arrays.at("skull_parts").shape[0]));
  EXPECT_GT(bundle.info.total_bytes, 0u);
  // Loading through the manifest path works too.
  EXPECT_EQ(LoadError(b.path() / "manifest.json"), "");
}

TEST(Bundle, MemorySourceLoads) {
  BundleCopy b;
  std::map<std::string, std::vector<uint8_t>> files;
  for (const auto& e : fs::directory_iterator(b.path())) files[e.path().filename().string()] = ReadBytes(e.path());
  auto src = cranio::MemorySource("memory", files);
  EXPECT_EQ(cranio::LoadBundle(*src).info.name, "test-fixture");
}

TEST(Bundle, MissingPathAndManifest) {
  EXPECT_HAS(LoadError("/nonexistent/bundle"), "bundle not found");
  BundleCopy b;
  fs::remove(b.path() / "manifest.json");
  EXPECT_HAS(LoadError(b.path()), "manifest.json: missing");
}

TEST(Bundle, ZippedBundlesLoadAndAreChecked) {
  const fs::path dir = FixtureBundle();
  const fs::path flat = dir.string() + ".zip", nested = dir.string() + ".nested.zip";
  EXPECT_EQ(LoadError(flat), "");
  EXPECT_EQ(LoadError(nested), "");
  cranio::Bundle a = cranio::LoadBundle(flat.string()), b = cranio::LoadBundle(dir.string());
  EXPECT_EQ(*a.model_bytes.at("detector"), *b.model_bytes.at("detector"));
  EXPECT_EQ(*a.arrays.at("skull_faces").bytes, *b.arrays.at("skull_faces").bytes);

  BundleCopy tmp;
  const fs::path t = tmp.path().parent_path();
  auto zip = ReadBytes(flat);
  auto cut = std::vector<uint8_t>(zip.begin(), zip.begin() + long(zip.size() / 2));
  WriteBytes(t / "cut.zip", cut);
  EXPECT_HAS(LoadError(t / "cut.zip"), "not a readable zip archive");
  // Flip one byte inside the stored (uncompressed) archive's data: the CRC-32 catches it.
  auto stored = ReadBytes(nested);
  stored[200] ^= 0x20;
  WriteBytes(t / "crc.zip", stored);
  std::string e = LoadError(t / "crc.zip");
  EXPECT_TRUE(e.find("CRC-32 mismatch") != std::string::npos || e.find("SHA-256") != std::string::npos ||
              e.find("JSON") != std::string::npos || e.find("zip") != std::string::npos) << e;
  WriteBytes(t / "empty.zip", {'P', 'K', 5, 6, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0});
  EXPECT_HAS(LoadError(t / "empty.zip"), "no manifest.json at the top level or in a single top-level folder");
  WriteBytes(t / "junk.zip", {'n', 'o', 'p', 'e'});
  EXPECT_HAS(LoadError(t / "junk.zip"), "not a readable zip archive");
  // From memory (e.g. an Android asset), the same checks.
  EXPECT_EQ(cranio::LoadBundle(*cranio::ZipMemorySource("asset.zip", zip)).info.name, "test-fixture");
}

TEST(Bundle, InvalidJsonAndSchema) {
  BundleCopy b;
  WriteBytes(b.path() / "manifest.json", {'{', '"', 'a'});
  EXPECT_HAS(LoadError(b.path()), "not valid UTF-8 JSON");
  WriteBytes(b.path() / "manifest.json", {'[', ']'});
  EXPECT_HAS(LoadError(b.path()), "must be a JSON object");
  BundleCopy c;
  ojson m = c.Manifest();
  m["schema"] = "other";
  c.SetManifest(m);
  EXPECT_HAS(LoadError(c.path()), "expected 'cranio.bundle'");
  m["schema"] = "cranio.bundle";
  m["schema_version"] = 2;
  c.SetManifest(m);
  EXPECT_HAS(LoadError(c.path()), "schema_version 2 is not supported");
  m["schema_version"] = 1;
  m.erase("models");
  c.SetManifest(m);
  EXPECT_HAS(LoadError(c.path()), "'models' is missing");
}

TEST(Bundle, ThresholdsAndUnits) {
  BundleCopy b;
  ojson m = b.Manifest();
  m["thresholds"]["presence"] = 1.5;
  b.SetManifest(m);
  EXPECT_HAS(LoadError(b.path()), "thresholds must map names to numbers in [0, 1]");
  m["thresholds"]["presence"] = 0.5;
  m["units"] = "cm";
  b.SetManifest(m);
  EXPECT_HAS(LoadError(b.path()), "units \"cm\" unsupported");
}

TEST(Bundle, UnsafePathsAreRefused) {
  for (const char* bad : {"../evil.onnx", "/etc/passwd", "a/../../b", "C:/x.onnx", "a\\b.onnx", "./x", "dir/"}) {
    BundleCopy b;
    ojson m = b.Manifest();
    m["files"][0]["path"] = bad;
    b.SetManifest(m);
    EXPECT_HAS(LoadError(b.path()), "unsafe path") << bad;
  }
}

TEST(Bundle, SymlinkOutsideBundleIsRefused) {
  BundleCopy b;
  ojson m = b.Manifest();
  std::string rel = m["files"][0]["path"];
  fs::path outside = b.path().parent_path() / "outside.bin";
  fs::copy_file(b.path() / rel, outside);
  fs::remove(b.path() / rel);
  fs::create_symlink(outside, b.path() / rel);
  EXPECT_HAS(LoadError(b.path()), "resolves outside the bundle directory");
}

TEST(Bundle, ChecksumSizeAndMissingFile) {
  {
    BundleCopy b;
    auto bytes = ReadBytes(b.path() / "skull_faces.u32");
    bytes[5] ^= 0x40;  // same size, different content
    WriteBytes(b.path() / "skull_faces.u32", bytes);
    std::string e = LoadError(b.path());
    EXPECT_HAS(e, "skull_faces.u32: SHA-256 mismatch");
    EXPECT_HAS(e, "tampered or corrupt");
  }
  {
    BundleCopy b;
    auto bytes = ReadBytes(b.path() / "face_fit.onnx");
    bytes.resize(bytes.size() / 2);
    WriteBytes(b.path() / "face_fit.onnx", bytes);
    EXPECT_HAS(LoadError(b.path()), "face_fit.onnx: is " + std::to_string(bytes.size()) + " bytes, manifest says");
  }
  {
    BundleCopy b;
    fs::remove(b.path() / "landmarker.onnx");
    EXPECT_HAS(LoadError(b.path()), "landmarker.onnx: listed in the manifest but missing");
  }
  {
    BundleCopy b;
    auto bytes = ReadBytes(b.path() / "skull_parts.u8");
    bytes.push_back(0);  // larger than the manifest says: refused before reading it all
    WriteBytes(b.path() / "skull_parts.u8", bytes);
    EXPECT_HAS(LoadError(b.path()), "more than expected");
  }
  {
    BundleCopy b;
    ojson m = b.Manifest();
    m["files"][0]["sha256"] = "ABC";
    b.SetManifest(m);
    EXPECT_HAS(LoadError(b.path()), "must be 64 lowercase hex digits");
  }
  {
    BundleCopy b;
    ojson m = b.Manifest();
    m["files"].push_back(m["files"][0]);
    b.SetManifest(m);
    EXPECT_HAS(LoadError(b.path()), "duplicate path");
  }
}

TEST(Bundle, ModelsAndArraysMustBeListedAndConsistent) {
  {
    BundleCopy b;
    ojson m = b.Manifest();
    ojson files = ojson::array();
    for (auto& f : m["files"])
      if (f["path"] != "skull_decoder.onnx") files.push_back(f);
    m["files"] = files;
    b.SetManifest(m);
    EXPECT_HAS(LoadError(b.path()), "is not listed in 'files' (so it is not checksummed)");
  }
  {
    BundleCopy b;
    ojson m = b.Manifest();
    m["models"].erase("face_fit");
    b.SetManifest(m);
    EXPECT_HAS(LoadError(b.path()), "model 'face_fit' is required but missing");
  }
  {
    BundleCopy b;
    ojson m = b.Manifest();
    m["arrays"]["skull_faces"]["shape"][0] = m["arrays"]["skull_faces"]["shape"][0].get<int>() + 1;
    b.SetManifest(m);
    EXPECT_HAS(LoadError(b.path()), "skull_faces.u32: is ");
  }
  {
    BundleCopy b;
    ojson m = b.Manifest();
    m["arrays"]["skull_parts"]["dtype"] = "float64";
    b.SetManifest(m);
    EXPECT_HAS(LoadError(b.path()), "dtype \"float64\" is not one of");
  }
  {
    BundleCopy b;
    ojson m = b.Manifest();
    m["arrays"]["skull_faces"]["shape"] = ojson::array({-1, 3});
    b.SetManifest(m);
    EXPECT_HAS(LoadError(b.path()), "shape must be a list of at most 32 integers in [0, 2147483647]");
    m["arrays"]["skull_faces"]["shape"] = ojson::array({uint64_t(1) << 31, 3});  // as Python's MAX_DIM
    b.SetManifest(m);
    EXPECT_HAS(LoadError(b.path()), "shape must be a list of at most 32 integers in [0, 2147483647]");
    m["arrays"]["skull_faces"]["shape"] = ojson::array({1, 3});
    m["models"]["skull_decoder"]["inputs"][0]["shape"] = ojson::array({uint64_t(1) << 40});
    b.SetManifest(m);
    EXPECT_HAS(LoadError(b.path()), "must be a list of ints in [0, 2147483647] or symbolic names");
  }
  {
    BundleCopy b;
    ojson m = b.Manifest();
    m["models"]["detector"]["inputs"][0]["dtype"] = "int64";
    b.SetManifest(m);
    EXPECT_HAS(LoadError(b.path()), "is not one of [float32, uint32, uint8]");
  }
}

TEST(Bundle, SkullTopologyIsChecked) {
  BundleCopy b;
  auto bytes = ReadBytes(b.path() / "skull_faces.u32");
  bytes[0] = 0xFF; bytes[1] = 0xFF; bytes[2] = 0x00; bytes[3] = 0x00;  // index 65535: out of range
  WriteBytes(b.path() / "skull_faces.u32", bytes);
  b.RefreshChecksum("skull_faces.u32");
  EXPECT_HAS(LoadError(b.path()), "skull_faces: index 65535 out of range");
  BundleCopy c;
  auto parts = ReadBytes(c.path() / "skull_parts.u8");
  parts[0] = 9;
  WriteBytes(c.path() / "skull_parts.u8", parts);
  c.RefreshChecksum("skull_parts.u8");
  EXPECT_HAS(LoadError(c.path()), "skull_parts: label 9 has no entry in part_names");
}

TEST(Bundle, ModelIoIsCheckedAgainstOnnxRuntime) {
  {
    BundleCopy b;
    ojson m = b.Manifest();
    m["models"]["face_fit"]["inputs"][0]["name"] = "points";
    b.SetManifest(m);
    cranio::PredictorOptions cfg = b.Options();
    try {
      cranio::Predictor::Create(cfg);
      FAIL() << "expected an error";
    } catch (const Error& e) {
      EXPECT_HAS(e.what(), "face_fit.onnx: inputs are ['landmarks'] in the ONNX model but ['points'] in the manifest");
    }
  }
  {
    BundleCopy b;
    ojson m = b.Manifest();
    m["models"]["landmarker"]["inputs"][1]["dtype"] = "uint8";
    b.SetManifest(m);
    cranio::PredictorOptions cfg = b.Options();
    EXPECT_THROW(cranio::Predictor::Create(cfg), Error);
  }
  {
    // A model file that is not ONNX at all (checksum refreshed): ONNX Runtime's refusal is reported.
    BundleCopy b;
    WriteBytes(b.path() / "skull_regressor.onnx", {'n', 'o', 't', ' ', 'o', 'n', 'n', 'x'});
    b.RefreshChecksum("skull_regressor.onnx");
    cranio::PredictorOptions cfg = b.Options();
    try {
      cranio::Predictor::Create(cfg);
      FAIL() << "expected an error";
    } catch (const Error& e) {
      EXPECT_HAS(e.what(), "skull_regressor.onnx: ONNX Runtime cannot load model 'skull_regressor'");
    }
  }
}

// Issue #14: limits that keep a hostile bundle from exhausting memory or the stack.
TEST(Bundle, ZipEntriesHaveATotalSizeLimit) {
  auto zip = ReadBytes(FixtureBundle() + ".zip");
  // Declare two central-directory entries as ~1 GiB each (each within the per-file limit): refused from
  // the directory alone, before anything is inflated.
  int patched = 0;
  for (std::size_t i = 0; i + 46 <= zip.size() && patched < 2; ++i)
    if (zip[i] == 'P' && zip[i + 1] == 'K' && zip[i + 2] == 1 && zip[i + 3] == 2) {
      for (int k = 0; k < 4; ++k) zip[i + 24 + std::size_t(k)] = k == 3 ? 0x3f : 0xff;  // 0x3fffffff bytes
      ++patched;
    }
  ASSERT_EQ(patched, 2);
  try {
    cranio::LoadBundle(*cranio::ZipMemorySource("bomb.zip", zip));
    ADD_FAILURE() << "loaded";
  } catch (const Error& e) {
    EXPECT_EQ(e.code(), ErrorCode::kBundle);
    EXPECT_HAS(e.what(), "more than the total limit of 1073741824 bytes");
  }
}

TEST(Bundle, ManifestByteCountsHaveATotalLimit) {
  BundleCopy b;
  ojson m = b.Manifest();
  for (int i = 0; i < 2; ++i) m["files"].push_back({{"path", "pad" + std::to_string(i)}, {"sha256", std::string(64, '0')}, {"bytes", 1 << 30}});
  b.SetManifest(m);
  EXPECT_HAS(LoadError(b.path()), "more than the total limit");
}

TEST(Bundle, DeeplyNestedManifestIsAnErrorNotAStackOverflow) {
  BundleCopy b;
  std::string deep = "{\"schema\": \"cranio.bundle\", \"x\": " + std::string(200000, '[') + std::string(200000, ']') + "}";
  WriteBytes(b.path() / "manifest.json", std::vector<uint8_t>(deep.begin(), deep.end()));
  EXPECT_HAS(LoadError(b.path()), "manifest.json: nested more than 64 levels deep");
  // 64 levels still parse (and then fail on content, not nesting)
  std::string ok = std::string(63, '[') + "{}" + std::string(63, ']');
  WriteBytes(b.path() / "manifest.json", std::vector<uint8_t>(ok.begin(), ok.end()));
  EXPECT_HAS(LoadError(b.path()), "must be a JSON object");
}

TEST(Bundle, ManifestWithUtf8BomLoads) {  // as the Python runtime (utf-8-sig)
  BundleCopy b;
  auto raw = ReadBytes(b.path() / "manifest.json");
  raw.insert(raw.begin(), {0xEF, 0xBB, 0xBF});
  WriteBytes(b.path() / "manifest.json", raw);
  EXPECT_EQ(LoadError(b.path()), "");
}

namespace {
// The ModelProto field `graph` (7) holding one initializer (5) whose weights live in external data:
// appended to a model's bytes, protobuf merges it into the model's graph.
std::vector<uint8_t> ExternalInitializer(bool via_location_enum_only) {
  std::vector<uint8_t> tensor = {0x08, 0x01, 0x10, 0x01, 0x42, 0x01, 'w'};  // dims [1], FLOAT, name "w"
  if (!via_location_enum_only) {
    std::vector<uint8_t> entry = {0x0a, 8, 'l', 'o', 'c', 'a', 't', 'i', 'o', 'n', 0x12, 11};
    for (char c : std::string("weights.bin")) entry.push_back(uint8_t(c));
    tensor.push_back(0x6a);  // external_data (13)
    tensor.push_back(uint8_t(entry.size()));
    tensor.insert(tensor.end(), entry.begin(), entry.end());
  }
  tensor.insert(tensor.end(), {0x70, 0x01});  // data_location (14) = EXTERNAL
  std::vector<uint8_t> graph = {0x2a, uint8_t(tensor.size())};
  graph.insert(graph.end(), tensor.begin(), tensor.end());
  std::vector<uint8_t> model = {0x3a, uint8_t(graph.size())};
  model.insert(model.end(), graph.begin(), graph.end());
  return model;
}
}  // namespace

TEST(Bundle, OnnxExternalDataIsRefused) {
  BundleCopy b;
  auto model = ReadBytes(b.path() / "skull_decoder.onnx");
  EXPECT_EQ(cranio::OnnxExternalData(model.data(), model.size()), "");
  for (bool enum_only : {false, true}) {
    auto tampered = model;
    auto extra = ExternalInitializer(enum_only);
    tampered.insert(tampered.end(), extra.begin(), extra.end());
    const std::string why = cranio::OnnxExternalData(tampered.data(), tampered.size());
    EXPECT_HAS(why, "keeps tensor 'w' in ONNX external data");
    if (!enum_only) {
      EXPECT_HAS(why, "('weights.bin')");
    }
    WriteBytes(b.path() / "skull_decoder.onnx", tampered);
    b.RefreshChecksum("skull_decoder.onnx");  // checksummed: the refusal is about the external bytes
    EXPECT_HAS(LoadError(b.path()), "skull_decoder.onnx: model 'skull_decoder' keeps tensor 'w' in ONNX external data");
  }
  // Malformed protobuf is left to ONNX Runtime (its own message), never read past the end.
  std::vector<uint8_t> junk = {0x3a, 0x7f, 0x2a};
  EXPECT_EQ(cranio::OnnxExternalData(junk.data(), junk.size()), "");
}
