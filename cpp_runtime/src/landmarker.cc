// Face Mesh landmarker: the affine crop to 192x192 and the mapping back to image pixels are in the graph.
// Landmarkers exported with the re-crop outputs (landmark_rois, roll_offset, in_image) also return the
// ROI their landmarks imply, the crop's roll error and the fraction of landmarks inside the image.
// 468 landmarks (Face Mesh) or 478 (the attention mesh: the same 468 refined, then 10 iris points).
#include <cmath>
#include <string>

#include "stages.h"

namespace cranio {

Landmarker::Landmarker(const Bundle& b, const ModelOptions& options, const std::string& key) : model_(b, key, options) {
  int found = 0;
  for (const TensorSpec& t : b.models.at(key).outputs)
    if (t.name == "landmark_rois" || t.name == "roll_offset" || t.name == "in_image") ++found;
  recrop_ = found == 3;  // all three or none (sdk/cranio/stages/landmarker.py RECROP_OUTPUTS)
  for (const TensorSpec& t : b.models.at(key).outputs) {
    if (t.name != "landmarks") continue;
    if (t.dims.size() != 3 || (t.dims[1] != kNumLandmarks && t.dims[1] != kNumRefinedLandmarks) || t.dims[2] != 3)
      throw Error(ErrorCode::kBundle, key + ": output landmarks must have shape [N, 468, 3] or [N, 478, 3]");
    num_landmarks_ = int(t.dims[1]);
  }
}

void IrisFromLandmarks(const float* lm, float out[6]) {
  for (int e = 0; e < 2; ++e) {
    const float* p = lm + std::size_t(kIrisStart[e]) * 3;  // centre, right, top, left, bottom edge
    const float hx = p[3] - p[9], hy = p[4] - p[10];
    const float vx = p[6] - p[12], vy = p[7] - p[13];
    const float h = std::sqrt(hx * hx + hy * hy), v = std::sqrt(vx * vx + vy * vy);
    out[e * 3] = p[0];
    out[e * 3 + 1] = p[1];
    out[e * 3 + 2] = (h + v) * 0.25f;
  }
}

// One face per graph run, as the Python runtime (stages/landmarker.py): ONNX Runtime runs 4 crops in one
// batch ~8 % slower than 4 runs of one (the activations of several crops outgrow the cache), and
// roll_offset's last bits depend on the batch (vectorised loop tails), so both runtimes must split the same way.
LandmarkResult Landmarker::Run(const PreparedImage& image, const float* rois, int n) const {
  if (n <= 1) return RunBatch(image, rois, n);
  LandmarkResult r;
  r.n = n;
  r.num_landmarks = num_landmarks_;
  for (int i = 0; i < n; ++i) {
    LandmarkResult one = RunBatch(image, rois + std::size_t(i) * 6, 1);
    for (auto [to, from] : {std::pair{&r.landmarks, &one.landmarks}, {&r.presence, &one.presence},
                            {&r.landmark_rois, &one.landmark_rois}, {&r.roll_offset, &one.roll_offset},
                            {&r.in_image, &one.in_image}})
      to->insert(to->end(), from->begin(), from->end());
  }
  return r;
}

LandmarkResult Landmarker::RunBatch(const PreparedImage& image, const float* rois, int n) const {
  int64_t ishape[3] = {image.height, image.width, 3};
  int64_t rshape[3] = {n, 2, 3};
  std::vector<Ort::Value> in;
  in.push_back(Ort::Value::CreateTensor<uint8_t>(CpuMemory(), const_cast<uint8_t*>(image.data), image.size(),
                                                 ishape, 3));
  in.push_back(Ort::Value::CreateTensor<float>(CpuMemory(), const_cast<float*>(rois), std::size_t(n) * 6, rshape, 3));
  std::vector<const char*> names = {"landmarks", "presence"};
  if (recrop_) names.insert(names.end(), {"landmark_rois", "roll_offset", "in_image"});
  auto out = model_.Run({"image", "rois"}, in, names);
  if (out[0].shape != std::vector<int64_t>{n, num_landmarks_, 3} || out[1].shape != std::vector<int64_t>{n} ||
      (recrop_ && (out[2].shape != std::vector<int64_t>{n, 2, 3} || out[3].shape != std::vector<int64_t>{n} ||
                   out[4].shape != std::vector<int64_t>{n})))
    throw Error(ErrorCode::kRuntime, "landmarker: output shapes do not match the " + std::to_string(n) + " rois given");
  LandmarkResult r;
  r.n = n;
  r.num_landmarks = num_landmarks_;
  r.landmarks = std::move(out[0].f32);
  r.presence = std::move(out[1].f32);
  if (recrop_) {
    r.landmark_rois = std::move(out[2].f32);
    r.roll_offset = std::move(out[3].f32);
    r.in_image = std::move(out[4].f32);
  }
  return r;
}

}  // namespace cranio
