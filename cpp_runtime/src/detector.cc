// Face detector (BlazeFace short / full range): letterbox, anchors decoding and NMS are inside the graph.
#include "stages.h"

namespace cranio {

Detections Detector::Run(const PreparedImage& image, float score_threshold) const {
  int64_t ishape[3] = {image.height, image.width, 3};
  int64_t tshape[1] = {1};
  std::vector<Ort::Value> in;
  in.push_back(Ort::Value::CreateTensor<uint8_t>(CpuMemory(), const_cast<uint8_t*>(image.data), image.size(),
                                                 ishape, 3));
  in.push_back(Ort::Value::CreateTensor<float>(CpuMemory(), &score_threshold, 1, tshape, 1));
  auto out = model_.Run({"image", "score_threshold"}, in, {"boxes", "keypoints", "scores", "rois"});
  Detections d;
  d.n = int(out[2].shape.at(0));
  if (out[0].shape != std::vector<int64_t>{d.n, 4} || out[1].shape != std::vector<int64_t>{d.n, 6, 2} ||
      out[3].shape != std::vector<int64_t>{d.n, 2, 3})
    throw Error(ErrorCode::kRuntime, model_.key() + ": detector outputs disagree on the number of faces");
  d.boxes = std::move(out[0].f32);
  d.keypoints = std::move(out[1].f32);
  d.scores = std::move(out[2].f32);
  d.rois = std::move(out[3].f32);
  return d;
}

}  // namespace cranio
