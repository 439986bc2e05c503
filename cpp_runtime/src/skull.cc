// Skull regressor (face shape + sex -> 50 PCA coefficients) and decoder (coefficients + jaw [+ face shape,
// whose face the skull is kept inside] -> vertices, mm).
#include "stages.h"

namespace cranio {

std::vector<float> SkullRegressor::Run(const std::vector<float>& shape, int n, int num_shape, float sex,
                                       int* num_coeffs) const {
  std::vector<float> sexes(std::size_t(n), sex);
  int64_t s0[2] = {n, num_shape}, s1[2] = {n, 1};
  std::vector<Ort::Value> in;
  in.push_back(Ort::Value::CreateTensor<float>(CpuMemory(), const_cast<float*>(shape.data()), shape.size(), s0, 2));
  in.push_back(Ort::Value::CreateTensor<float>(CpuMemory(), sexes.data(), sexes.size(), s1, 2));
  auto out = model_.Run({"shape", "sex"}, in, {"skull_coeffs"});
  if (out[0].shape.size() != 2 || out[0].shape[0] != n)
    throw Error(ErrorCode::kRuntime, "skull_regressor: output shape disagrees with the batch");
  *num_coeffs = int(out[0].shape[1]);
  return std::move(out[0].f32);
}

SkullDecoder::SkullDecoder(const Bundle& b, const ModelOptions& options) : model_(b, "skull_decoder", options) {
  // Optional input: decoders with skin clearance also take the face identity shape.
  for (const TensorSpec& t : b.models.at("skull_decoder").inputs)
    if (t.name == "shape") takes_shape_ = true;
}

std::vector<float> SkullDecoder::Run(const std::vector<float>& coeffs, int n, int num_coeffs,
                                     const std::vector<float>& jaw, const std::vector<float>& shape, int num_shape,
                                     int* num_vertices) const {
  int64_t s0[2] = {n, num_coeffs}, s1[2] = {n, 1}, s2[2] = {n, num_shape};
  std::vector<Ort::Value> in;
  in.push_back(Ort::Value::CreateTensor<float>(CpuMemory(), const_cast<float*>(coeffs.data()), coeffs.size(), s0, 2));
  in.push_back(Ort::Value::CreateTensor<float>(CpuMemory(), const_cast<float*>(jaw.data()), jaw.size(), s1, 2));
  std::vector<const char*> names = {"skull_coeffs", "jaw"};
  if (takes_shape_) {
    in.push_back(Ort::Value::CreateTensor<float>(CpuMemory(), const_cast<float*>(shape.data()), shape.size(), s2, 2));
    names.push_back("shape");
  }
  auto out = model_.Run(names, in, {"vertices"});
  if (out[0].shape.size() != 3 || out[0].shape[0] != n || out[0].shape[2] != 3)
    throw Error(ErrorCode::kRuntime, "skull_decoder: output shape disagrees with the batch");
  *num_vertices = int(out[0].shape[1]);
  return std::move(out[0].f32);
}

}  // namespace cranio
