// Face Mesh landmarker: the affine crop to 192x192 and the mapping back to image pixels are in the graph.
// Landmarkers exported with the re-crop outputs (landmark_rois, roll_offset, in_image) also return the
// ROI their landmarks imply, the crop's roll error and the fraction of landmarks inside the image.
#include "stages.h"

namespace cranio {

Landmarker::Landmarker(const Bundle& b, int threads) : model_(b, "landmarker", threads) {
  int found = 0;
  for (const TensorSpec& t : b.models.at("landmarker").outputs)
    if (t.name == "landmark_rois" || t.name == "roll_offset" || t.name == "in_image") ++found;
  recrop_ = found == 3;  // all three or none (sdk/cranio/stages/landmarker.py RECROP_OUTPUTS)
}

LandmarkResult Landmarker::Run(const PreparedImage& image, const float* rois, int n) const {
  int64_t ishape[3] = {image.height, image.width, 3};
  int64_t rshape[3] = {n, 2, 3};
  std::vector<Ort::Value> in;
  in.push_back(Ort::Value::CreateTensor<uint8_t>(CpuMemory(), const_cast<uint8_t*>(image.data), image.size(),
                                                 ishape, 3));
  in.push_back(Ort::Value::CreateTensor<float>(CpuMemory(), const_cast<float*>(rois), std::size_t(n) * 6, rshape, 3));
  std::vector<const char*> names = {"landmarks", "presence"};
  if (recrop_) names.insert(names.end(), {"landmark_rois", "roll_offset", "in_image"});
  auto out = model_.Run({"image", "rois"}, in, names);
  if (out[0].shape != std::vector<int64_t>{n, kNumLandmarks, 3} || out[1].shape != std::vector<int64_t>{n} ||
      (recrop_ && (out[2].shape != std::vector<int64_t>{n, 2, 3} || out[3].shape != std::vector<int64_t>{n} ||
                   out[4].shape != std::vector<int64_t>{n})))
    throw Error(ErrorCode::kRuntime, "landmarker: output shapes do not match the " + std::to_string(n) + " rois given");
  LandmarkResult r;
  r.n = n;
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
