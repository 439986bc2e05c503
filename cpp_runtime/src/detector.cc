// Face detector (BlazeFace short / full range): letterbox, anchors decoding and NMS are inside the graph.
// MergeDetections joins the short-range faces with the full-range fallback's (same rules and order as
// sdk/cranio/stages/detector.py, so both runtimes pass the same ROIs to the landmarker).
#include <algorithm>
#include <numeric>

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
  d.sources.assign(std::size_t(d.n), model_.key());
  return d;
}

void Detections::Truncate(int m) {
  if (m >= n) return;
  n = m;
  boxes.resize(std::size_t(m) * 4);
  keypoints.resize(std::size_t(m) * 12);
  scores.resize(std::size_t(m));
  rois.resize(std::size_t(m) * 6);
  sources.resize(std::size_t(m));
}

double BoxIoU(const float* a, const float* b) {
  const double iw = std::min(double(a[2]), double(b[2])) - std::max(double(a[0]), double(b[0]));
  const double ih = std::min(double(a[3]), double(b[3])) - std::max(double(a[1]), double(b[1]));
  if (iw <= 0.0 || ih <= 0.0) return 0.0;
  const double inter = iw * ih;
  const double area_a = (double(a[2]) - double(a[0])) * (double(a[3]) - double(a[1]));
  const double area_b = (double(b[2]) - double(b[0])) * (double(b[3]) - double(b[1]));
  const double uni = area_a + area_b - inter;
  return uni > 0.0 ? inter / uni : 0.0;
}

Detections MergeDetections(const Detections& primary, const Detections& extra, double iou) {
  // candidates: primary in order, then the extra faces that overlap no primary face
  std::vector<std::pair<const Detections*, int>> items;
  for (int i = 0; i < primary.n; ++i) items.emplace_back(&primary, i);
  for (int j = 0; j < extra.n; ++j) {
    bool overlaps = false;
    for (int i = 0; i < primary.n && !overlaps; ++i)
      overlaps = BoxIoU(&extra.boxes[std::size_t(j) * 4], &primary.boxes[std::size_t(i) * 4]) > iou;
    if (!overlaps) items.emplace_back(&extra, j);
  }
  std::stable_sort(items.begin(), items.end(), [](const auto& x, const auto& y) {
    return x.first->scores[std::size_t(x.second)] > y.first->scores[std::size_t(y.second)];
  });
  Detections d;
  d.n = int(items.size());
  for (const auto& [src, i] : items) {
    const std::size_t k = std::size_t(i);
    d.boxes.insert(d.boxes.end(), src->boxes.begin() + long(k * 4), src->boxes.begin() + long(k * 4 + 4));
    d.keypoints.insert(d.keypoints.end(), src->keypoints.begin() + long(k * 12), src->keypoints.begin() + long(k * 12 + 12));
    d.scores.push_back(src->scores[k]);
    d.rois.insert(d.rois.end(), src->rois.begin() + long(k * 6), src->rois.begin() + long(k * 6 + 6));
    d.sources.push_back(src->sources[k]);
  }
  return d;
}

}  // namespace cranio
