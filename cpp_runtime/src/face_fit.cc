// Face fit: 468 image-space landmarks -> FLAME-style shape, expression, jaw and weak-perspective pose.
#include "stages.h"

namespace cranio {

FitResult FaceFitter::Run(const float* landmarks, int n) const {
  int64_t shape[3] = {n, kNumLandmarks, 3};
  std::vector<Ort::Value> in;
  in.push_back(Ort::Value::CreateTensor<float>(CpuMemory(), const_cast<float*>(landmarks),
                                               std::size_t(n) * kNumLandmarks * 3, shape, 3));
  auto out = model_.Run({"landmarks"}, in, {"shape", "expression", "jaw", "rotation", "translation", "scale"});
  FitResult r;
  r.n = n;
  r.num_shape = int(out[0].shape.at(1));
  r.num_expression = int(out[1].shape.at(1));
  const std::vector<int64_t> want[6] = {{n, r.num_shape}, {n, r.num_expression}, {n, 1}, {n, 3}, {n, 3}, {n, 1}};
  for (int i = 0; i < 6; ++i)
    if (out[i].shape != want[i]) throw Error(ErrorCode::kRuntime, "face_fit: output shapes disagree with the batch");
  r.shape = std::move(out[0].f32);
  r.expression = std::move(out[1].f32);
  r.jaw = std::move(out[2].f32);
  r.rotation = std::move(out[3].f32);
  r.translation = std::move(out[4].f32);
  r.scale = std::move(out[5].f32);
  return r;
}

}  // namespace cranio
