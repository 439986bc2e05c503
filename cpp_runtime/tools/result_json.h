// The CLI's JSON documents (schema cranio.result v1, docs/result_schema.md): a tools-library concern, not
// the library's API (cranio.h). Written with nlohmann-json in the Python CLI's key order; the parity contract
// is the values (docs/contract.md "JSON documents"): float32 numbers parse back bit for bit, the text is
// nlohmann's (separators, digits) and need not equal Python's json.dumps byte for byte.
#pragma once

#include <string>
#include <utility>
#include <vector>

#include "cranio/cranio.h"

namespace cranio_tools {

// Files written for one face, named in its result entry: "outputs": {"skull": ..., "parts": {...}}.
struct FaceOutputs {
  std::string skull;
  std::vector<std::pair<std::string, std::string>> parts;   // (part name, file name)
  bool with_parts = false;                                  // emit "parts" (cranio predict --parts)
  std::vector<std::pair<std::string, std::string>> render;  // (view, file name): "render" when non-empty (--render)
};

// What a result document says about its input and the files written for the input as a whole.
struct ResultInput {
  std::string name;            // "input"
  std::string type = "image";  // "input_type": "image" (photo) or "scan" (face scan: no image_size)
  int width = 0, height = 0;   // "image_size" [W, H] (images)
  std::string overlay;         // non-empty: top-level "outputs": {"overlay": overlay} (cranio predict --overlay)
};

// The result document of one input (indent < 0: one line). Throws cranio::Error(kRuntime) for a
// non-finite number (a bug upstream: never invalid JSON).
std::string ResultJson(const ResultInput& input, const cranio::BundleInfo& bundle, const std::vector<cranio::Face>& faces,
                       const std::vector<FaceOutputs>& outputs, int indent = -1);
// The one-line record (`predict --json`) for an input that could not be read or written.
std::string ErrorJson(const std::string& input, const std::string& message);

}  // namespace cranio_tools
