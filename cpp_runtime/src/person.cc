// One skull from several photos of one person: a port of sdk/cranio/person.py (combine_shapes,
// predict_person) and of the person.json document of `cranio predict --same-person`. The per-view chain
// is Predict (bitwise the Python runtime's); the combination is float64 linear algebra through Eigen
// instead of numpy/LAPACK, so the combined shape agrees numerically, not bitwise (docs/contract.md).
#include <cmath>
#include <cstdio>
#include <limits>
#include <string>
#include <vector>

#include "joint_fit.h"
#include "json_write.h"
#include "predictor_impl.h"

namespace cranio {
namespace {

[[noreturn]] void BadModel(const Bundle& b, const std::string& m) {
  throw Error(ErrorCode::kBundle, b.info.path + ": manifest.json person_model: " + m);
}

std::string Shape(const RawArray& a) {
  std::string s = "[";
  for (std::size_t i = 0; i < a.shape.size(); ++i) s += (i ? ", " : "") + std::to_string(a.shape[i]);
  return s + "]";
}

// Rodrigues as sdk/cranio/face.py rotation_matrix (float64 from the float32 axis-angle).
Eigen::Matrix3d Rotation(const std::array<float, 3>& aa) {
  const Eigen::Vector3d r(aa[0], aa[1], aa[2]);
  const double t = r.norm();
  if (t < 1e-12) return Eigen::Matrix3d::Identity();
  const Eigen::Vector3d k = r / t;
  Eigen::Matrix3d kx;
  kx << 0, -k[2], k[1], k[2], 0, -k[0], -k[1], k[0], 0;
  return Eigen::Matrix3d::Identity() + std::sin(t) * kx + (1 - std::cos(t)) * (kx * kx);
}

struct Euler { double yaw, pitch, roll; };

// Pose.euler_degrees: the rotation relative to a frontal face (diag(1, -1, -1)), in degrees.
Euler EulerDegrees(const std::array<float, 3>& aa) {
  const Eigen::Matrix3d f = Eigen::Vector3d(1, -1, -1).asDiagonal();
  const Eigen::Matrix3d r = f.transpose() * Rotation(aa);
  const double deg = 180.0 / M_PI;
  return {std::atan2(r(0, 2), r(2, 2)) * deg, std::asin(std::min(1.0, std::max(-1.0, -r(1, 2)))) * deg,
          std::atan2(r(1, 0), r(1, 1)) * deg};
}

struct Combined {
  Eigen::VectorXd shape;
  std::vector<char> used;
  std::vector<double> d2;  // NaN: n/a
};

// combine_shapes (sdk/cranio/person.py): reject the worst view while its squared Mahalanobis distance from
// the other kept views exceeds the threshold and >= 2 remain (of two that disagree, the later one goes);
// the kept shapes' precision-weighted mean.
Combined CombineShapes(const std::vector<Eigen::VectorXd>& s, const std::vector<Eigen::MatrixXd>& c, double thr) {
  const std::size_t n = s.size();
  const double nan = std::numeric_limits<double>::quiet_NaN();
  std::vector<Eigen::MatrixXd> prec(n);
  for (std::size_t i = 0; i < n; ++i) prec[i] = c[i].inverse();
  Combined r{Eigen::VectorXd(), std::vector<char>(n, 1), std::vector<double>(n, nan)};
  auto wmean = [&](const std::vector<char>& mask, Eigen::MatrixXd* cov) {
    const Eigen::Index k = s[0].size();
    Eigen::MatrixXd p = Eigen::MatrixXd::Zero(k, k);
    Eigen::VectorXd b = Eigen::VectorXd::Zero(k);
    for (std::size_t i = 0; i < n; ++i)
      if (mask[i]) {
        p += prec[i];
        b += prec[i] * s[i];
      }
    if (cov) *cov = p.inverse();
    return Eigen::VectorXd(p.partialPivLu().solve(b));
  };
  auto count = [&] {
    int m = 0;
    for (char u : r.used) m += u;
    return m;
  };
  std::vector<double> rejected(n, nan);  // a rejected view keeps its distance at the time it was rejected
  while (count() >= 2) {
    std::vector<std::size_t> idx;
    for (std::size_t i = 0; i < n; ++i)
      if (r.used[i]) idx.push_back(i);
    std::fill(r.d2.begin(), r.d2.end(), nan);
    for (std::size_t i : idx) {
      std::vector<char> others = r.used;
      others[i] = 0;
      Eigen::MatrixXd cm;
      const Eigen::VectorXd m = wmean(others, &cm);
      const Eigen::VectorXd d = s[i] - m;
      r.d2[i] = d.dot(Eigen::MatrixXd(c[i] + cm).partialPivLu().solve(d));
    }
    std::size_t worst = idx[0];
    for (std::size_t i : idx)
      if (r.d2[i] > r.d2[worst]) worst = i;  // the first of equal maxima, as np.argmax
    if (r.d2[worst] <= thr) break;
    if (idx.size() == 2) worst = idx[1];  // two disagreeing views: keep the first image
    r.used[worst] = 0;
    rejected[worst] = r.d2[worst];
  }
  if (count() == 1) std::fill(r.d2.begin(), r.d2.end(), nan);  // a lone kept view has no others
  for (std::size_t i = 0; i < n; ++i)
    if (!r.used[i]) r.d2[i] = rejected[i];
  r.shape = wmean(r.used, nullptr);
  return r;
}

std::string Fixed1(double v) {  // Python's f"{v:.1f}"
  char b[64];
  std::snprintf(b, sizeof b, "%.1f", v);
  return b;
}

}  // namespace

std::shared_ptr<const PersonModel> LoadPersonModel(const Bundle& b) {
  const nlohmann::json m = nlohmann::json::parse(b.info.manifest_json);
  if (!m.contains("person_model")) return nullptr;
  const nlohmann::json& e = m["person_model"];
  if (!e.is_object() || !e.contains("version") || !e["version"].is_number_integer() || e["version"].get<int64_t>() != 1)
    BadModel(b, "version " + (e.is_object() && e.contains("version") ? e["version"].dump() : std::string("missing")) +
                    ", expected 1");
  for (const char* key : {"d2_threshold", "d2_quantile"}) {
    const bool ok = e.contains(key) && e[key].is_number() && !e[key].is_boolean() && std::isfinite(e[key].get<double>()) &&
                    e[key].get<double>() > 0;
    if (!ok) BadModel(b, std::string(key) + " must be a positive number");
  }
  const char* const keys[] = {"person_cov_ind", "person_yaw_edges", "person_cov_sys", "person_fit_sd_ratio"};
  for (const char* k : keys)
    if (!b.arrays.count(k)) BadModel(b, std::string("array '") + k + "' missing");
  const RawArray &ci = b.arrays.at(keys[0]), &ye = b.arrays.at(keys[1]), &cs = b.arrays.at(keys[2]),
                 &sr = b.arrays.at(keys[3]);
  const int64_t k = b.info.num_shape;
  const int64_t nb = ci.shape.size() == 3 ? ci.shape[0] : 0;
  const bool ok = nb >= 1 && ci.shape[1] == k && ci.shape[2] == k && cs.shape == std::vector<int64_t>{k, k} &&
                  ye.shape == std::vector<int64_t>{nb - 1} && sr.shape.size() == 1 && sr.shape[0] >= 2 &&
                  ci.dtype == "float32" && ye.dtype == "float32" && cs.dtype == "float32" && sr.dtype == "float32";
  if (!ok)
    BadModel(b, "arrays " + Shape(ci) + " " + Shape(ye) + " " + Shape(cs) + " " + Shape(sr) + " do not fit num_shape " +
                    std::to_string(k) + " (float32 cov_ind [B,K,K], yaw_edges [B-1], cov_sys [K,K], fit_sd_ratio [N+1])");
  auto model = std::make_shared<PersonModel>();
  const std::vector<float> cov = Float32s(ci);
  for (int64_t i = 0; i < nb; ++i) {
    Eigen::MatrixXd c(k, k);
    for (int64_t r = 0; r < k; ++r)
      for (int64_t q = 0; q < k; ++q) c(r, q) = double(cov[std::size_t((i * k + r) * k + q)]);
    model->cov_ind.push_back(c);
  }
  for (float v : Float32s(ye)) model->yaw_edges.push_back(double(v));
  for (float v : Float32s(sr)) model->fit_sd_ratio.push_back(double(v));
  model->d2_threshold = e["d2_threshold"].get<double>();
  model->cov_sys.resize(k, k);
  const std::vector<float> sys = Float32s(cs);
  for (int64_t r = 0; r < k; ++r)
    for (int64_t q = 0; q < k; ++q) model->cov_sys(r, q) = double(sys[std::size_t(r * k + q)]);
  auto jr = b.arrays.find("person_joint_fit_sd_ratio");  // optional (joint_fit.py joint_sd_ratios)
  if (jr != b.arrays.end()) {
    const std::vector<int64_t>& js = jr->second.shape;
    auto parts = b.arrays.find("skull_parts");
    const int64_t nv = parts != b.arrays.end() && parts->second.shape.size() == 1 ? parts->second.shape[0] : -1;
    bool good = jr->second.dtype == "float32" && (js.size() == 1 || (js.size() == 2 && js[1] == nv)) && js[0] >= 2;
    const std::size_t cols = js.size() == 2 ? std::size_t(nv) : 1;
    std::vector<double> ratio;
    if (good)
      for (float v : Float32s(jr->second)) ratio.push_back(double(v));
    for (std::size_t i = 0; good && i < ratio.size(); ++i) good = std::isfinite(ratio[i]) && (i < cols || ratio[i] > 0);
    if (good) {
      model->joint_fit_sd_ratio = ratio;
      model->joint_fit_sd_ratio_cols = cols;
    } else {
      model->joint_fit_sd_ratio_error = b.info.path + ": person_joint_fit_sd_ratio must be positive finite numbers [N+1] "
                                        "or [N+1, " + std::to_string(nv) + "] (skull vertices), got " + jr->second.dtype +
                                        " shape " + Shape(jr->second);
    }
  }
  return model;
}

int PersonResult::num_used() const {
  int n = 0;
  for (const PersonView& v : views) n += v.used;
  return n;
}

namespace {
// The bundle's face model for the joint fit (sdk/cranio/predictor.py _face_model("the joint multi-view fit")).
JointFaceModel JointModel(const Predictor::Impl& p) {
  const FaceModelArrays fm = BundleFaceModel(p, "the joint multi-view fit");
  if (!fm.consistent || fm.num_vertices != 468)
    throw Error(ErrorCode::kBundle, p.info.path + ": the joint multi-view fit needs face model arrays of consistent "
                                        "shapes: mean [468,3], shape_basis [K,468,3], expression_basis [E,468,3], "
                                        "jaw_weights [468], jaw_hinge [2,3] (float32)");
  return MakeJointFaceModel(fm.mean.data(), fm.num_vertices, fm.shape_basis.data(), fm.num_shape,
                            fm.expression_basis.data(), fm.num_expression, fm.jaw_weights.data(), fm.jaw_hinge.data());
}

void NeedPersonModel(const Predictor::Impl& p) {
  if (!p.regressor)
    throw Error(ErrorCode::kInvalidArgument, "PredictPerson makes a skull, but this Predictor was created with "
                                             "output_skull = false");
  if (!p.person)
    throw Error(ErrorCode::kBundle, p.info.path + ": the bundle has no multi-view error model (manifest person_model "
                                                  "and the person_* arrays; bundles built since #15 have it)");
}
}  // namespace

PersonResult Predictor::PredictPerson(const std::vector<ImageView>& images, const PersonOptions& options) const {
  if (images.empty()) throw Error(ErrorCode::kInvalidArgument, "PredictPerson takes a non-empty list of images");
  NeedPersonModel(*impl_);
  std::vector<PersonView> views;
  std::vector<std::array<int, 2>> sizes;
  for (std::size_t i = 0; i < images.size(); ++i) {
    PersonView v;
    v.index = int(i);
    std::vector<Face> found = Predict(images[i]);
    if (!found.empty()) {
      v.has_face = true;
      v.face = std::move(found[0]);
    } else {
      v.reason = "no face found";
    }
    views.push_back(std::move(v));
    sizes.push_back({images[i].width, images[i].height});
  }
  return PredictPerson(views, sizes, options);
}

PersonResult Predictor::PredictPerson(const std::vector<PersonView>& views, const std::vector<std::array<int, 2>>& sizes,
                                      const PersonOptions& options) const {
  const Impl& p = *impl_;
  if (views.empty()) throw Error(ErrorCode::kInvalidArgument, "PredictPerson takes a non-empty list of views");
  if (sizes.size() != views.size())
    throw Error(ErrorCode::kInvalidArgument, "PredictPerson: " + std::to_string(sizes.size()) + " image sizes for " +
                                                 std::to_string(views.size()) + " views");
  NeedPersonModel(p);
  const PersonModel& model = *p.person;
  PersonResult res;
  res.d2_threshold = model.d2_threshold;
  std::vector<int> have;
  for (std::size_t i = 0; i < views.size(); ++i) {
    PersonView v;
    v.index = int(i);
    v.has_face = views[i].has_face;
    if (v.has_face) {
      v.face = views[i].face;
      if (!v.face.has_face_params || Eigen::Index(v.face.face_params.shape.size()) != model.cov_sys.rows())
        throw Error(ErrorCode::kInvalidArgument, "PredictPerson: view " + std::to_string(i) + ": its face has " +
                                                     (v.face.has_face_params ? std::to_string(v.face.face_params.shape.size())
                                                                             : std::string("no")) +
                                                     " shape coefficients; this bundle's face_fit gives " +
                                                     std::to_string(model.cov_sys.rows()));
      have.push_back(int(i));
    } else {
      v.reason = views[i].reason;
    }
    res.views.push_back(std::move(v));
  }
  if (have.empty()) {
    std::string m = "no face found in any of the " + std::to_string(views.size()) + " images: ";
    for (std::size_t i = 0; i < views.size(); ++i) m += (i ? "; image " : "image ") + std::to_string(i) + ": " + views[i].reason;
    throw Error(ErrorCode::kNoFace, m);
  }
  std::vector<Eigen::VectorXd> shapes;
  std::vector<Eigen::MatrixXd> covs;
  for (int i : have) {
    const FaceParams& fp = res.views[std::size_t(i)].face.face_params;
    Eigen::VectorXd s(Eigen::Index(fp.shape.size()));
    for (std::size_t j = 0; j < fp.shape.size(); ++j) s[Eigen::Index(j)] = double(fp.shape[j]);
    shapes.push_back(s);
    const double yaw = std::fabs(EulerDegrees(fp.rotation).yaw);
    std::size_t bin = 0;  // np.searchsorted(yaw_edges, yaw): edges below yaw
    while (bin < model.yaw_edges.size() && model.yaw_edges[bin] < yaw) ++bin;
    covs.push_back(model.cov_ind[bin]);
  }
  const Combined c = CombineShapes(shapes, covs, model.d2_threshold);
  double jaw_sum = 0;
  int n_used = 0;
  for (std::size_t j = 0; j < have.size(); ++j) {
    PersonView& v = res.views[std::size_t(have[j])];
    v.used = c.used[j] != 0;
    if (!std::isnan(c.d2[j])) v.mahalanobis2 = c.d2[j];
    if (!v.used)
      v.reason = "face does not match the other views (Mahalanobis\xC2\xB2 " + Fixed1(c.d2[j]) + " > " +
                 Fixed1(model.d2_threshold) + ")";
    else {
      jaw_sum += double(v.face.face_params.jaw);
      ++n_used;
    }
  }
  // the skull's jaw: the mean over the used views (np.mean of float64, summed in view order)
  res.jaw = float(jaw_sum / double(n_used));
  const int k = int(c.shape.size());
  res.shape.resize(std::size_t(k));
  for (int j = 0; j < k; ++j) res.shape[std::size_t(j)] = float(c.shape[j]);
  double sd_ratio = model.fit_sd_ratio[std::min(std::size_t(n_used), model.fit_sd_ratio.size() - 1)];
  const double* sd_ratio_row = nullptr;  // the joint fit's ratio per skull vertex (a [N+1, V] array), else null
  const JointFitSettings joint_cfg;
  bool joint_inputs = true;  // every kept view has its landmarks and image size (else Python skips the fit too)
  for (std::size_t j = 0; j < have.size(); ++j)
    if (c.used[j]) {
      const std::array<int, 2>& sz = sizes[std::size_t(have[j])];
      joint_inputs = joint_inputs && sz[0] > 0 && sz[1] > 0 && !res.views[std::size_t(have[j])].face.landmarks.empty();
    }
  if (options.joint_fit && n_used >= joint_cfg.min_views && joint_inputs) {
    // sdk/cranio/joint_fit.py (predict_person with joint): the joint fit of the kept views, from their face_fit
    // outputs, in the images' pixel frames (principal point = the centre, the default focal length)
    const JointFaceModel jm = JointModel(p);
    std::vector<JointView> jv;
    std::vector<Eigen::MatrixXd> used_covs;
    for (std::size_t j = 0; j < have.size(); ++j) {
      if (!c.used[j]) continue;
      const Face& f = res.views[std::size_t(have[j])].face;
      const FaceParams& fp = f.face_params;
      if (f.landmarks.size() < std::size_t(3 * jm.num_vertices))
        throw Error(ErrorCode::kInvalidArgument, "PredictPerson: view " + std::to_string(have[j]) + " has " +
                                                     std::to_string(f.landmarks.size() / 3) +
                                                     " landmarks; the joint multi-view fit needs 468");
      JointView v;
      v.landmarks.assign(f.landmarks.begin(), f.landmarks.begin() + 3 * jm.num_vertices);  // the first 468
      v.width = sizes[std::size_t(have[j])][0];
      v.height = sizes[std::size_t(have[j])][1];
      v.shape = shapes[j];
      v.expression.resize(Eigen::Index(fp.expression.size()));
      for (std::size_t i = 0; i < fp.expression.size(); ++i) v.expression[Eigen::Index(i)] = double(fp.expression[i]);
      v.jaw = double(fp.jaw);
      v.rotation = Eigen::Vector3d(fp.rotation[0], fp.rotation[1], fp.rotation[2]);
      v.translation = Eigen::Vector3d(fp.translation[0], fp.translation[1], fp.translation[2]);
      v.scale = double(fp.scale);
      jv.push_back(std::move(v));
      used_covs.push_back(covs[j]);
    }
    JointFitResult joint;
    try {
      joint = JointFit(jm, jv, joint_cfg);
    } catch (const std::invalid_argument& e) {
      throw Error(ErrorCode::kRuntime, std::string("the joint multi-view fit: ") + e.what());
    }
    // plausibility (joint_distance): Mahalanobis² of the joint shape from the face_fit mean under face_fit's
    // error covariance for that mean, cov_sys + mean(cov_ind) / n
    Eigen::MatrixXd cm = Eigen::MatrixXd::Zero(k, k);
    for (const Eigen::MatrixXd& cv : used_covs) cm += cv;
    cm /= double(used_covs.size());
    const Eigen::MatrixXd cov = model.cov_sys + cm / double(used_covs.size());
    const Eigen::VectorXd d = joint.shape - c.shape;
    const double d2 = d.dot(cov.partialPivLu().solve(d));
    res.joint_mahalanobis2 = d2;
    res.joint_max_mahalanobis2 = joint_cfg.max_d2;
    if (d2 <= joint_cfg.max_d2) {
      if (!model.joint_fit_sd_ratio_error.empty()) throw Error(ErrorCode::kBundle, model.joint_fit_sd_ratio_error);
      res.combination = "joint";
      for (int j = 0; j < k; ++j) res.shape[std::size_t(j)] = float(joint.shape[j]);
      double js = 0;
      for (double x : joint.jaw) js += x;
      res.jaw = float(js / double(joint.jaw.size()));
      if (!model.joint_fit_sd_ratio.empty()) {
        const std::size_t cols = model.joint_fit_sd_ratio_cols;
        const std::size_t row = std::min(std::size_t(n_used), model.joint_fit_sd_ratio.size() / cols - 1);
        if (cols == 1)
          sd_ratio = model.joint_fit_sd_ratio[row];
        else
          sd_ratio_row = model.joint_fit_sd_ratio.data() + row * cols;
      }
    }
  }
  int nc = 0, nv = 0;
  res.skull_coeffs = p.regressor->Run(res.shape, 1, k, SexCovariate(p.options.sex), &nc);
  std::vector<float> verts = p.decoder->Run(res.skull_coeffs, 1, nc, std::vector<float>{res.jaw}, res.shape, k, &nv);
  if (std::size_t(nv) != p.skull_parts->size())
    throw Error(ErrorCode::kRuntime, "skull_decoder: produced " + std::to_string(nv) + " vertices but skull_parts has " +
                                         std::to_string(p.skull_parts->size()));
  res.skull.vertices = std::move(verts);
  res.skull.faces = p.skull_faces;
  res.skull.parts = p.skull_parts;
  res.skull.part_names = p.part_names;
  if (p.skull_sd) {  // float32 steps as numpy: reg, fit * float32(ratio), sqrt(reg * reg + fit * fit)
    const float ratio = float(sd_ratio);
    auto sd = std::make_shared<std::vector<float>>(p.skull_sd_reg.size());
    double acc = 0;
    for (std::size_t i = 0; i < sd->size(); ++i) {
      const float r = p.skull_sd_reg[i], f = p.skull_sd_fit[i] * (sd_ratio_row ? float(sd_ratio_row[i]) : ratio);
      (*sd)[i] = std::sqrt(r * r + f * f);
      acc += double((*sd)[i]) * double((*sd)[i]);
    }
    if (!sd->empty()) res.skull_sd_mm = std::sqrt(acc / double(sd->size()));
    res.skull.sd_mm = sd;
  }
  return res;
}

// The cranio.person v1 document (docs/result_schema.md): the Python CLI's keys in its order; the values are
// the contract (float32 numbers exact once parsed), the text is nlohmann's (json_write.h).
std::string PersonJson(const std::vector<PersonInput>& inputs, const BundleInfo& bundle, const PersonResult& r,
                       const std::string& skull_file, int indent) {
  using json_write::Finite;
  using json_write::Floats;
  using json_write::Json;
  try {
    Json d = Json::object();
    d["schema"] = "cranio.person";
    d["schema_version"] = 1;
    d["bundle"] = Json::object({{"name", bundle.name}, {"version", bundle.version}});
    d["num_views"] = r.views.size();
    d["num_used"] = r.num_used();
    d["combination"] = r.combination;
    if (r.joint_mahalanobis2 >= 0) {  // the joint fit ran (kept or not)
      d["joint_mahalanobis2"] = Finite(r.joint_mahalanobis2, "joint_mahalanobis2");
      d["joint_max_mahalanobis2"] = Finite(r.joint_max_mahalanobis2, "joint_max_mahalanobis2");
    }
    d["mahalanobis2_threshold"] = Finite(r.d2_threshold, "mahalanobis2_threshold");
    d["shape"] = Floats(r.shape.data(), r.shape.size(), "shape");
    d["jaw"] = Floats(&r.jaw, 1, "jaw");
    d["skull_coeffs"] = Floats(r.skull_coeffs.data(), r.skull_coeffs.size(), "skull_coeffs");
    if (r.skull.sd_mm && r.skull_sd_mm >= 0) d["skull_sd_mm"] = Finite(r.skull_sd_mm, "skull_sd_mm");
    Json views = Json::array();
    for (std::size_t i = 0; i < r.views.size(); ++i) {
      const PersonView& v = r.views[i];
      Json vd = Json::object();
      vd["index"] = v.index;
      vd["used"] = v.used;
      if (!v.used) vd["reason"] = v.reason;
      if (v.has_face) {
        const FaceParams& fp = v.face.face_params;
        const Euler e = EulerDegrees(fp.rotation);
        vd["pose"] = Json::object({{"rotation", Floats(fp.rotation.data(), 3, "pose.rotation")},
                                   {"translation", Floats(fp.translation.data(), 3, "pose.translation")},
                                   {"scale", Finite(double(fp.scale), "pose.scale")}, {"yaw", Finite(e.yaw, "pose.yaw")},
                                   {"pitch", Finite(e.pitch, "pose.pitch")}, {"roll", Finite(e.roll, "pose.roll")}});
        vd["score"] = Finite(double(v.face.score), "score");
        vd["face_params"] = Json::object({{"expression", Floats(fp.expression.data(), fp.expression.size(), "expression")},
                                          {"jaw", Floats(&fp.jaw, 1, "jaw")}});
      }
      if (v.mahalanobis2 >= 0) vd["mahalanobis2"] = Finite(v.mahalanobis2, "mahalanobis2");
      if (i < inputs.size()) {
        vd["input"] = inputs[i].name;
        vd["image_size"] = Json::array({inputs[i].width, inputs[i].height});
      }
      views.push_back(vd);
    }
    d["views"] = views;
    d["outputs"] = Json::object({{"skull", skull_file}});
    return json_write::Dump(d, indent);
  } catch (const json_write::NonFinite& e) {  // NaN/inf: a bug upstream, never invalid JSON
    throw Error(ErrorCode::kRuntime, std::string("person result contains a non-finite number (") + e.what() + ")");
  }
}

}  // namespace cranio
