// Predictor::Impl, shared by predictor.cc (photos, scans) and person.cc (several photos of one person).
#pragma once

#include <map>
#include <memory>
#include <string>
#include <vector>

#include <Eigen/Dense>

#include "bundle.h"
#include "cranio/cranio.h"
#include "session_cache.h"
#include "stages.h"

namespace cranio {

// The multi-view error model of sdk/cranio/person.py (manifest person_model + person_* float32 arrays),
// widened to float64 as the Python runtime does.
struct PersonModel {
  std::vector<Eigen::MatrixXd> cov_ind;  // [B] K x K: independent per-view shape error, by |yaw| bin
  std::vector<double> yaw_edges;         // [B-1] |yaw| bin edges (deg)
  std::vector<double> fit_sd_ratio;      // [N+1] sd_fit scale with n views
  double d2_threshold = 0;
  Eigen::MatrixXd cov_sys;               // K x K: the part shared by all views (the joint fit's plausibility)
  // optional person_joint_fit_sd_ratio [N+1] or [N+1, V] (the joint fit's sd_fit scale, per skull vertex when
  // joint_fit_sd_ratio_cols = V), row-major; empty: none; a malformed one is reported (kBundle) when a joint fit
  // is kept, as Python's joint_sd_ratios does
  std::vector<double> joint_fit_sd_ratio;
  std::size_t joint_fit_sd_ratio_cols = 1;
  std::string joint_fit_sd_ratio_error;
};
// The bundle's model, or null when it has none; throws Error(kBundle) for a malformed one.
std::shared_ptr<const PersonModel> LoadPersonModel(const Bundle& bundle);

struct Predictor::Impl {
  PredictorOptions options;
  BundleInfo info;
  std::unique_ptr<SessionCache> session_cache;  // null: options.session_cache_dir empty
  std::unique_ptr<Detector> detector;
  std::unique_ptr<Detector> fallback_detector;  // detector_full behind the short-range one (options.fallback)
  std::unique_ptr<Landmarker> landmarker;
  std::unique_ptr<FaceFitter> face_fit;       // null: options.output_face_params false
  std::unique_ptr<SkullRegressor> regressor;  // null (and decoder): options.output_skull false
  std::unique_ptr<SkullDecoder> decoder;
  std::shared_ptr<const std::vector<uint32_t>> skull_faces;
  std::shared_ptr<const std::vector<uint8_t>> skull_parts;
  std::shared_ptr<const std::vector<float>> skull_sd;  // photo input: sqrt(reg² + fit²), null without it
  double skull_sd_rms = -1;                            // its RMS over vertices (JSON skull_sd_mm)
  std::vector<float> skull_sd_reg, skull_sd_fit;       // the two parts (PredictPerson rescales fit)
  std::shared_ptr<const PersonModel> person;           // null: the bundle has no multi-view model
  std::shared_ptr<const std::vector<std::string>> part_names;
  // The face model for scan input and the joint fit (arrays as loaded and verified; read by BundleFaceModel).
  std::map<std::string, RawArray> face_model;
  int64_t regressor_shape_dim = -1;  // skull_regressor's fixed K (input "shape" [N, K]), -1 if symbolic
};

// The bundle's face model as float32 arrays (sdk/cranio/predictor.py _face_model), for PredictScan and the
// joint multi-view fit: mean [V,3], shape_basis [K,V,3], expression_basis [E,V,3], jaw_weights [V], jaw_hinge
// [2,3]. Throws Error(kBundle) "<path>: <use> needs the face model arrays [...] in the bundle" when one is
// missing, and when K is not the skull regressor's; `consistent` says whether the shapes and dtypes agree
// (each caller reports that its own way).
struct FaceModelArrays {
  std::vector<float> mean, shape_basis, expression_basis, jaw_weights, jaw_hinge;
  int num_vertices = 0, num_shape = 0, num_expression = 0;
  bool consistent = false;
};
FaceModelArrays BundleFaceModel(const Predictor::Impl& p, const std::string& use);

}  // namespace cranio
