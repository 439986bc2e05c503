// Face Mesh landmarker: the affine crop to 192x192 and the mapping back to image pixels are in the graph.
#include "stages.h"

namespace cranio {

LandmarkResult Landmarker::Run(const PreparedImage& image, const float* rois, int n) const {
  int64_t ishape[3] = {image.height, image.width, 3};
  int64_t rshape[3] = {n, 2, 3};
  std::vector<Ort::Value> in;
  in.push_back(Ort::Value::CreateTensor<uint8_t>(CpuMemory(), const_cast<uint8_t*>(image.data), image.size(),
                                                 ishape, 3));
  in.push_back(Ort::Value::CreateTensor<float>(CpuMemory(), const_cast<float*>(rois), std::size_t(n) * 6, rshape, 3));
  auto out = model_.Run({"image", "rois"}, in, {"landmarks", "presence"});
  if (out[0].shape != std::vector<int64_t>{n, kNumLandmarks, 3} || out[1].shape != std::vector<int64_t>{n})
    throw Error(ErrorCode::kRuntime, "landmarker: output shapes do not match the " + std::to_string(n) + " rois given");
  LandmarkResult r;
  r.n = n;
  r.landmarks = std::move(out[0].f32);
  r.presence = std::move(out[1].f32);
  return r;
}

}  // namespace cranio
