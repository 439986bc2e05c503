// The joint multi-view fit (src/joint_fit.cc): recovery of a known shape from synthetic perspective views of
// a small random face model, its input checks, and (CRANIO_JOINT_FIXTURE set, tests/test_joint_fit_cpp.py)
// a fit of the inputs the pytest wrote, whose result it compares with the Python runtime's joint_fit; with
// CRANIO_PERSON_FIXTURE, PredictPerson on faces the pytest wrote (its accepted joint path end to end).
#include <gtest/gtest.h>

#include <cmath>
#include <cstdlib>
#include <fstream>
#include <random>

#include <nlohmann/json.hpp>

#include "bundle.h"
#include "cranio/cranio.h"
#include "joint_fit.h"

namespace {

using cranio::JointFaceModel;
using cranio::JointFitResult;
using cranio::JointView;

Eigen::Matrix3d Rod(const Eigen::Vector3d& r) {
  const double t = r.norm();
  if (t < 1e-12) return Eigen::Matrix3d::Identity();
  return Eigen::AngleAxisd(t, r / t).toRotationMatrix();
}

// A face-like random model: 468 points on a half ellipsoid (mm), a jaw hinged at the lower points.
JointFaceModel RandomModel(int k, int e, std::mt19937* rng) {
  std::normal_distribution<double> g(0.0, 1.0);
  std::uniform_real_distribution<double> uni(-1.0, 1.0);
  const int nv = 468;
  std::vector<float> mean(nv * 3), sb(std::size_t(k) * nv * 3), eb(std::size_t(e) * nv * 3), jw(nv);
  for (int p = 0; p < nv; ++p) {
    const double x = uni(*rng), y = uni(*rng);
    mean[3 * p] = float(65 * x), mean[3 * p + 1] = float(90 * y);
    mean[3 * p + 2] = float(50 * std::sqrt(std::max(0.0, 1 - 0.5 * (x * x + y * y))));
    jw[p] = float(y < -0.3 ? std::min(1.0, -y) : 0.0);
  }
  for (float& v : sb) v = float(2.0 * g(*rng));
  for (float& v : eb) v = float(1.0 * g(*rng));
  const float hinge[6] = {0, -10, -60, 1, 0, 0};
  return cranio::MakeJointFaceModel(mean.data(), nv, sb.data(), k, eb.data(), e, jw.data(), hinge);
}

// The perspective observation model of joint_fit.py, written out independently of the fitter.
std::vector<double> Observe(const JointFaceModel& m, const Eigen::VectorXd& shape, const Eigen::VectorXd& expr, double jaw,
                            const Eigen::Matrix3d& rot, double scale, const Eigen::Vector3d& trans_img, double w, double h) {
  const Eigen::VectorXd v0 = m.mean + m.shape_basis * shape + m.expression_basis * expr;
  const Eigen::Matrix3d rj = Rod(m.axis * jaw);
  const double f = cranio::DefaultFocalPx(w, h);
  std::vector<double> out(std::size_t(m.num_vertices) * 3);
  for (int p = 0; p < m.num_vertices; ++p) {
    const Eigen::Vector3d x = v0.segment<3>(3 * p);
    const Eigen::Vector3d opened = rj * (x - m.hinge) + m.hinge;  // the jaw rotated about its hinge
    const Eigen::Vector3d vert = x + m.jaw_weights[p] * (opened - x);
    const Eigen::Vector3d cam = scale * (rot * vert) + trans_img - Eigen::Vector3d(w / 2, h / 2, 0);
    const double den = 1 + cam[2] / f;
    out[std::size_t(3 * p)] = cam[0] / den + w / 2;
    out[std::size_t(3 * p + 1)] = cam[1] / den + h / 2;
    out[std::size_t(3 * p + 2)] = cam[2];
  }
  return out;
}

TEST(JointFit, RecoversAKnownShapeFromThreePerspectiveViews) {
  std::mt19937 rng(7);
  std::normal_distribution<double> g(0.0, 1.0);
  const int k = 8, e = 3;
  const JointFaceModel m = RandomModel(k, e, &rng);
  Eigen::VectorXd truth(k);
  for (int i = 0; i < k; ++i) truth[i] = 0.8 * g(rng);
  const Eigen::Matrix3d front = Eigen::Vector3d(1, -1, -1).asDiagonal();  // head -> camera of a frontal face
  std::vector<JointView> views;
  const double yaws[3] = {-0.5, 0.0, 0.45};
  for (int v = 0; v < 3; ++v) {
    Eigen::VectorXd expr(e);
    for (int i = 0; i < e; ++i) expr[i] = 0.2 * g(rng);
    const double jaw = 0.05 * v;
    const Eigen::Matrix3d rot = front * Rod(Eigen::Vector3d(0.1, yaws[v], 0.05 * v));
    const Eigen::Vector3d t(320 + 10 * v, 250 - 5 * v, 0);
    JointView jv;
    jv.width = 640, jv.height = 480;
    jv.landmarks = Observe(m, truth, expr, jaw, rot, 3.0, t, 640, 480);
    // the start: face_fit-like outputs, off in every parameter
    jv.shape = Eigen::VectorXd::Zero(k);
    jv.expression = Eigen::VectorXd::Zero(e);
    jv.jaw = 0;
    const Eigen::AngleAxisd aa(Rod(Eigen::Vector3d(0.03, -0.04, 0.02)) * rot);
    jv.rotation = aa.angle() * aa.axis();
    jv.translation = t + Eigen::Vector3d(6, -4, 0);
    jv.scale = 3.0 * 0.93;
    views.push_back(jv);
  }
  views[1].landmarks[3 * 100] = std::nan("");  // a dropped landmark
  const JointFitResult r = cranio::JointFit(m, views);
  ASSERT_EQ(r.shape.size(), k);
  EXPECT_GE(r.iterations, 2);
  EXPECT_LT((r.shape - truth).cwiseAbs().maxCoeff(), 0.02) << "fit " << r.shape.transpose() << "\ntruth " << truth.transpose();
  for (int v = 0; v < 3; ++v) {
    EXPECT_NEAR(r.scale[std::size_t(v)], 3.0, 0.03);
    EXPECT_NEAR(r.jaw[std::size_t(v)], 0.05 * v, 0.02);
    EXPECT_LT(r.noise_px[std::size_t(v)], 0.3);  // exact landmarks: the fit explains them
    EXPECT_TRUE(std::isfinite(r.focal_px[std::size_t(v)]));
  }
  // one view's starting shape is far from the truth; the joint fit moved it
  EXPECT_GT(truth.cwiseAbs().maxCoeff(), 0.5);
}

TEST(JointFit, RejectsInconsistentInputs) {
  std::mt19937 rng(1);
  const JointFaceModel m = RandomModel(4, 2, &rng);
  JointView v;
  v.width = 100, v.height = 100;
  v.landmarks.assign(468 * 3, 1.0);
  v.shape = Eigen::VectorXd::Zero(4);
  v.expression = Eigen::VectorXd::Zero(2);
  EXPECT_THROW(cranio::JointFit(m, {}), std::invalid_argument);
  JointView bad = v;
  bad.landmarks.resize(467 * 3);
  EXPECT_THROW(cranio::JointFit(m, {v, bad}), std::invalid_argument);
  bad = v;
  bad.shape = Eigen::VectorXd::Zero(3);
  EXPECT_THROW(cranio::JointFit(m, {v, bad}), std::invalid_argument);
  bad = v;
  bad.scale = 0;
  EXPECT_THROW(cranio::JointFit(m, {v, bad}), std::invalid_argument);
  bad = v;
  bad.width = 0;
  EXPECT_THROW(cranio::JointFit(m, {v, bad}), std::invalid_argument);
}

// Driven by tests/test_joint_fit_cpp.py: CRANIO_JOINT_FIXTURE names a JSON file {"bundle": path, "views": [{
// "landmarks" [V*3] (null for NaN), "width", "height", "shape", "expression", "jaw", "rotation", "translation", "scale"}]};
// the fit of those views with the bundle's face model is written to CRANIO_JOINT_OUT for the pytest to
// compare with Python's joint_fit.
TEST(JointFit, FixtureFromPytest) {
  const char* in = std::getenv("CRANIO_JOINT_FIXTURE");
  const char* out = std::getenv("CRANIO_JOINT_OUT");
  if (!in || !out) GTEST_SKIP() << "CRANIO_JOINT_FIXTURE / CRANIO_JOINT_OUT not set (tests/test_joint_fit_cpp.py sets them)";
  std::ifstream f(in);
  const nlohmann::json doc = nlohmann::json::parse(f);
  const cranio::Bundle b = cranio::LoadBundle(doc["bundle"].get<std::string>());
  auto arr = [&](const char* key) { return cranio::Float32s(b.arrays.at(key)); };
  const std::vector<float> mean = arr("face_mean"), sb = arr("face_shape_basis"), eb = arr("face_expression_basis"),
                           jw = arr("face_jaw_weights"), jh = arr("jaw_hinge");
  const int nv = int(b.arrays.at("face_mean").shape[0]), k = int(b.arrays.at("face_shape_basis").shape[0]),
            e = int(b.arrays.at("face_expression_basis").shape[0]);
  const JointFaceModel m = cranio::MakeJointFaceModel(mean.data(), nv, sb.data(), k, eb.data(), e, jw.data(), jh.data());
  auto vec = [](const nlohmann::json& j) {
    const std::vector<double> x = j.get<std::vector<double>>();
    return Eigen::VectorXd(Eigen::Map<const Eigen::VectorXd>(x.data(), Eigen::Index(x.size())));
  };
  std::vector<JointView> views;
  for (const nlohmann::json& jv : doc["views"]) {
    JointView v;
    for (const nlohmann::json& x : jv["landmarks"])  // null: a NaN landmark (JSON has no NaN)
      v.landmarks.push_back(x.is_null() ? std::nan("") : x.get<double>());
    v.width = jv["width"].get<double>(), v.height = jv["height"].get<double>();
    v.shape = vec(jv["shape"]), v.expression = vec(jv["expression"]);
    v.jaw = jv["jaw"].get<double>(), v.scale = jv["scale"].get<double>();
    v.rotation = vec(jv["rotation"]), v.translation = vec(jv["translation"]);
    views.push_back(v);
  }
  const JointFitResult r = cranio::JointFit(m, views);
  nlohmann::json o;
  o["shape"] = std::vector<double>(r.shape.data(), r.shape.data() + r.shape.size());
  o["jaw"] = r.jaw, o["scale"] = r.scale, o["focal_px"] = r.focal_px, o["noise_px"] = r.noise_px;
  o["iterations"] = r.iterations;
  o["expression"] = nlohmann::json::array();
  o["rotation"] = nlohmann::json::array();
  o["translation"] = nlohmann::json::array();
  for (std::size_t v = 0; v < views.size(); ++v) {
    o["expression"].push_back(std::vector<double>(r.expression[v].data(), r.expression[v].data() + r.expression[v].size()));
    std::vector<double> rm;
    for (int i = 0; i < 3; ++i)
      for (int j = 0; j < 3; ++j) rm.push_back(r.rotation[v](i, j));
    o["rotation"].push_back(rm);
    o["translation"].push_back(std::vector<double>(r.translation[v].data(), r.translation[v].data() + 3));
  }
  std::ofstream(out) << o.dump();
  EXPECT_TRUE(r.shape.allFinite());
}

// Driven by tests/test_joint_fit_cpp.py: CRANIO_PERSON_FIXTURE names a JSON file {"bundle": path, "joint": bool,
// "views": [{"width", "height", "score", "landmarks" [V*3], "face_params": {"shape", "expression", "jaw",
// "rotation", "translation", "scale"}}]}: faces as Predict gives them; PredictPerson's result for them
// (person.json without inputs) is written to CRANIO_PERSON_OUT for the pytest to compare with Python's
// predict_person on the same faces (or {"error", "code"} when it throws cranio::Error).
TEST(JointFit, PersonFixtureFromPytest) {
  const char* in = std::getenv("CRANIO_PERSON_FIXTURE");
  const char* out = std::getenv("CRANIO_PERSON_OUT");
  if (!in || !out) GTEST_SKIP() << "CRANIO_PERSON_FIXTURE / CRANIO_PERSON_OUT not set (tests/test_joint_fit_cpp.py sets them)";
  std::ifstream f(in);
  const nlohmann::json doc = nlohmann::json::parse(f);
  cranio::PredictorOptions opts;
  opts.bundle_path = doc["bundle"].get<std::string>();
  const auto predictor = cranio::Predictor::Create(opts);
  std::vector<cranio::PersonView> views;
  std::vector<std::array<int, 2>> sizes;
  for (const nlohmann::json& jv : doc["views"]) {
    cranio::PersonView v;
    v.has_face = true;
    v.face.score = jv["score"].get<float>();
    v.face.landmarks = jv["landmarks"].get<std::vector<float>>();
    const nlohmann::json& fp = jv["face_params"];
    v.face.face_params.shape = fp["shape"].get<std::vector<float>>();
    v.face.face_params.expression = fp["expression"].get<std::vector<float>>();
    v.face.face_params.jaw = fp["jaw"].get<float>();
    v.face.face_params.rotation = fp["rotation"].get<std::array<float, 3>>();
    v.face.face_params.translation = fp["translation"].get<std::array<float, 3>>();
    v.face.face_params.scale = fp["scale"].get<float>();
    views.push_back(v);
    sizes.push_back({jv["width"].get<int>(), jv["height"].get<int>()});
  }
  cranio::PersonOptions po;
  po.joint_fit = doc["joint"].get<bool>();
  cranio::PersonResult r;
  try {
    r = predictor->PredictPerson(views, sizes, po);
  } catch (const cranio::Error& e) {  // the pytest checks bad bundles' errors too
    std::ofstream(out) << nlohmann::json({{"error", e.what()}, {"code", int(e.code())}}).dump();
    return;
  }
  std::ofstream(out) << cranio::PersonJson({}, predictor->bundle_info(), r, "person.skull.ply", -1);
  EXPECT_EQ(r.num_used(), int(views.size()));
}

}  // namespace
