// Fit the face model to a 3D face or head scan (any topology, any rigid placement): sdk/cranio/scan_fit.py's
// algorithm written for C++, in the same steps (spread check, deterministic pose search of the mean face over
// a fixed candidate table, MAP fit of pose, jaw, shape and expression, scoring and refusal) with the same
// constants. Eigen for the linear algebra, nanoflann for exact k-nearest neighbours (both header-only). No
// random draws, and no emulation of numpy: the two runtimes agree numerically, not bitwise
// (docs/runtime_cpp.md "Scan fit" gives the tolerances).
#pragma once

#include <cstdint>
#include <memory>
#include <stdexcept>
#include <string>
#include <vector>

#include <Eigen/Dense>

namespace cranio {
namespace scan_fit {

using Points = Eigen::Matrix<double, Eigen::Dynamic, 3, Eigen::RowMajor>;
using Triangles = Eigen::Matrix<int64_t, Eigen::Dynamic, 3, Eigen::RowMajor>;

// What Python raises as ValueError / RuntimeError inside fit_face_to_scan; the predictor reports it as
// "<scan>: face model fit failed: <message>".
struct FitError : std::runtime_error {
  using std::runtime_error::runtime_error;
};

// Python's NoFaceFound: the scan holds no face; what() is "no face found in scan: <reason>".
struct NoFaceFound : FitError {
  explicit NoFaceFound(const std::string& why) : FitError("no face found in scan: " + why), reason(why) {}
  std::string reason;
};

// The linear face model (docs/contract.md "The face decoder's math"), in double.
struct FaceModel {
  Points mean;                      // [V,3]
  std::vector<Points> basis;        // shape components then expression components, each [V,3]
  int num_shape = 0, num_expression = 0;
  Eigen::VectorXd jaw_weights;      // [V]
  Eigen::Vector3d hinge, axis;      // jaw_hinge rows
  Triangles faces;                  // [F,3]; empty = none
};

// check_face_model: shapes and finiteness (FitError naming the array).
FaceModel MakeFaceModel(const float* mean, int num_vertices, const float* shape_basis, int num_shape,
                        const float* expression_basis, int num_expression, const float* jaw_weights,
                        const float* jaw_hinge, const uint32_t* faces, int num_faces);

// Millimetres per scan unit: "mm", "cm", "m", "in", "auto" (told from the bounding-box diagonal), or
// factor > 0 (a number of mm per unit; then `name` is ignored).
struct Units {
  std::string name = "mm";
  double factor = 0;
  bool is_number = false;
  std::string Repr() const;  // as Python's repr(units) in messages
};
double ScanUnitsToMm(const Points& scan_vertices, const Units& units);

struct FitOptions {  // MapFit's options in scan_fit.py
  int iterations = 40;  // scan_fit.py MAP_ITERATIONS
  double shape_prior = 1.0, expression_prior = 1.0, noise_mm = 1.0;
  bool fit_expression = true, fit_jaw = true;
  double jaw_lo = -0.1, jaw_hi = 0.6;
  double point_weight = 0.1, tol = 1e-3, shape_limit = 4.0, expression_lo = -1.0, expression_hi = 1.5;
  double effective_samples = 400.0;
};

struct FitResult {
  Eigen::VectorXd shape, expression;  // [K], [E]
  double jaw = 0;
  Eigen::Matrix3d rotation;           // head -> scan
  Eigen::Vector3d translation;        // scan units
  double scale = 1;                   // scan units per mm
  double residual_mm = 0, inlier_fraction = 0;
  double pose_score_mm = 0, score_mm = 0, feature_mm = 0;  // robust residuals: pose search, final, nose/eyes
  double mahalanobis = 0, mahalanobis_limit = 0;          // of the shape; limit: chi(K) 99.9 %
  bool plausible = true;                                  // mahalanobis <= mahalanobis_limit
  Points vertices;                    // fitted face in the scan frame and units
};

// Mahalanobis distance of shape coefficients (in prior SDs) and its chi(K) 99.9 % limit (Wilson-Hilferty).
void ShapePlausibility(const Eigen::VectorXd& shape, double* distance, double* limit);

// fit_face_to_scan(scan_vertices, scan_faces or None, model, units=...). `faces` may be null (point cloud).
// Throws NoFaceFound when the scan holds no face, FitError for other problems.
FitResult FitFaceToScan(const Points& scan_vertices, const Triangles* faces, const FaceModel& model,
                        const Units& units, const FitOptions& options = {});

// Helpers, exposed for the unit tests.
Eigen::Matrix3d RotationMatrix(const Eigen::Vector3d& axis_angle);
Eigen::Vector3d RotationVector(const Eigen::Matrix3d& rotation);
Points DecodeFace(const FaceModel& m, const Eigen::VectorXd& shape, const Eigen::VectorXd& expression, double jaw);
// Closest point on triangle (a, b, c) to p (Ericson's region tests, in scan_fit.py's branch order).
Eigen::Vector3d ClosestPointOnTriangle(const Eigen::Vector3d& p, const Eigen::Vector3d& a, const Eigen::Vector3d& b,
                                       const Eigen::Vector3d& c);

// Exact k-nearest neighbours over a fixed point set: a nanoflann k-d tree on the float32 points (as the
// Python runtime's OpenCV FLANN single k-d tree), distances recomputed in double and sorted stably.
class NearestNeighbours {
 public:
  explicit NearestNeighbours(const Points& points);
  ~NearestNeighbours();
  NearestNeighbours(const NearestNeighbours&) = delete;
  NearestNeighbours& operator=(const NearestNeighbours&) = delete;
  // For each query row: k indices and squared distances, nearest first (k is capped at the point count).
  void Query(const Points& queries, int k, std::vector<int64_t>* indices, std::vector<double>* d2) const;
  const Points& points() const { return points_; }
  int64_t size() const { return points_.rows(); }

 private:
  struct Tree;
  Points points_;
  std::unique_ptr<Tree> tree_;
};

}  // namespace scan_fit
}  // namespace cranio
