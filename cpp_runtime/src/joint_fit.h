// The joint multi-view fit (issue #15 item 3): one identity shape fitted to the landmarks of several photos of
// one person in full perspective. A port of sdk/cranio/joint_fit.py joint_fit (Levenberg-Marquardt in float64,
// analytic Jacobian, numerical in jaw only) in the same steps and the same constants; Eigen instead of
// numpy/LAPACK, so the two runtimes agree numerically, not bitwise.
#pragma once

#include <cmath>
#include <stdexcept>
#include <vector>

#include <Eigen/Dense>

namespace cranio {

// sdk/cranio/joint_fit.py JOINT: priors, noise floor, robust scale, iterations.
struct JointFitSettings {
  double focal_35mm = 35.0, focal_log_sd = 0.5, expression_sd = 0.5, jaw_mean = 0.0, jaw_sd = 0.2;
  double z_weight = 0.5, z_scale_log_sd = 0.1, data_weight = 0.1;
  int min_views = 2;
  double max_d2 = 200.0;  // predict_person keeps the mean above this Mahalanobis² of the joint shape
  double noise_floor_iod = 0.003, huber = 3.0;
  int iterations = 15, damping_tries = 8;
};

// The linear face model (docs/contract.md "The face decoder's math") in double, laid out for the fit.
struct JointFaceModel {
  int num_vertices = 0, num_shape = 0, num_expression = 0;
  Eigen::VectorXd mean;              // [V*3] (vertex-major x, y, z)
  Eigen::MatrixXd shape_basis;       // [V*3, K]: column k is component k
  Eigen::MatrixXd expression_basis;  // [V*3, E]
  Eigen::VectorXd jaw_weights;       // [V]
  Eigen::Vector3d hinge, axis;       // jaw_hinge rows
};
// From the bundle's float32 arrays: mean [V,3], shape_basis [K,V,3], expression_basis [E,V,3],
// jaw_weights [V], jaw_hinge [2,3] (shapes checked by the caller).
JointFaceModel MakeJointFaceModel(const float* mean, int num_vertices, const float* shape_basis, int num_shape,
                                  const float* expression_basis, int num_expression, const float* jaw_weights,
                                  const float* jaw_hinge);

// One view: its landmarks (>= V points of x, y, z px; NaN points are dropped), the image size (px; the
// principal point is the centre), an optional known focal length (px; <= 0 or NaN: default_focal_px) and the
// view's face_fit outputs as the start (shape [K], expression [E], jaw, axis-angle rotation head -> camera,
// translation px in the image frame, scale px per mm).
struct JointView {
  std::vector<double> landmarks;  // [>= V*3]
  double width = 0, height = 0;
  double focal_px = 0;
  Eigen::VectorXd shape, expression;
  double jaw = 0;
  Eigen::Vector3d rotation = Eigen::Vector3d::Zero(), translation = Eigen::Vector3d::Zero();
  double scale = 1;
};

// joint_fit's JointFit: the shared shape [K] and per view (input order) expression, jaw, rotation, scale,
// translation (px, relative to the principal point), focal length (px), landmark noise (px); iterations run.
struct JointFitResult {
  Eigen::VectorXd shape;
  std::vector<Eigen::VectorXd> expression;
  std::vector<double> jaw, scale, focal_px, noise_px;
  std::vector<Eigen::Matrix3d> rotation;
  std::vector<Eigen::Vector3d> translation;
  int iterations = 0;
};

// Focal length (px) of a focal_35mm 35 mm-equivalent lens on a width x height photo (default_focal_px).
double DefaultFocalPx(double width, double height, const JointFitSettings& settings = JointFitSettings());

// Throws std::invalid_argument for inconsistent inputs (no views, wrong sizes, a non-positive scale).
JointFitResult JointFit(const JointFaceModel& model, const std::vector<JointView>& views,
                        const JointFitSettings& settings = JointFitSettings());

}  // namespace cranio
