// The pipeline's stages, one per ONNX model (docs/contract.md "ONNX models in a bundle"). Each feeds
// and fetches tensors by the contract's names; all numeric work is inside the graphs.
#pragma once

#include <vector>

#include "model.h"

namespace cranio {

struct Detections {
  int n = 0;
  std::vector<float> boxes, keypoints, scores, rois;  // [n,4] [n,6,2] [n] [n,2,3]
  std::vector<std::string> sources;                   // [n] model key of the detector of each face
  void Truncate(int m);                               // keep the first m
};

class Detector {
 public:
  Detector(const Bundle& b, const std::string& key, const ModelOptions& options) : model_(b, key, options) {}
  Detections Run(const PreparedImage& image, float score_threshold) const;
 private:
  Model model_;
};

// A full-range detection overlapping a short-range one by more than this IoU is the same face.
constexpr double kMergeIou = 0.3;
// IoU of two boxes (xmin, ymin, xmax, ymax) in double, as sdk/cranio/stages/detector.py box_iou.
double BoxIoU(const float* a, const float* b);
// All of primary plus the faces of extra overlapping none of them, stably sorted by descending score
// (sdk/cranio/stages/detector.py merge_detections).
Detections MergeDetections(const Detections& primary, const Detections& extra, double iou = kMergeIou);

struct LandmarkResult {
  int n = 0;
  int num_landmarks = 468;                 // 468 (Face Mesh) or 478 (attention mesh: + 10 iris points)
  std::vector<float> landmarks, presence;  // [n,num_landmarks,3] [n]
  // re-crop outputs (landmarkers exported with them; empty otherwise): [n,2,3] [n] [n]
  std::vector<float> landmark_rois, roll_offset, in_image;
};

class Landmarker {
 public:
  // key: "landmarker", or "landmarker_attention" (PredictorOptions::refine_landmarks)
  Landmarker(const Bundle& b, const ModelOptions& options, const std::string& key = "landmarker");
  // rois: the first n detector rois [n,2,3]; one graph run per roi (landmarker.cc says why).
  LandmarkResult Run(const PreparedImage& image, const float* rois, int n) const;
  bool has_recrop() const { return recrop_; }
  int num_landmarks() const { return num_landmarks_; }
 private:
  LandmarkResult RunBatch(const PreparedImage& image, const float* rois, int n) const;
  Model model_;
  bool recrop_ = false;
  int num_landmarks_ = 468;
};

struct FitResult {
  int n = 0, num_shape = 0, num_expression = 0;
  std::vector<float> shape, expression, jaw, rotation, translation, scale;
};

class FaceFitter {
 public:
  FaceFitter(const Bundle& b, const ModelOptions& options) : model_(b, "face_fit", options) {}
  FitResult Run(const float* landmarks, int n) const;  // landmarks [n,468,3]
 private:
  Model model_;
};

class SkullRegressor {
 public:
  SkullRegressor(const Bundle& b, const ModelOptions& options) : model_(b, "skull_regressor", options) {}
  // returns [n, C] coefficients
  std::vector<float> Run(const std::vector<float>& shape, int n, int num_shape, float sex, int* num_coeffs) const;
 private:
  Model model_;
};

class SkullDecoder {
 public:
  SkullDecoder(const Bundle& b, const ModelOptions& options);
  // returns [n, V, 3] vertices; shape [n, num_shape] is fed when the model takes it (skin clearance)
  std::vector<float> Run(const std::vector<float>& coeffs, int n, int num_coeffs, const std::vector<float>& jaw,
                         const std::vector<float>& shape, int num_shape, int* num_vertices) const;
 private:
  Model model_;
  bool takes_shape_ = false;
};

constexpr int kNumLandmarks = 468;  // the face fit's: the Face Mesh (the first 468 of the attention mesh's 478)
constexpr int kNumRefinedLandmarks = 478;
// Attention-mesh iris points (centre, then the right, top, left, bottom edge), subject's right eye first.
constexpr int kIrisStart[2] = {468, 473};
// (x, y, radius) px of the subject's right and left iris from 478 landmarks (sdk/cranio/face.py
// iris_from_landmarks: radius = (|right - left edge| + |top - bottom edge|) / 4, float32 in that order).
void IrisFromLandmarks(const float* landmarks, float out[6]);

}  // namespace cranio
