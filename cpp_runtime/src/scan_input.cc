// Scan input checks (MeshView) and units (ScanUnits), with the Python runtime's messages
// (sdk/cranio/predictor.py predict_scan, sdk/cranio/mesh.py Mesh).
#include <cmath>
#include <cstdlib>
#include <string>

#include "cranio/cranio.h"

namespace cranio {

MeshView MeshView::Float(const float* v, std::size_t nv, const uint32_t* f, std::size_t nf) {
  MeshView m;
  m.vertices = v;
  m.num_vertices = nv;
  m.vertex_type = VertexType::kFloat32;
  m.faces = f;
  m.num_faces = nf;
  m.index_type = IndexType::kUInt32;
  return m;
}

MeshView MeshView::Double(const double* v, std::size_t nv, const uint32_t* f, std::size_t nf) {
  MeshView m = Float(nullptr, nv, f, nf);
  m.vertices = v;
  m.vertex_type = VertexType::kFloat64;
  return m;
}

void MeshView::Validate() const {
  auto fail = [&](const std::string& why) { throw Error(ErrorCode::kScan, name + ": " + why); };
  if (vertex_type != VertexType::kFloat32 && vertex_type != VertexType::kFloat64) fail("unknown vertex type");
  if (index_type != IndexType::kInt32 && index_type != IndexType::kUInt32) fail("unknown face index type");
  if (num_vertices == 0) fail("mesh has no vertices");
  if (!vertices) fail("vertices pointer is NULL for " + std::to_string(num_vertices) + " vertices");
  if (num_vertices > (std::size_t(1) << 31)) fail("too many vertices (" + std::to_string(num_vertices) + ")");
  if (num_faces && !faces) fail("faces pointer is NULL for " + std::to_string(num_faces) + " faces");
  if (num_faces > (std::size_t(1) << 31)) fail("too many faces (" + std::to_string(num_faces) + ")");
  // vertices as the Python Mesh holds them (float32): a double too large for float32 is inf there too
  for (std::size_t i = 0; i < 3 * num_vertices; ++i) {
    const float x = vertex_type == VertexType::kFloat32 ? static_cast<const float*>(vertices)[i]
                                                         : float(static_cast<const double*>(vertices)[i]);
    if (!std::isfinite(x)) fail("vertex coordinates contain NaN or inf");
  }
  for (std::size_t i = 0; faces && i < 3 * num_faces; ++i) {
    const int64_t ix = index_type == IndexType::kUInt32 ? int64_t(static_cast<const uint32_t*>(faces)[i])
                                                        : int64_t(static_cast<const int32_t*>(faces)[i]);
    if (ix < 0 || uint64_t(ix) >= num_vertices)
      fail("mesh face index " + std::to_string(ix) + " out of range for " + std::to_string(num_vertices) + " vertices");
  }
}

ScanUnits ScanUnits::Named(const std::string& n) {
  ScanUnits u;
  u.name = n;
  return u;
}

ScanUnits ScanUnits::Number(double mm) {
  ScanUnits u;
  u.is_number = true;
  u.mm_per_unit = mm;
  u.name.clear();
  return u;
}

// --scan-units: a number (the whole text, surrounding whitespace allowed, as strtod reads it: decimal or exponent
// form, inf, nan; not hex or "nan(...)", which Python's float() refuses) is mm per unit, anything else a name.
ScanUnits ScanUnits::Parse(const std::string& text) {
  const std::size_t b = text.find_first_not_of(" \t\n\r\f\v"), e = text.find_last_not_of(" \t\n\r\f\v");
  if (b == std::string::npos) return Named(text);
  const std::string t = text.substr(b, e - b + 1);
  if (t.find_first_of("xX(") != std::string::npos) return Named(text);
  char* end = nullptr;
  const double v = std::strtod(t.c_str(), &end);
  return end == t.c_str() + t.size() ? Number(v) : Named(text);
}

}  // namespace cranio
