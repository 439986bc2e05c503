// Scan input in the library: --scan-units parsing, geometry helpers, a
// fit on the fixture bundle's face model, and every bad-input path of PredictScan / cranio_predict_scan
// (clear error naming the problem, no crash).
#include <gtest/gtest.h>

#include <algorithm>
#include <cmath>
#include <cstring>
#include <numeric>
#include <random>
#include <set>

#include "bundle.h"
#include "cranio/cranio.h"
#include "cranio/cranio_c.h"
#include "result_json.h"
#include "scan_fit.h"
#include "test_util.h"

using namespace cranio_test;
namespace sf = cranio::scan_fit;

namespace {

TEST(ScanUnits, NumbersAndNames) {
  for (const char* num : {"25.4", " 1.5e3 ", ".5", "5.", "-Infinity", "nan", "1e400"})
    EXPECT_TRUE(cranio::ScanUnits::Parse(num).is_number) << num;
  EXPECT_EQ(cranio::ScanUnits::Parse(" 1.5e3 ").mm_per_unit, 1500.0);
  for (const char* name : {"", " ", "0x10", "1e", "nan(1)", "1.2.3", "mm", "e5", "+-1", "10 mm"}) {
    EXPECT_FALSE(cranio::ScanUnits::Parse(name).is_number) << name;
    EXPECT_EQ(cranio::ScanUnits::Parse(name).name, name);
  }
  EXPECT_TRUE(cranio::ScanUnits::Parse("25.4").is_number);
  EXPECT_EQ(cranio::ScanUnits::Parse("25.4").mm_per_unit, 25.4);
  EXPECT_FALSE(cranio::ScanUnits::Parse("auto").is_number);
  EXPECT_EQ(cranio::ScanUnits::Parse("cm").name, "cm");
}

TEST(ScanFitGeometry, RotationsAndClosestPoints) {
  const Eigen::Vector3d r(0.3, -1.2, 0.5);
  EXPECT_LT((sf::RotationVector(sf::RotationMatrix(r)) - r).norm(), 1e-12);
  const Eigen::Vector3d near_pi(0, 3.14159, 0);
  EXPECT_LT((sf::RotationVector(sf::RotationMatrix(near_pi)) - near_pi).norm(), 1e-6);
  EXPECT_LT((sf::RotationVector(Eigen::Matrix3d::Identity())).norm(), 1e-15);
  const Eigen::Vector3d a(0, 0, 0), b(1, 0, 0), c(0, 1, 0);
  auto cp = [&](double x, double y, double z) { return sf::ClosestPointOnTriangle({x, y, z}, a, b, c); };
  EXPECT_LT((cp(0.2, 0.2, 5) - Eigen::Vector3d(0.2, 0.2, 0)).norm(), 1e-15);  // interior
  EXPECT_EQ(cp(-1, -1, 0), a);                                                  // vertex regions
  EXPECT_EQ(cp(2, -0.5, 1), b);
  EXPECT_EQ(cp(-0.5, 3, 0), c);
  EXPECT_LT((cp(0.5, -2, 0) - Eigen::Vector3d(0.5, 0, 0)).norm(), 1e-15);     // edge ab
  EXPECT_LT((cp(-2, 0.5, 0) - Eigen::Vector3d(0, 0.5, 0)).norm(), 1e-15);     // edge ac
  EXPECT_LT((cp(1, 1, 0) - Eigen::Vector3d(0.5, 0.5, 0)).norm(), 1e-15);      // edge bc
}

TEST(ScanFitGeometry, NearestNeighboursAreExact) {
  std::mt19937 g(3);
  std::uniform_real_distribution<double> u(-50, 50);
  sf::Points pts(500, 3), q(60, 3);
  for (Eigen::Index i = 0; i < pts.size(); ++i) pts.data()[i] = u(g);
  for (Eigen::Index i = 0; i < q.size(); ++i) q.data()[i] = u(g);
  sf::NearestNeighbours nn(pts);
  std::vector<int64_t> idx;
  std::vector<double> d2;
  nn.Query(q, 3, &idx, &d2);
  for (Eigen::Index i = 0; i < q.rows(); ++i) {
    std::vector<std::pair<double, int64_t>> all;
    for (Eigen::Index j = 0; j < pts.rows(); ++j) all.emplace_back((pts.row(j) - q.row(i)).squaredNorm(), j);
    std::sort(all.begin(), all.end());
    for (int k = 0; k < 3; ++k) EXPECT_EQ(idx[std::size_t(i) * 3 + std::size_t(k)], all[std::size_t(k)].second);
  }
}

// The fixture bundle's face model, decoded with known parameters and placed rigidly: a synthetic scan.
struct SyntheticScan {
  std::vector<float> vertices;
  std::vector<uint32_t> faces;
  Eigen::Matrix3d rot;
  Eigen::Vector3d t;
};

SyntheticScan MakeScan() {
  const cranio::Bundle b = cranio::LoadBundle(FixtureBundle());
  auto floats = [&](const char* key) {
    const auto& a = b.arrays.at(key);
    std::vector<float> v(a.bytes->size() / 4);
    std::memcpy(v.data(), a.bytes->data(), a.bytes->size());
    return v;
  };
  const auto mean = floats("face_mean"), sb = floats("face_shape_basis"), eb = floats("face_expression_basis"),
             jw = floats("face_jaw_weights"), jh = floats("jaw_hinge");
  const auto& fa = b.arrays.at("face_faces");
  std::vector<uint32_t> faces(fa.bytes->size() / 4);
  std::memcpy(faces.data(), fa.bytes->data(), fa.bytes->size());
  const int nv = int(mean.size() / 3), k = int(b.arrays.at("face_shape_basis").shape[0]),
            e = int(b.arrays.at("face_expression_basis").shape[0]);
  const sf::FaceModel m = sf::MakeFaceModel(mean.data(), nv, sb.data(), k, eb.data(), e, jw.data(), jh.data(),
                                            faces.data(), int(faces.size() / 3));
  Eigen::VectorXd shape = Eigen::VectorXd::Zero(k), expr = Eigen::VectorXd::Zero(e);
  for (int i = 0; i < k; ++i) shape[i] = 0.5 * std::sin(1.7 * i + 0.3);
  const sf::Points v = sf::DecodeFace(m, shape, expr, 0.1);
  SyntheticScan s;
  s.rot = sf::RotationMatrix({0.3, -1.2, 0.5});
  s.t = {100.0, -40.0, 500.0};
  for (Eigen::Index i = 0; i < v.rows(); ++i) {
    const Eigen::Vector3d p = s.rot * v.row(i).transpose() + s.t;
    for (int r = 0; r < 3; ++r) s.vertices.push_back(float(p[r]));
  }
  s.faces = faces;
  return s;
}

std::unique_ptr<cranio::Predictor> MakePredictor() {
  cranio::PredictorOptions cfg;
  cfg.bundle_path = FixtureBundle();
  return cranio::Predictor::Create(cfg);
}

TEST(PredictScan, FitsAFaceScanAndPlacesTheSkullInItsFrame) {
  const SyntheticScan s = MakeScan();
  auto p = MakePredictor();
  auto view = cranio::MeshView::Float(s.vertices.data(), s.vertices.size() / 3, s.faces.data(), s.faces.size() / 3);
  const std::vector<cranio::Face> faces = p->PredictScan(view);
  ASSERT_EQ(faces.size(), 1u);
  const cranio::Face& f = faces[0];
  EXPECT_TRUE(f.from_scan);
  EXPECT_TRUE(f.landmarks.empty());
  EXPECT_LT(f.scan_fit.residual_mm, 2.0);
  EXPECT_GT(f.scan_fit.inlier_fraction, 0.5);
  EXPECT_EQ(f.skull_coeffs.size(), 50u);
  EXPECT_FLOAT_EQ(f.face_params.scale, 1.0f);
  // the fixture face is a smooth ellipsoid cap: only its forward axis and apex are determined, not the roll
  // about the forward axis (as in Python's test)
  const Eigen::Matrix3d r = sf::RotationMatrix({f.face_params.rotation[0], f.face_params.rotation[1], f.face_params.rotation[2]});
  const double ang = std::acos(std::clamp(r.col(2).dot(s.rot.col(2)), -1.0, 1.0)) * 180 / M_PI;
  EXPECT_LT(ang, 15.0);
  const Eigen::Vector3d t(f.face_params.translation[0], f.face_params.translation[1], f.face_params.translation[2]);
  const Eigen::Vector3d apex(0.0, 20.0, 100.0);
  EXPECT_LT(((r * apex + t) - (s.rot * apex + s.t)).norm(), 25.0);
  EXPECT_TRUE(f.scan_fit.plausible);
  EXPECT_GT(f.scan_fit.mahalanobis_limit, 0.0);
  // the skull is in the scan's frame: near the scan, not at the head-frame origin
  Eigen::Vector3d c = Eigen::Vector3d::Zero();
  for (std::size_t i = 0; i < f.skull.vertices.size(); i += 3)
    c += Eigen::Vector3d(f.skull.vertices[i], f.skull.vertices[i + 1], f.skull.vertices[i + 2]);
  c /= double(f.skull.num_vertices());
  EXPECT_LT((c - s.t).norm(), 200.0);
  // the same scan as float64, in centimetres, gives the same fit scaled
  std::vector<double> cm(s.vertices.begin(), s.vertices.end());
  for (double& x : cm) x = double(float(x)) / 10.0;
  auto view_cm = cranio::MeshView::Double(cm.data(), cm.size() / 3, s.faces.data(), s.faces.size() / 3);
  const auto faces_cm = p->PredictScan(view_cm, cranio::ScanUnits::Named("cm"));
  ASSERT_EQ(faces_cm.size(), 1u);
  EXPECT_FLOAT_EQ(faces_cm[0].face_params.scale, 0.1f);
  const auto doc = nlohmann::ordered_json::parse(
      cranio_tools::ResultJson(cranio_tools::ResultInput{"scan.ply", "scan", 0, 0, ""}, p->bundle_info(), faces, {}));
  EXPECT_EQ(doc["input_type"], "scan");
  EXPECT_EQ(doc["faces"][0]["skull_frame"], "scan");
  EXPECT_FALSE(doc.contains("image_size"));
  EXPECT_FALSE(doc["faces"][0].contains("landmarks"));
  EXPECT_EQ(float(doc["faces"][0]["skull_coeffs"][0].get<double>()), faces[0].skull_coeffs[0]);
}

TEST(PredictScan, ScansWithoutAFaceAreRefused) {
  auto p = MakePredictor();
  std::mt19937 g(3);
  std::uniform_real_distribution<float> u(-150.f, 150.f);
  std::vector<float> cloud(3000 * 3), line;
  for (float& x : cloud) x = u(g);
  for (int i = 0; i < 400; ++i)
    for (float c : {0.3f, 0.5f, 0.8f}) line.push_back(c * (-100.f + 0.5f * float(i)));
  const std::pair<std::vector<float>*, const char*> cases[] = {{&cloud, "robust residual"}, {&line, "collinear"}};
  for (const auto& c : cases) {
    try {
      p->PredictScan(cranio::MeshView::Float(c.first->data(), c.first->size() / 3));
      ADD_FAILURE() << "no error for " << c.second;
    } catch (const cranio::Error& e) {
      EXPECT_EQ(e.code(), cranio::ErrorCode::kNoFace) << e.what();
      EXPECT_NE(std::string(e.what()).find("no face found in scan: "), std::string::npos) << e.what();
      EXPECT_NE(std::string(e.what()).find(c.second), std::string::npos) << e.what();
    }
  }
  double d = 0, lim = 0;
  sf::ShapePlausibility(Eigen::VectorXd::Constant(53, 2.0), &d, &lim);
  EXPECT_NEAR(d, 2 * std::sqrt(53.0), 1e-12);
  EXPECT_GT(lim, 9.0);
  EXPECT_LT(lim, 10.0);
}

void ExpectScanError(const cranio::Predictor& p, const cranio::MeshView& v, const std::string& what,
                     const cranio::ScanUnits& u = cranio::ScanUnits()) {
  try {
    p.PredictScan(v, u);
    ADD_FAILURE() << "no error, expected: " << what;
  } catch (const cranio::Error& e) {
    EXPECT_EQ(e.code(), cranio::ErrorCode::kScan) << e.what();
    EXPECT_NE(std::string(e.what()).find(what), std::string::npos) << e.what();
  }
}

TEST(PredictScan, BadScansGiveClearErrors) {
  const SyntheticScan s = MakeScan();
  auto p = MakePredictor();
  const std::size_t nv = s.vertices.size() / 3, nf = s.faces.size() / 3;
  ExpectScanError(*p, cranio::MeshView::Float(nullptr, 0), "no vertices");
  ExpectScanError(*p, cranio::MeshView::Float(nullptr, 10), "vertices pointer is NULL");
  ExpectScanError(*p, cranio::MeshView::Float(s.vertices.data(), nv, nullptr, nf), "faces pointer is NULL");
  std::vector<float> nan = s.vertices;
  nan[7] = NAN;
  ExpectScanError(*p, cranio::MeshView::Float(nan.data(), nv, s.faces.data(), nf), "NaN or inf");
  std::vector<double> huge(s.vertices.begin(), s.vertices.end());
  huge[2] = 1e300;  // finite in double, inf as float32 (the Python Mesh's dtype)
  ExpectScanError(*p, cranio::MeshView::Double(huge.data(), nv, s.faces.data(), nf), "NaN or inf");
  std::vector<uint32_t> oob = s.faces;
  oob[5] = uint32_t(nv);
  ExpectScanError(*p, cranio::MeshView::Float(s.vertices.data(), nv, oob.data(), nf), "out of range");
  std::vector<int32_t> neg(s.faces.begin(), s.faces.end());
  neg[0] = -1;
  cranio::MeshView vneg = cranio::MeshView::Float(s.vertices.data(), nv);
  vneg.faces = neg.data();
  vneg.num_faces = nf;
  vneg.index_type = cranio::MeshView::IndexType::kInt32;
  ExpectScanError(*p, vneg, "face index -1 out of range");
  ExpectScanError(*p, cranio::MeshView::Float(s.vertices.data(), 4), "scan has only 4 vertices; need at least 10");
  ExpectScanError(*p, cranio::MeshView::Float(s.vertices.data(), nv, s.faces.data(), nf), "units must be one of",
                  cranio::ScanUnits::Named("furlong"));
  ExpectScanError(*p, cranio::MeshView::Float(s.vertices.data(), nv, s.faces.data(), nf),
                  "units factor must be a positive number", cranio::ScanUnits::Number(0));
  ExpectScanError(*p, cranio::MeshView::Float(s.vertices.data(), nv, s.faces.data(), nf),
                  "does not look like a face scan in millimetres", cranio::ScanUnits::Named("m"));
  std::vector<float> flat(30, 0.0f);  // 10 identical points: no extent
  ExpectScanError(*p, cranio::MeshView::Float(flat.data(), 10), "bounding-box diagonal is 0 mm");
  cranio::MeshView named = cranio::MeshView::Float(s.vertices.data(), 4);
  named.name = "head.ply";
  ExpectScanError(*p, named, "head.ply: face model fit failed: scan has only 4 vertices");
}

TEST(PredictScan, MissingFaceModelIsABundleError) {
  BundleCopy b;
  ojson m = b.Manifest();
  m["arrays"].erase("face_mean");
  b.SetManifest(m);
  cranio::PredictorOptions cfg = b.Options();
  auto p = cranio::Predictor::Create(cfg);
  const SyntheticScan s = MakeScan();
  try {
    p->PredictScan(cranio::MeshView::Float(s.vertices.data(), s.vertices.size() / 3, s.faces.data(), s.faces.size() / 3));
    ADD_FAILURE() << "no error";
  } catch (const cranio::Error& e) {
    EXPECT_EQ(e.code(), cranio::ErrorCode::kBundle);
    EXPECT_NE(std::string(e.what()).find("scan input needs the face model arrays ['face_mean']"), std::string::npos) << e.what();
  }
}

TEST(PredictScan, CApi) {
  const SyntheticScan s = MakeScan();
  cranio_options* o = cranio_options_create();
  ASSERT_EQ(cranio_options_set_bundle_path(o, FixtureBundle().c_str()), CRANIO_OK);
  cranio_predictor* p = nullptr;
  ASSERT_EQ(cranio_predictor_create(o, &p), CRANIO_OK);
  cranio_mesh mesh{s.vertices.data(), s.vertices.size() / 3, CRANIO_VERTEX_FLOAT32, s.faces.data(), s.faces.size() / 3,
                   CRANIO_INDEX_UINT32};
  cranio_result* r = nullptr;
  ASSERT_EQ(cranio_predict_scan(p, &mesh, nullptr, &r), CRANIO_OK) << cranio_last_error();
  EXPECT_EQ(cranio_result_num_faces(r), 1);
  EXPECT_EQ(cranio_result_is_scan(r), 1);
  double res = -1, inl = -1;
  EXPECT_EQ(cranio_result_scan_fit(r, 0, &res, &inl), CRANIO_OK);
  EXPECT_GE(res, 0.0);
  EXPECT_GT(inl, 0.5);
  int32_t n = -1;
  EXPECT_NE(cranio_result_skull_coeffs(r, 0, &n), nullptr);
  EXPECT_EQ(n, 50);
  EXPECT_EQ(cranio_result_landmarks(r, 0, &n), nullptr);  // no image detection for a scan
  EXPECT_EQ(n, 0);
  EXPECT_NE(std::string(cranio_last_error()).find("comes from a scan"), std::string::npos);
  EXPECT_EQ(cranio_result_box(r, 0), nullptr);
  EXPECT_EQ(cranio_result_scan_fit(r, 3, &res, &inl), CRANIO_ERROR_INVALID_ARGUMENT);
  // plausibility: the distance is the norm of the shape coefficients (prior SDs), the limit chi(K) 99.9 %
  int32_t plausible = -1, k = 0;
  double mah = -1, lim = -1;
  EXPECT_EQ(cranio_result_scan_plausibility(r, 0, &plausible, &mah, &lim), CRANIO_OK);
  const float* shape = cranio_result_face_shape(r, 0, &k);
  ASSERT_NE(shape, nullptr);
  double ss = 0;
  for (int32_t j = 0; j < k; ++j) ss += double(shape[j]) * double(shape[j]);
  EXPECT_NEAR(mah, std::sqrt(ss), 1e-4 * (1.0 + mah));
  const double kk = k, wh = 1.0 - 2.0 / (9.0 * kk) + 3.090232306167813 * std::sqrt(2.0 / (9.0 * kk));
  EXPECT_NEAR(lim, std::sqrt(kk * wh * wh * wh), 1e-9);
  EXPECT_EQ(plausible, mah <= lim ? 1 : 0);
  EXPECT_EQ(cranio_result_scan_plausibility(r, 0, nullptr, nullptr, nullptr), CRANIO_OK);
  EXPECT_EQ(cranio_result_scan_plausibility(r, 3, &plausible, &mah, &lim), CRANIO_ERROR_INVALID_ARGUMENT);
  EXPECT_EQ(cranio_result_scan_plausibility(nullptr, 0, &plausible, &mah, &lim), CRANIO_ERROR_INVALID_ARGUMENT);
  cranio_result_destroy(r);
  // bad input: status + message, never an exception or a crash
  r = reinterpret_cast<cranio_result*>(0x1);
  EXPECT_EQ(cranio_predict_scan(p, nullptr, "mm", &r), CRANIO_ERROR_INVALID_ARGUMENT);
  EXPECT_EQ(r, nullptr);
  EXPECT_EQ(cranio_predict_scan(nullptr, &mesh, "mm", &r), CRANIO_ERROR_INVALID_ARGUMENT);
  EXPECT_EQ(cranio_predict_scan(p, &mesh, "mm", nullptr), CRANIO_ERROR_INVALID_ARGUMENT);
  cranio_mesh bad = mesh;
  bad.vertex_type = 9;
  EXPECT_EQ(cranio_predict_scan(p, &bad, "mm", &r), CRANIO_ERROR_SCAN);
  bad = mesh;
  bad.num_vertices = 5;
  EXPECT_EQ(cranio_predict_scan(p, &bad, "mm", &r), CRANIO_ERROR_SCAN);  // faces now index past the vertices
  EXPECT_NE(std::string(cranio_last_error()).find("out of range"), std::string::npos);
  EXPECT_EQ(cranio_predict_scan(p, &mesh, "parsecs", &r), CRANIO_ERROR_SCAN);
  EXPECT_NE(std::string(cranio_last_error()).find("units must be one of"), std::string::npos);
  bad = mesh;
  bad.vertices = nullptr;
  EXPECT_EQ(cranio_predict_scan(p, &bad, "mm", &r), CRANIO_ERROR_SCAN);
  cranio_predictor_destroy(p);
  cranio_options_destroy(o);
}

}  // namespace
