// Result documents (schema cranio.result v1) in the Python runtime's exact layout (sdk/cranio/result_json.py,
// Face.to_dict): float32 values are widened to double and printed with Python's repr, so they round-trip.
#include "cranio/cranio.h"
#include "pyjson.h"

namespace cranio {
namespace {

using pyjson::Json;

Json Floats(const float* p, std::size_t n) {
  Json a = Json::array();
  for (std::size_t i = 0; i < n; ++i) a.push_back(double(p[i]));
  return a;
}

Json Rows(const float* p, std::size_t rows, std::size_t cols) {
  Json a = Json::array();
  for (std::size_t r = 0; r < rows; ++r) a.push_back(Floats(p + r * cols, cols));
  return a;
}

Json FaceDict(const Face& f) {
  Json d = Json::object();
  if (!f.from_scan) {  // scans have no image-space detection
    d["box"] = Floats(f.box.data(), 4);
    d["score"] = double(f.score);
    d["keypoints"] = Rows(f.keypoints.data(), 6, 2);
    d["landmarks"] = Rows(f.landmarks.data(), f.landmarks.size() / 3, 3);
    d["presence"] = double(f.presence);
    if (!f.detector.empty()) d["detector"] = f.detector;
    d["recropped"] = f.recropped;
    if (f.has_iris) {
      Json iris = Json::object();
      iris["right"] = Floats(f.iris.data(), 3);
      iris["left"] = Floats(f.iris.data() + 3, 3);
      d["iris"] = iris;
    }
    if (f.in_image >= 0) {
      d["in_image"] = double(f.in_image);
      d["truncated"] = f.truncated();
    }
  }
  const FaceParams& p = f.face_params;
  Json fp = Json::object();
  fp["shape"] = Floats(p.shape.data(), p.shape.size());
  fp["expression"] = Floats(p.expression.data(), p.expression.size());
  fp["jaw"] = Floats(&p.jaw, 1);
  fp["rotation"] = Floats(p.rotation.data(), 3);
  fp["translation"] = Floats(p.translation.data(), 3);
  fp["scale"] = Floats(&p.scale, 1);
  d["face_params"] = fp;
  d["skull_coeffs"] = Floats(f.skull_coeffs.data(), f.skull_coeffs.size());
  if (f.has_skull_sd() && f.skull_sd_mm >= 0) d["skull_sd_mm"] = f.skull_sd_mm;
  if (f.from_scan) {
    d["skull_frame"] = "scan";
    d["scan_fit"] = Json::object({{"residual_mm", f.scan_fit.residual_mm}, {"inlier_fraction", f.scan_fit.inlier_fraction},
                                  {"plausible", f.scan_fit.plausible}, {"mahalanobis", f.scan_fit.mahalanobis},
                                  {"mahalanobis_limit", f.scan_fit.mahalanobis_limit}});
  }
  return d;
}

}  // namespace

std::string ResultJson(const std::string& input, int width, int height, const BundleInfo& bundle,
                       const std::vector<Face>& faces, const std::vector<FaceOutputs>& outputs, int indent) {
  return ResultJson(ResultInput{input, "image", width, height, ""}, bundle, faces, outputs, indent);
}

std::string ResultJson(const ResultInput& in, const BundleInfo& bundle, const std::vector<Face>& faces,
                       const std::vector<FaceOutputs>& outputs, int indent) {
  const std::string& input = in.name;
  Json d = Json::object();
  d["schema"] = "cranio.result";
  d["schema_version"] = 1;
  d["input"] = input;
  d["input_type"] = in.type;
  if (in.type == "image") d["image_size"] = Json::array({in.width, in.height});
  d["bundle"] = Json::object({{"name", bundle.name}, {"version", bundle.version}});
  Json fl = Json::array();
  for (std::size_t i = 0; i < faces.size(); ++i) {
    Json fd = FaceDict(faces[i]);
    Json out = Json::object();
    if (i < outputs.size()) {
      out["skull"] = outputs[i].skull;
      if (outputs[i].with_parts) {
        Json parts = Json::object();
        for (const auto& kv : outputs[i].parts) parts[kv.first] = kv.second;
        out["parts"] = parts;
      }
      if (!outputs[i].render.empty()) {
        Json views = Json::object();
        for (const auto& kv : outputs[i].render) views[kv.first] = kv.second;
        out["render"] = views;
      }
    }
    fd["outputs"] = out;
    fl.push_back(fd);
  }
  d["faces"] = fl;
  if (!in.overlay.empty()) d["outputs"] = Json::object({{"overlay", in.overlay}});
  try {
    return pyjson::Dumps(d, indent);
  } catch (const std::invalid_argument& e) {  // NaN/inf: a bug upstream, never invalid JSON
    throw Error(ErrorCode::kRuntime, input + ": result contains a non-finite number (" + e.what() + ")");
  }
}

std::string ErrorJson(const std::string& input, const std::string& message) {
  Json d = Json::object();
  d["schema"] = "cranio.result";
  d["schema_version"] = 1;
  d["input"] = input;
  d["error"] = message;
  d["faces"] = Json::array();
  return pyjson::Dumps(d, -1);
}

}  // namespace cranio
