// Result documents (schema cranio.result v1) with the Python runtime's keys and order (sdk/cranio/result_json.py,
// Face.to_dict); float32 values are widened to double, which nlohmann prints shortest-round-trip.
#include "result_json.h"

#include "json_write.h"

namespace cranio_tools {
namespace {

using cranio::Face;
using cranio::json_write::Finite;
using cranio::json_write::Floats;
using cranio::json_write::Json;
using cranio::json_write::Rows;

Json FaceDict(const Face& f) {
  Json d = Json::object();
  if (!f.from_scan) {  // scans have no image-space detection
    d["box"] = Floats(f.box.data(), 4, "box");
    d["score"] = Finite(double(f.score), "score");
    d["keypoints"] = Rows(f.keypoints.data(), 6, 2, "keypoints");
    d["landmarks"] = Rows(f.landmarks.data(), f.landmarks.size() / 3, 3, "landmarks");
    d["presence"] = Finite(double(f.presence), "presence");
    if (!f.detector.empty()) d["detector"] = f.detector;
    d["recropped"] = f.recropped;
    if (f.has_iris) {
      Json iris = Json::object();
      iris["right"] = Floats(f.iris.data(), 3, "iris");
      iris["left"] = Floats(f.iris.data() + 3, 3, "iris");
      d["iris"] = iris;
    }
    if (f.in_image >= 0) {
      d["in_image"] = Finite(double(f.in_image), "in_image");
      d["truncated"] = f.truncated();
    }
  }
  if (f.has_face_params) {  // omitted when not computed (PredictorOptions::output_face_params false), as Face.to_dict
    const cranio::FaceParams& p = f.face_params;
    Json fp = Json::object();
    fp["shape"] = Floats(p.shape.data(), p.shape.size(), "face_params.shape");
    fp["expression"] = Floats(p.expression.data(), p.expression.size(), "face_params.expression");
    fp["jaw"] = Floats(&p.jaw, 1, "face_params.jaw");
    fp["rotation"] = Floats(p.rotation.data(), 3, "face_params.rotation");
    fp["translation"] = Floats(p.translation.data(), 3, "face_params.translation");
    fp["scale"] = Floats(&p.scale, 1, "face_params.scale");
    d["face_params"] = fp;
  }
  if (f.has_skull) d["skull_coeffs"] = Floats(f.skull_coeffs.data(), f.skull_coeffs.size(), "skull_coeffs");
  if (f.has_skull_sd() && f.skull_sd_mm >= 0) d["skull_sd_mm"] = Finite(f.skull_sd_mm, "skull_sd_mm");
  if (f.from_scan) {
    const Face::ScanFit& s = f.scan_fit;
    d["skull_frame"] = "scan";
    d["scan_fit"] = Json::object({{"residual_mm", Finite(s.residual_mm, "scan_fit.residual_mm")},
                                  {"inlier_fraction", Finite(s.inlier_fraction, "scan_fit.inlier_fraction")},
                                  {"plausible", s.plausible},
                                  {"mahalanobis", Finite(s.mahalanobis, "scan_fit.mahalanobis")},
                                  {"mahalanobis_limit", Finite(s.mahalanobis_limit, "scan_fit.mahalanobis_limit")}});
  }
  return d;
}

}  // namespace

std::string ResultJson(const ResultInput& in, const cranio::BundleInfo& bundle, const std::vector<Face>& faces,
                       const std::vector<FaceOutputs>& outputs, int indent) {
  Json d = Json::object();
  d["schema"] = "cranio.result";
  d["schema_version"] = 1;
  d["input"] = in.name;
  d["input_type"] = in.type;
  if (in.type == "image") d["image_size"] = Json::array({in.width, in.height});
  d["bundle"] = Json::object({{"name", bundle.name}, {"version", bundle.version}});
  try {
    Json fl = Json::array();
    for (std::size_t i = 0; i < faces.size(); ++i) {
      Json fd = FaceDict(faces[i]);
      Json out = Json::object();
      if (i < outputs.size() && !outputs[i].skull.empty()) {  // empty: no skull computed, outputs {}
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
  } catch (const cranio::json_write::NonFinite& e) {  // NaN/inf: a bug upstream, never invalid JSON
    throw cranio::Error(cranio::ErrorCode::kRuntime, in.name + ": result contains a non-finite number (" + e.what() + ")");
  }
  if (!in.overlay.empty()) d["outputs"] = Json::object({{"overlay", in.overlay}});
  return cranio::json_write::Dump(d, indent);
}

std::string ErrorJson(const std::string& input, const std::string& message) {
  Json d = Json::object();
  d["schema"] = "cranio.result";
  d["schema_version"] = 1;
  d["input"] = input;
  d["error"] = message;
  d["faces"] = Json::array();
  return cranio::json_write::Dump(d);
}

}  // namespace cranio_tools
