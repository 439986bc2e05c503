// The photo -> skull pipeline: prepare image, detect, landmark, fit, regress, decode (same order and
// batching as sdk/cranio/predictor.py, so the same tensors reach the same graphs).
#include <chrono>
#include <cmath>
#include <cstring>
#include <sstream>

#include "bundle.h"
#include "predictor_impl.h"
#include "scan_fit.h"
#include "stages.h"

namespace cranio {

const char* Version() { return "0.1.0"; }
const char* OnnxRuntimeVersion() { return OrtGetApiBase()->GetVersionString(); }

namespace {
[[noreturn]] void BadOptions(const std::string& m) { throw Error(ErrorCode::kInvalidArgument, "PredictorOptions: " + m); }

bool ThresholdOk(float v) { return v < 0 || (std::isfinite(v) && v <= 1.0f); }

double Ms(std::chrono::steady_clock::time_point a, std::chrono::steady_clock::time_point b) {
  return std::chrono::duration<double, std::milli>(b - a).count();
}
}  // namespace

float SexCovariate(Sex sex) {
  switch (sex) {  // contract: 1 male, 0 female, 0.5 unknown (Python's options.SEX_VALUES)
    case Sex::kMale: return 1.0f;
    case Sex::kFemale: return 0.0f;
    case Sex::kUnknown: break;
  }
  return 0.5f;
}

const char* SexName(Sex sex) {
  return sex == Sex::kMale ? "male" : sex == Sex::kFemale ? "female" : "unknown";
}

void PredictorOptions::Validate() const {
  if (bundle_path.empty()) BadOptions("bundle_path is empty");
  // bounded: ONNX Runtime would try to start that many threads per session (1e9: std::bad_alloc)
  if (num_threads < 1 || num_threads > 256)
    BadOptions("num_threads must be an integer in [1, 256], got " + std::to_string(num_threads));
  if (std::isnan(score_threshold) || !ThresholdOk(score_threshold))
    BadOptions("score_threshold must be in [0, 1] (or < 0 for the bundle's default), got " + std::to_string(score_threshold));
  if (std::isnan(presence_threshold) || !ThresholdOk(presence_threshold))
    BadOptions("presence_threshold must be in [0, 1] (or < 0 for the bundle's default), got " + std::to_string(presence_threshold));
  if (max_faces < 0) BadOptions("max_faces must be >= 1, or 0 for all faces, got " + std::to_string(max_faces));
  if (sex != Sex::kUnknown && sex != Sex::kFemale && sex != Sex::kMale)
    BadOptions("sex must be Sex::kUnknown, kFemale or kMale, got " + std::to_string(int(sex)));
  if (session_cache_dir.find('\0') != std::string::npos) BadOptions("session_cache_dir contains a NUL byte");
  if (output_skull && !output_face_params)
    BadOptions("output_skull needs output_face_params (the skull is regressed from the fitted face shape): for "
               "landmarks only set both false");
}

std::string PredictorOptions::ToString() const {
  std::ostringstream s;
  s << "PredictorOptions(bundle_path=\"" << bundle_path << "\", num_threads=" << num_threads
    << ", score_threshold=" << score_threshold << ", presence_threshold=" << presence_threshold
    << ", max_faces=" << max_faces << ", full_range=" << (full_range ? "true" : "false")
    << ", fallback=" << (fallback ? "true" : "false") << ", recrop=" << (recrop ? "true" : "false")
    << ", refine_landmarks=" << (refine_landmarks ? "true" : "false") << ", sex=" << SexName(sex)
    << ", output_face_params=" << (output_face_params ? "true" : "false")
    << ", output_skull=" << (output_skull ? "true" : "false") << ", session_cache_dir=\"" << session_cache_dir
    << "\")";
  return s.str();
}

Predictor::Predictor(std::unique_ptr<Impl> impl) : impl_(std::move(impl)) {}
Predictor::~Predictor() = default;
const PredictorOptions& Predictor::options() const { return impl_->options; }
const BundleInfo& Predictor::bundle_info() const { return impl_->info; }
std::map<std::string, std::string> Predictor::session_cache_events() const {
  return impl_->session_cache ? impl_->session_cache->events() : std::map<std::string, std::string>();
}

namespace {
std::unique_ptr<Predictor::Impl> MakeImpl(const PredictorOptions& options, Bundle bundle);
}

std::unique_ptr<Predictor> Predictor::Create(const PredictorOptions& options) {
  options.Validate();
  return std::unique_ptr<Predictor>(new Predictor(MakeImpl(options, LoadBundle(options.bundle_path))));
}

std::unique_ptr<Predictor> Predictor::CreateFromMemory(const PredictorOptions& options,
                                                       std::map<std::string, std::vector<uint8_t>> files) {
  options.Validate();
  auto src = MemorySource(options.bundle_path, std::move(files));
  return std::unique_ptr<Predictor>(new Predictor(MakeImpl(options, LoadBundle(*src))));
}

std::unique_ptr<Predictor> Predictor::CreateFromZip(const PredictorOptions& options, std::vector<uint8_t> zip) {
  options.Validate();
  auto src = ZipMemorySource(options.bundle_path, std::move(zip));
  return std::unique_ptr<Predictor>(new Predictor(MakeImpl(options, LoadBundle(*src))));
}

namespace {
std::unique_ptr<Predictor::Impl> MakeImpl(const PredictorOptions& options, Bundle bundle) {
  auto impl = std::make_unique<Predictor::Impl>();
  impl->options = options;
  if (options.score_threshold < 0) impl->options.score_threshold = bundle.info.detection_score;
  if (options.presence_threshold < 0) impl->options.presence_threshold = bundle.info.presence;
  const std::string det = options.full_range ? "detector_full" : "detector";
  if (!bundle.models.count(det))
    throw Error(ErrorCode::kBundle, bundle.info.path + ": bundle has no model '" + det + "' (needed for full_range)");
  if (!options.session_cache_dir.empty()) impl->session_cache = std::make_unique<SessionCache>(options.session_cache_dir);
  const ModelOptions t(options.num_threads, impl->session_cache.get());
  impl->detector = std::make_unique<Detector>(bundle, det, t);
  if (!options.full_range && options.fallback && bundle.models.count("detector_full"))
    impl->fallback_detector = std::make_unique<Detector>(bundle, "detector_full", t);
  // refine_landmarks (as Python's predictor.landmarker_key): the optional attention mesh, or a bundle whose
  // own landmarker already has the 478 points
  std::string lm = "landmarker";
  if (options.refine_landmarks) {
    if (bundle.models.count("landmarker_attention")) {
      lm = "landmarker_attention";
    } else {
      bool has478 = false;
      for (const TensorSpec& s : bundle.models.at("landmarker").outputs)
        has478 = has478 || (s.name == "landmarks" && s.dims.size() == 3 && s.dims[1] == kNumRefinedLandmarks);
      if (!has478)
        throw Error(ErrorCode::kBundle, bundle.info.path + ": refine_landmarks needs model 'landmarker_attention' "
                    "(the 478-point attention mesh), which this bundle lacks (the default bundle ships it, the "
                    "mobile one does not)");
    }
  }
  impl->landmarker = std::make_unique<Landmarker>(bundle, t, lm);
  // Stages the options skip open no session (null).
  if (options.output_face_params) impl->face_fit = std::make_unique<FaceFitter>(bundle, t);
  if (options.output_skull) {
    impl->regressor = std::make_unique<SkullRegressor>(bundle, t);
    impl->decoder = std::make_unique<SkullDecoder>(bundle, t);
  }
  impl->skull_faces = std::make_shared<const std::vector<uint32_t>>(UInt32s(bundle.arrays.at("skull_faces")));
  impl->skull_parts = bundle.arrays.at("skull_parts").bytes;
  impl->part_names = std::make_shared<std::vector<std::string>>(bundle.info.part_names);
  if (bundle.arrays.count("skull_sd_reg_mm") && bundle.arrays.count("skull_sd_fit_mm")) {  // both checked at load
    const std::vector<float> reg = Float32s(bundle.arrays.at("skull_sd_reg_mm"));
    const std::vector<float> fit = Float32s(bundle.arrays.at("skull_sd_fit_mm"));
    auto sd = std::make_shared<std::vector<float>>(reg.size());
    double acc = 0;  // float32 steps as numpy's sqrt(reg * reg + fit * fit), then a left-to-right float64 sum
    for (std::size_t i = 0; i < reg.size(); ++i) {
      const float r2 = reg[i] * reg[i], f2 = fit[i] * fit[i];
      (*sd)[i] = std::sqrt(r2 + f2);
      acc += double((*sd)[i]) * double((*sd)[i]);
    }
    if (!sd->empty()) impl->skull_sd_rms = std::sqrt(acc / double(sd->size()));
    impl->skull_sd = sd;
    impl->skull_sd_reg = reg;
    impl->skull_sd_fit = fit;
  }
  for (const char* key : {"face_mean", "face_shape_basis", "face_expression_basis", "face_jaw_weights", "jaw_hinge",
                          "face_faces"})
    if (bundle.arrays.count(key)) impl->face_model[key] = bundle.arrays.at(key);
  impl->person = LoadPersonModel(bundle);
  const ModelSpec& reg = bundle.models.at("skull_regressor");
  if (!reg.inputs.empty() && !reg.inputs[0].dims.empty()) impl->regressor_shape_dim = reg.inputs[0].dims.back();
  impl->info = std::move(bundle.info);
  return impl;
}
}  // namespace

BundleInfo InspectBundle(const std::string& bundle_path) {
  Bundle bundle = LoadBundle(bundle_path);
  for (ModelInfo& mi : bundle.info.models) {
    Model model(bundle, mi.name, 1);  // validates I/O names, dtypes and fixed dims against ONNX Runtime
    mi.license = model.Metadata("license");
    mi.version = model.Metadata("version");
    mi.description = model.Metadata("description");
  }
  return std::move(bundle.info);
}

namespace {
// Re-crop when the landmarks' eye line is further than this from the crop's rotation (degrees); at most
// kMaxRecrops rounds (sdk/cranio/predictor.py RECROP_ROLL_DEGREES, MAX_RECROPS).
constexpr float kRecropRollDegrees = 10.0f;
constexpr int kMaxRecrops = 2;

struct RefinedLandmarks {
  LandmarkResult lm;
  std::vector<char> recropped;
};

// Landmarks for the n ROIs, re-cropped from the landmarks where presence < threshold or |roll_offset| > the
// tolerance; the re-crop replaces the first result when it is better (higher presence if that was below the
// threshold, else a presence still at or above it) (Predictor.landmarks in sdk/cranio/predictor.py: the
// same comparisons on the same graph outputs, in the same batches).
RefinedLandmarks RefineLandmarks(const Landmarker& landmarker, const PreparedImage& img, const float* rois, int n,
                                 float thr, bool recrop) {
  RefinedLandmarks r{landmarker.Run(img, rois, n), std::vector<char>(std::size_t(n), 0)};
  if (!recrop || !landmarker.has_recrop()) return r;
  LandmarkResult& lm = r.lm;
  const std::size_t L = std::size_t(lm.num_landmarks) * 3;
  std::vector<int> active(static_cast<std::size_t>(n));
  for (int i = 0; i < n; ++i) active[std::size_t(i)] = i;
  for (int round = 0; round < kMaxRecrops; ++round) {
    std::vector<int> redo;
    for (int i : active)
      if (lm.presence[i] < thr || std::fabs(lm.roll_offset[i]) > kRecropRollDegrees) redo.push_back(i);
    if (redo.empty()) break;
    std::vector<float> rois2;
    for (int i : redo) rois2.insert(rois2.end(), &lm.landmark_rois[std::size_t(i) * 6], &lm.landmark_rois[std::size_t(i) * 6] + 6);
    const LandmarkResult r2 = landmarker.Run(img, rois2.data(), int(redo.size()));
    active.clear();
    for (std::size_t j = 0; j < redo.size(); ++j) {
      const int i = redo[j];
      const bool better = lm.presence[i] < thr ? r2.presence[j] > lm.presence[i] : r2.presence[j] >= thr;
      if (!better) continue;
      std::copy(&r2.landmarks[j * L], &r2.landmarks[j * L] + L, &lm.landmarks[std::size_t(i) * L]);
      lm.presence[i] = r2.presence[j];
      std::copy(&r2.landmark_rois[j * 6], &r2.landmark_rois[j * 6] + 6, &lm.landmark_rois[std::size_t(i) * 6]);
      lm.roll_offset[i] = r2.roll_offset[j];
      lm.in_image[i] = r2.in_image[j];
      r.recropped[std::size_t(i)] = 1;
      active.push_back(i);
    }
  }
  return r;
}
}  // namespace

std::vector<Face> Predictor::Predict(const ImageView& image, StageTimings* timings) const {
  using clock = std::chrono::steady_clock;
  const Impl& p = *impl_;
  StageTimings tm;
  auto t0 = clock::now();
  PreparedImage img = PrepareImage(image);
  auto t1 = clock::now();
  tm.prepare = Ms(t0, t1);
  Detections det = p.detector->Run(img, p.options.score_threshold);
  const int mf = p.options.max_faces;  // 0 = all faces
  if (p.fallback_detector && (mf == 0 || det.n < mf))
    det = MergeDetections(det, p.fallback_detector->Run(img, p.options.score_threshold));
  if (mf > 0) det.Truncate(mf);
  auto t2 = clock::now();
  tm.detector = Ms(t1, t2);
  const int n = det.n;
  std::vector<Face> faces;
  if (n == 0) {
    tm.total = Ms(t0, clock::now());
    if (timings) *timings = tm;
    return faces;
  }
  RefinedLandmarks refined = RefineLandmarks(*p.landmarker, img, det.rois.data(), n, p.options.presence_threshold,
                                             p.options.recrop);
  const LandmarkResult& lm = refined.lm;
  auto t3 = clock::now();
  tm.landmarker = Ms(t2, t3);
  // Faces whose landmark presence is below the threshold are dropped before fitting.
  std::vector<int> keep;
  for (int i = 0; i < n; ++i)
    if (lm.presence[i] >= p.options.presence_threshold) keep.push_back(i);
  const int m = int(keep.size());
  if (m == 0) {
    tm.total = Ms(t0, clock::now());
    if (timings) *timings = tm;
    return faces;
  }
  // The face fit takes the first 468 landmarks of each face (478-point landmarkers: the iris is not fitted).
  const std::size_t L = std::size_t(lm.num_landmarks) * 3, F = std::size_t(kNumLandmarks) * 3;
  std::vector<float> kept_lm(static_cast<std::size_t>(m) * F);
  for (int j = 0; j < m; ++j) std::memcpy(&kept_lm[j * F], &lm.landmarks[keep[j] * L], F * sizeof(float));
  // Stages the options skip leave their outputs empty (the landmarks are bitwise the same either way).
  FitResult fit;
  if (p.face_fit) fit = p.face_fit->Run(kept_lm.data(), m);
  auto t4 = clock::now();
  tm.face_fit = Ms(t3, t4);
  int nc = 0, nv = 0;
  std::vector<float> coeffs, verts;
  if (p.regressor) coeffs = p.regressor->Run(fit.shape, m, fit.num_shape, SexCovariate(p.options.sex), &nc);
  auto t5 = clock::now();
  tm.skull_regressor = Ms(t4, t5);
  if (p.decoder) verts = p.decoder->Run(coeffs, m, nc, fit.jaw, fit.shape, fit.num_shape, &nv);
  auto t6 = clock::now();
  tm.skull_decoder = Ms(t5, t6);
  if (p.decoder && std::size_t(nv) != p.skull_parts->size())
    throw Error(ErrorCode::kRuntime, "skull_decoder: produced " + std::to_string(nv) + " vertices but skull_parts has " +
                                         std::to_string(p.skull_parts->size()));

  // Image-space outputs back to original pixels (contract "Huge images": multiply by k in float32).
  const float k = float(img.k);
  faces.resize(std::size_t(m));
  for (int j = 0; j < m; ++j) {
    const int i = keep[j];
    Face& f = faces[j];
    for (int c = 0; c < 4; ++c) f.box[c] = det.boxes[i * 4 + c] * k;
    f.score = det.scores[i];
    for (int c = 0; c < 12; ++c) f.keypoints[c] = det.keypoints[i * 12 + c] * k;
    f.landmarks.assign(&lm.landmarks[i * L], &lm.landmarks[i * L] + L);
    if (img.k != 1) for (float& v : f.landmarks) v *= k;
    if (lm.num_landmarks == kNumRefinedLandmarks) {
      IrisFromLandmarks(f.landmarks.data(), f.iris.data());
      f.has_iris = true;
    }
    f.presence = lm.presence[i];
    f.detector = det.sources[std::size_t(i)];
    f.recropped = refined.recropped[std::size_t(i)] != 0;
    if (!lm.in_image.empty()) f.in_image = lm.in_image[std::size_t(i)];
    f.has_face_params = p.face_fit != nullptr;
    f.has_skull = p.decoder != nullptr;
    if (!f.has_face_params) continue;
    FaceParams& fp = f.face_params;
    fp.shape.assign(&fit.shape[j * fit.num_shape], &fit.shape[j * fit.num_shape] + fit.num_shape);
    fp.expression.assign(&fit.expression[j * fit.num_expression], &fit.expression[j * fit.num_expression] + fit.num_expression);
    fp.jaw = fit.jaw[j];
    for (int c = 0; c < 3; ++c) {
      fp.rotation[c] = fit.rotation[j * 3 + c];
      fp.translation[c] = fit.translation[j * 3 + c] * k;
    }
    fp.scale = fit.scale[j] * k;
    if (!f.has_skull) continue;
    f.skull_coeffs.assign(&coeffs[j * nc], &coeffs[j * nc] + nc);
    f.skull.vertices.assign(&verts[std::size_t(j) * nv * 3], &verts[std::size_t(j) * nv * 3] + std::size_t(nv) * 3);
    f.skull.faces = p.skull_faces;
    f.skull.parts = p.skull_parts;
    f.skull.part_names = p.part_names;
    f.skull.sd_mm = p.skull_sd;
    if (p.skull_sd) f.skull_sd_mm = p.skull_sd_rms;
  }
  tm.total = Ms(t0, clock::now());
  if (timings) *timings = tm;
  return faces;
}

FaceModelArrays BundleFaceModel(const Predictor::Impl& p, const std::string& use) {
  std::string missing;
  for (const char* key : {"face_mean", "face_shape_basis", "face_expression_basis", "face_jaw_weights", "jaw_hinge"})
    if (!p.face_model.count(key)) missing += std::string(missing.empty() ? "'" : ", '") + key + "'";
  if (!missing.empty())
    throw Error(ErrorCode::kBundle, p.info.path + ": " + use + " needs the face model arrays [" + missing + "] in the bundle");
  const RawArray &mean = p.face_model.at("face_mean"), &sb = p.face_model.at("face_shape_basis"),
                 &eb = p.face_model.at("face_expression_basis"), &jw = p.face_model.at("face_jaw_weights"),
                 &jh = p.face_model.at("jaw_hinge");
  const int64_t k = sb.shape.empty() ? 0 : sb.shape[0], v = mean.shape.empty() ? 0 : mean.shape[0],
                e = eb.shape.empty() ? 0 : eb.shape[0];
  if (p.regressor_shape_dim >= 0 && k != p.regressor_shape_dim)
    throw Error(ErrorCode::kBundle, p.info.path + ": face_shape_basis has " + std::to_string(k) +
                                        " components but skull_regressor takes " + std::to_string(p.regressor_shape_dim));
  FaceModelArrays fm;
  fm.num_vertices = int(v), fm.num_shape = int(k), fm.num_expression = int(e);
  fm.consistent = mean.shape == std::vector<int64_t>{v, 3} && sb.shape == std::vector<int64_t>{k, v, 3} &&
                  eb.shape == std::vector<int64_t>{e, v, 3} && jw.shape == std::vector<int64_t>{v} &&
                  jh.shape == std::vector<int64_t>{2, 3} && mean.dtype == "float32" && sb.dtype == "float32" &&
                  eb.dtype == "float32" && jw.dtype == "float32" && jh.dtype == "float32";
  if (fm.consistent) {
    fm.mean = Float32s(mean), fm.shape_basis = Float32s(sb), fm.expression_basis = Float32s(eb);
    fm.jaw_weights = Float32s(jw), fm.jaw_hinge = Float32s(jh);
  }
  return fm;
}

std::vector<Face> Predictor::PredictScan(const MeshView& scan, const ScanUnits& units) const {
  const Impl& p = *impl_;
  if (!p.regressor)
    throw Error(ErrorCode::kInvalidArgument, "PredictScan makes a skull, but this Predictor was created with "
                                             "output_skull = false");
  scan.Validate();
  const std::size_t nv = scan.num_vertices, nf = scan.faces ? scan.num_faces : 0;
  // The Python runtime holds scans in a Mesh: float32 vertices, uint32 faces (none = a point cloud).
  scan_fit::Points verts(Eigen::Index(nv), 3);
  for (std::size_t i = 0; i < nv * 3; ++i)
    verts.data()[i] = scan.vertex_type == MeshView::VertexType::kFloat32
                          ? double(static_cast<const float*>(scan.vertices)[i])
                          : double(float(static_cast<const double*>(scan.vertices)[i]));
  scan_fit::Triangles tris(Eigen::Index(nf), 3);
  for (std::size_t i = 0; i < nf * 3; ++i)
    tris.data()[i] = scan.index_type == MeshView::IndexType::kUInt32 ? int64_t(static_cast<const uint32_t*>(scan.faces)[i])
                                                                      : int64_t(static_cast<const int32_t*>(scan.faces)[i]);
  const FaceModelArrays fm = BundleFaceModel(p, "scan input");
  const std::string& name = scan.name;
  scan_fit::FitResult fit;
  try {
    if (!fm.consistent)
      throw scan_fit::FitError("face model arrays have inconsistent shapes: mean [V,3], shape_basis [K,V,3], "
                               "expression_basis [E,V,3], jaw_weights [V], jaw_hinge [2,3]");
    std::vector<uint32_t> ff;
    int n_ff = 0;
    auto fit_faces = p.face_model.find("face_faces");
    if (fit_faces != p.face_model.end() && fit_faces->second.dtype == "uint32" && fit_faces->second.shape.size() == 2 &&
        fit_faces->second.shape[1] == 3) {
      ff = UInt32s(fit_faces->second);
      n_ff = int(fit_faces->second.shape[0]);
    }
    const scan_fit::FaceModel model =
        scan_fit::MakeFaceModel(fm.mean.data(), fm.num_vertices, fm.shape_basis.data(), fm.num_shape,
                                fm.expression_basis.data(), fm.num_expression, fm.jaw_weights.data(), fm.jaw_hinge.data(),
                                ff.empty() ? nullptr : ff.data(), n_ff);
    scan_fit::Units u;
    u.name = units.name;
    u.is_number = units.is_number;
    u.factor = units.mm_per_unit;
    fit = scan_fit::FitFaceToScan(verts, nf ? &tris : nullptr, model, u);
  } catch (const scan_fit::NoFaceFound& ex) {
    throw Error(ErrorCode::kNoFace, name + ": " + ex.what());
  } catch (const scan_fit::FitError& ex) {
    throw Error(ErrorCode::kScan, name + ": face model fit failed: " + ex.what());
  }
  std::vector<float> shape(static_cast<std::size_t>(fit.shape.size())), jaw{float(fit.jaw)};
  for (std::size_t i = 0; i < shape.size(); ++i) shape[i] = float(fit.shape[Eigen::Index(i)]);
  int nc = 0, nsv = 0;
  std::vector<float> coeffs = p.regressor->Run(shape, 1, int(shape.size()), SexCovariate(p.options.sex), &nc);
  std::vector<float> head = p.decoder->Run(coeffs, 1, nc, jaw, shape, int(shape.size()), &nsv);
  if (std::size_t(nsv) != p.skull_parts->size())
    throw Error(ErrorCode::kRuntime, "skull_decoder: produced " + std::to_string(nsv) + " vertices but skull_parts has " +
                                         std::to_string(p.skull_parts->size()));
  Face f;
  f.from_scan = true;
  // the skull in the scan's frame and units: scale * R @ head + t, in double, rounded to float32
  const Eigen::Matrix3d& R = fit.rotation;
  f.skull.vertices.resize(head.size());
  for (std::size_t i = 0; i + 2 < head.size(); i += 3) {
    const double x = double(head[i]) * fit.scale, y = double(head[i + 1]) * fit.scale, z = double(head[i + 2]) * fit.scale;
    for (int r = 0; r < 3; ++r)
      f.skull.vertices[i + std::size_t(r)] = float((R(r, 0) * x + R(r, 1) * y + R(r, 2) * z) + fit.translation[r]);
  }
  f.skull.faces = p.skull_faces;
  f.skull.parts = p.skull_parts;
  f.skull.part_names = p.part_names;
  FaceParams& fp = f.face_params;
  fp.shape = shape;
  fp.expression.resize(std::size_t(fit.expression.size()));
  for (std::size_t i = 0; i < fp.expression.size(); ++i) fp.expression[i] = float(fit.expression[Eigen::Index(i)]);
  fp.jaw = jaw[0];
  const Eigen::Vector3d rv = scan_fit::RotationVector(R);
  for (int c = 0; c < 3; ++c) {
    fp.rotation[std::size_t(c)] = float(rv[c]);
    fp.translation[std::size_t(c)] = float(fit.translation[c]);
  }
  fp.scale = float(fit.scale);
  f.skull_coeffs = coeffs;
  f.scan_fit.residual_mm = fit.residual_mm;
  f.scan_fit.inlier_fraction = fit.inlier_fraction;
  f.scan_fit.plausible = fit.plausible;
  f.scan_fit.mahalanobis = fit.mahalanobis;
  f.scan_fit.mahalanobis_limit = fit.mahalanobis_limit;
  return {f};
}

}  // namespace cranio
