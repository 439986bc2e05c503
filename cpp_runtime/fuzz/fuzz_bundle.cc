// libFuzzer target: the bundle loader (and, for inputs starting with "PK", the zip reader) (manifest.json parsing and every validation rule) on an in-memory
// bundle whose manifest is the fuzz input; every input also goes through the ONNX external-data walk
// (cranio::OnnxExternalData, protobuf wire format). The other files are fixed small arrays, so inputs derived from
// the seed manifest (which has their correct SHA-256) reach the array and topology checks too.
#include <cstdint>
#include <map>
#include <string>
#include <vector>

#include "bundle.h"

namespace {
std::map<std::string, std::vector<uint8_t>> Files() {
  std::vector<uint8_t> faces = {0, 0, 0, 0, 1, 0, 0, 0, 2, 0, 0, 0};  // uint32 [1,3]
  std::vector<uint8_t> parts = {0, 1, 3};                           // uint8 [3]
  std::vector<uint8_t> model(16, 0x08);                             // not parsed by the loader
  return {{"skull_faces.u32", faces}, {"skull_parts.u8", parts}, {"m.onnx", model}};
}
}  // namespace

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  volatile std::size_t sink = cranio::OnnxExternalData(data, size).size();
  (void)sink;
  if (size >= 2 && data[0] == 'P' && data[1] == 'K') {  // a zipped bundle: the zip reader + loader
    try {
      cranio::Bundle b = cranio::LoadBundle(*cranio::ZipMemorySource("fuzz.zip", std::vector<uint8_t>(data, data + size)));
      (void)b;
    } catch (const cranio::Error&) {
    }
    return 0;
  }
  static const std::map<std::string, std::vector<uint8_t>> base = Files();
  auto files = base;
  files["manifest.json"] = std::vector<uint8_t>(data, data + size);
  auto src = cranio::MemorySource("fuzz", std::move(files));
  try {
    cranio::Bundle b = cranio::LoadBundle(*src);
    (void)b;
  } catch (const cranio::Error&) {
    // Rejections are the expected outcome; crashes, leaks and UB are what the fuzzer looks for.
  }
  return 0;
}
