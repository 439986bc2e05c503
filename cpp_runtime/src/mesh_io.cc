// Mesh writers, byte-identical to sdk/cranio/mesh.py (OBJ with one 'o' group per part, %.9g
// coordinates and vertex normals, binary little-endian PLY with per-vertex normals and part, binary STL
// with float32 facet normals, glTF binary with one node per part and vertex normals).
#include <algorithm>
#include <array>
#include <map>
#include <cctype>
#include <charconv>
#include <cerrno>
#include <cmath>
#include <cstdio>
#include <cstring>

#include "cranio/cranio.h"
#include "json_write.h"

namespace cranio {
namespace {

template <typename T>
void PutLE(std::string& out, T v) {
  unsigned char b[sizeof(T)];
  std::memcpy(b, &v, sizeof(T));  // x86/ARM are little-endian; the bundle format is too
  out.append(reinterpret_cast<const char*>(b), sizeof(T));
}

std::vector<uint8_t> FaceParts(const Mesh& m) {
  std::size_t nf = m.num_faces();
  std::vector<uint8_t> out(nf, 0);
  if (m.parts)
    for (std::size_t f = 0; f < nf; ++f) out[f] = (*m.parts)[(*m.faces)[3 * f]];
  return out;
}

// (name, triangle indices) per part with triangles, or one "skull" group.
std::vector<std::pair<std::string, std::vector<std::size_t>>> Groups(const Mesh& m) {
  std::vector<std::pair<std::string, std::vector<std::size_t>>> out;
  std::size_t nf = m.num_faces();
  if (!m.parts || !m.part_names || m.part_names->empty()) {
    std::vector<std::size_t> all(nf);
    for (std::size_t i = 0; i < nf; ++i) all[i] = i;
    out.emplace_back("skull", std::move(all));
    return out;
  }
  std::vector<uint8_t> labels = FaceParts(m);
  for (std::size_t p = 0; p < m.part_names->size(); ++p) {
    std::vector<std::size_t> sel;
    for (std::size_t f = 0; f < nf; ++f)
      if (labels[f] == p) sel.push_back(f);
    if (!sel.empty()) out.emplace_back((*m.part_names)[p], std::move(sel));
  }
  return out;
}

// Area-weighted vertex normals as sdk/cranio/mesh.py _vertex_normals: float64 face normals, summed in
// numpy's np.add.at order (corner 0 of every face, then 1, then 2), normalised, rounded to float32;
// a vertex in no triangle gets +z.
std::vector<float> VertexNormals(const Mesh& m) {
  const std::size_t nv = m.num_vertices(), nf = m.num_faces();
  const float* v = m.vertices.data();
  const uint32_t* f = m.faces ? m.faces->data() : nullptr;
  std::vector<double> fn(nf * 3);
  for (std::size_t t = 0; t < nf; ++t) {
    double a[3], b[3], c[3];
    for (int i = 0; i < 3; ++i) {
      a[i] = v[3 * f[3 * t] + i]; b[i] = v[3 * f[3 * t + 1] + i]; c[i] = v[3 * f[3 * t + 2] + i];
    }
    const double e1[3] = {b[0] - a[0], b[1] - a[1], b[2] - a[2]}, e2[3] = {c[0] - a[0], c[1] - a[1], c[2] - a[2]};
    fn[3 * t] = e1[1] * e2[2] - e1[2] * e2[1];
    fn[3 * t + 1] = e1[2] * e2[0] - e1[0] * e2[2];
    fn[3 * t + 2] = e1[0] * e2[1] - e1[1] * e2[0];
  }
  std::vector<double> vn(nv * 3, 0.0);
  for (int k = 0; k < 3; ++k)
    for (std::size_t t = 0; t < nf; ++t)
      for (int i = 0; i < 3; ++i) vn[3 * f[3 * t + k] + i] += fn[3 * t + i];
  std::vector<float> vnorm(nv * 3);
  for (std::size_t i = 0; i < nv; ++i) {
    const double* p = &vn[3 * i];
    const double len = std::sqrt((p[0] * p[0] + p[1] * p[1]) + p[2] * p[2]);
    for (int c = 0; c < 3; ++c) vnorm[3 * i + c] = float(len > 0 ? p[c] / len : (c == 2 ? 1.0 : 0.0));
  }
  return vnorm;
}

namespace {
// std::to_chars with a precision is specified to give printf's bytes ("%.9g" here), without printf's
// per-call locale and format parsing: the OBJ text costs a fraction of the snprintf version.
inline char* PutG9(char* p, char* end, double x) { return std::to_chars(p, end, x, std::chars_format::general, 9).ptr; }
inline char* PutU(char* p, char* end, long long x) { return std::to_chars(p, end, x).ptr; }
void PutTriples(std::string& s, const char* tag, const float* xyz, std::size_t n) {
  const std::size_t tag_len = std::strlen(tag);
  char buf[96];
  char* const end = buf + sizeof buf;
  for (std::size_t i = 0; i < n; ++i) {
    char* p = buf;
    std::memcpy(p, tag, tag_len);
    p += tag_len;
    for (int c = 0; c < 3; ++c) {
      *p++ = ' ';
      p = PutG9(p, end, double(xyz[3 * i + c]));
    }
    *p++ = '\n';
    s.append(buf, std::size_t(p - buf));
  }
}
}  // namespace

std::string ToObj(const Mesh& m) {
  std::string s = "# cranio skull mesh, millimetres, head frame (+x subject's left, +y up, +z anterior)\n";
  s.reserve(s.size() + m.num_vertices() * 80 + m.num_faces() * 40);
  PutTriples(s, "v", m.vertices.data(), m.num_vertices());
  const std::vector<float> vn = VertexNormals(m);
  PutTriples(s, "vn", vn.data(), m.num_vertices());
  char buf[96];
  char* const end = buf + sizeof buf;
  for (const auto& g : Groups(m)) {
    if (g.second.empty()) continue;  // Python drops empty join results
    s += "o " + g.first + "\n";
    for (std::size_t f : g.second) {
      const uint32_t* t = &(*m.faces)[3 * f];
      char* p = buf;
      *p++ = 'f';
      for (int k = 0; k < 3; ++k) {
        const long long a = (long long)t[k] + 1;
        *p++ = ' ';
        p = PutU(p, end, a);
        *p++ = '/';
        *p++ = '/';
        p = PutU(p, end, a);
      }
      *p++ = '\n';
      s.append(buf, std::size_t(p - buf));
    }
  }
  return s;
}

std::string ToPly(const Mesh& m) {
  const bool has_parts = bool(m.parts);
  std::string h = "ply\nformat binary_little_endian 1.0\ncomment cranio skull mesh, millimetres, head frame\n";
  if (has_parts) {
    h += "comment part labels:";
    if (m.part_names)
      for (std::size_t i = 0; i < m.part_names->size(); ++i) h += " " + std::to_string(i) + "=" + (*m.part_names)[i];
    h += "\n";
  }
  h += "element vertex " + std::to_string(m.num_vertices()) +
       "\nproperty float x\nproperty float y\nproperty float z\nproperty float nx\nproperty float ny\nproperty float nz\n";
  if (has_parts) h += "property uchar part\n";
  const bool has_sd = bool(m.sd_mm);
  if (has_sd) h += "property float sd_mm\n";
  h += "element face " + std::to_string(m.num_faces()) + "\nproperty list uchar uint vertex_indices\nend_header\n";
  std::string s = h;
  s.reserve(h.size() + m.num_vertices() * 25 + m.num_faces() * 13);
  const std::vector<float> vn = VertexNormals(m);
  for (std::size_t i = 0; i < m.num_vertices(); ++i) {
    for (int c = 0; c < 3; ++c) PutLE(s, m.vertices[3 * i + c]);
    for (int c = 0; c < 3; ++c) PutLE(s, vn[3 * i + c]);
    if (has_parts) s.push_back(char((*m.parts)[i]));
    if (has_sd) PutLE(s, (*m.sd_mm)[i]);
  }
  for (std::size_t f = 0; f < m.num_faces(); ++f) {
    s.push_back(char(3));
    for (int c = 0; c < 3; ++c) PutLE(s, (*m.faces)[3 * f + c]);
  }
  return s;
}

std::string ToStl(const Mesh& m) {
  std::string s = "cranio skull mesh, millimetres, head frame";
  s.resize(80, ' ');
  PutLE(s, uint32_t(m.num_faces()));
  const float* v = m.vertices.data();
  for (std::size_t f = 0; f < m.num_faces(); ++f) {
    const uint32_t* t = &(*m.faces)[3 * f];
    const float* a = v + 3 * t[0]; const float* b = v + 3 * t[1]; const float* c = v + 3 * t[2];
    // float32 step by step in numpy's order (cross, then (x2+y2)+z2, sqrt, divide); the library is built
    // with -ffp-contract=off so no step is fused into an FMA.
    const float e1[3] = {b[0] - a[0], b[1] - a[1], b[2] - a[2]};
    const float e2[3] = {c[0] - a[0], c[1] - a[1], c[2] - a[2]};
    const float n[3] = {e1[1] * e2[2] - e1[2] * e2[1], e1[2] * e2[0] - e1[0] * e2[2], e1[0] * e2[1] - e1[1] * e2[0]};
    const float sq = (n[0] * n[0] + n[1] * n[1]) + n[2] * n[2];
    float len = std::sqrt(sq);
    for (int i = 0; i < 3; ++i) PutLE(s, len > 0 ? n[i] / len : 0.0f);
    for (const float* p : {a, b, c})
      for (int i = 0; i < 3; ++i) PutLE(s, p[i]);
    PutLE(s, uint16_t(0));
  }
  return s;
}


// glTF 2.0 binary as sdk/cranio/mesh.py to_glb: one mesh/node per part, float32 positions (mm) and
// area-weighted vertex normals (float64 accumulation in face order, as np.add.at), uint32 indices,
// a root node scaling by 0.001 (glTF's unit is the metre).
std::string ToGlb(const Mesh& m) {
  using json_write::Json;
  const std::size_t nv = m.num_vertices();
  const float* v = m.vertices.data();
  const uint32_t* f = m.faces->data();
  const std::vector<float> vnorm = VertexNormals(m);
  static const std::map<std::string, std::array<double, 3>> colours = {
      {"cranium", {0.91, 0.87, 0.78}}, {"mandible", {0.84, 0.78, 0.66}},
      {"upper_teeth", {1.0, 1.0, 0.94}}, {"lower_teeth", {0.97, 0.97, 0.88}}};
  std::string bin;
  Json views = Json::array(), accessors = Json::array(), meshes = Json::array(), nodes = Json::array(),
       materials = Json::array();
  auto add_view = [&](const std::string& data, int target) {
    views.push_back(Json::object({{"buffer", 0}, {"byteOffset", bin.size()}, {"byteLength", data.size()}, {"target", target}}));
    bin += data;
    bin.resize((bin.size() + 3) / 4 * 4, '\0');
    return int(views.size()) - 1;
  };
  for (const auto& g : Groups(m)) {
    std::vector<int64_t> remap(nv, -1);
    for (std::size_t t : g.second)
      for (int c = 0; c < 3; ++c) remap[f[3 * t + c]] = 0;
    std::string pos, nrm, idx, sd;
    int64_t next = 0;
    float lo[3] = {INFINITY, INFINITY, INFINITY}, hi[3] = {-INFINITY, -INFINITY, -INFINITY};
    for (std::size_t i = 0; i < nv; ++i) {
      if (remap[i] != 0) continue;
      remap[i] = next++;
      for (int c = 0; c < 3; ++c) {
        PutLE(pos, v[3 * i + c]);
        PutLE(nrm, vnorm[3 * i + c]);
        lo[c] = std::min(lo[c], v[3 * i + c]);
        hi[c] = std::max(hi[c], v[3 * i + c]);
      }
      if (m.sd_mm) PutLE(sd, (*m.sd_mm)[i]);
    }
    for (std::size_t t : g.second)
      for (int c = 0; c < 3; ++c) PutLE(idx, uint32_t(remap[f[3 * t + c]]));
    const int pv = add_view(pos, 34962), nvw = add_view(nrm, 34962), iv = add_view(idx, 34963);
    accessors.push_back(Json::object({{"bufferView", pv}, {"componentType", 5126}, {"count", next}, {"type", "VEC3"},
                                      {"min", Json::array({double(lo[0]), double(lo[1]), double(lo[2])})},
                                      {"max", Json::array({double(hi[0]), double(hi[1]), double(hi[2])})}}));
    accessors.push_back(Json::object({{"bufferView", nvw}, {"componentType", 5126}, {"count", next}, {"type", "VEC3"}}));
    accessors.push_back(Json::object({{"bufferView", iv}, {"componentType", 5125}, {"count", g.second.size() * 3}, {"type", "SCALAR"}}));
    const int first = int(accessors.size()) - 3;
    Json attributes = Json::object({{"POSITION", first}, {"NORMAL", first + 1}});
    if (m.sd_mm) {  // per-vertex SD (mm), a custom attribute (glTF: application names start with "_")
      const int sv = add_view(sd, 34962);
      accessors.push_back(Json::object({{"bufferView", sv}, {"componentType", 5126}, {"count", next}, {"type", "SCALAR"}}));
      attributes["_SD_MM"] = first + 3;
    }
    auto col = colours.count(g.first) ? colours.at(g.first) : std::array<double, 3>{0.9, 0.9, 0.9};
    materials.push_back(Json::object({{"name", g.first},
                                      {"pbrMetallicRoughness", Json::object({{"baseColorFactor", Json::array({col[0], col[1], col[2], 1.0})},
                                                                             {"metallicFactor", 0.0}, {"roughnessFactor", 0.8}})}}));
    meshes.push_back(Json::object({{"name", g.first},
                                   {"primitives", Json::array({Json::object({{"attributes", attributes},
                                                                             {"indices", first + 2}, {"mode", 4},
                                                                             {"material", int(materials.size()) - 1}})})}}));
    nodes.push_back(Json::object({{"name", g.first}, {"mesh", int(meshes.size()) - 1}}));
  }
  Json children = Json::array();
  for (std::size_t i = 0; i < nodes.size(); ++i) children.push_back(i);
  nodes.push_back(Json::object({{"name", "skull (mm, head frame)"}, {"scale", Json::array({0.001, 0.001, 0.001})}, {"children", children}}));
  Json gltf = Json::object();
  gltf["asset"] = Json::object({{"version", "2.0"}, {"generator", "cranio"}});
  gltf["scene"] = 0;
  gltf["scenes"] = Json::array({Json::object({{"nodes", Json::array({int(nodes.size()) - 1})}})});
  gltf["nodes"] = nodes;
  gltf["meshes"] = meshes;
  gltf["materials"] = materials;
  gltf["accessors"] = accessors;
  gltf["bufferViews"] = views;
  gltf["buffers"] = Json::array({Json::object({{"byteLength", bin.size()}})});
  // nlohmann's compact text: the same values as Python's json.dumps(separators=(",", ":")), not always the
  // same digits (a float32 min/max at a 17-digit tie may end ...13 here, ...12 there): GLB parity is the
  // BIN chunk byte for byte and the JSON chunk by value (tests/cpp_support.py assert_same_glb).
  std::string js = json_write::Dump(gltf);
  js.resize((js.size() + 3) / 4 * 4, ' ');
  std::string out;
  PutLE(out, uint32_t(0x46546C67));
  PutLE(out, uint32_t(2));
  PutLE(out, uint32_t(12 + 8 + js.size() + 8 + bin.size()));
  PutLE(out, uint32_t(js.size()));
  PutLE(out, uint32_t(0x4E4F534A));
  out += js;
  PutLE(out, uint32_t(bin.size()));
  PutLE(out, uint32_t(0x004E4942));
  out += bin;
  return out;
}
}  // namespace

std::string Mesh::ToBytes(const std::string& format) const {
  if (num_faces() && (faces->size() % 3 || vertices.size() % 3))
    throw Error(ErrorCode::kInvalidArgument, "mesh: vertices/faces are not multiples of 3");
  for (std::size_t i = 0; faces && i < faces->size(); ++i)
    if ((*faces)[i] >= num_vertices()) throw Error(ErrorCode::kInvalidArgument, "mesh: face index out of range");
  if (parts && parts->size() != num_vertices()) throw Error(ErrorCode::kInvalidArgument, "mesh: parts must be [V]");
  if (sd_mm && sd_mm->size() != num_vertices()) throw Error(ErrorCode::kInvalidArgument, "mesh: sd_mm must be [V]");
  if (format == "obj") return ToObj(*this);
  if (format == "ply") return ToPly(*this);
  if (format == "stl") return ToStl(*this);
  if (format == "glb") return ToGlb(*this);
  throw Error(ErrorCode::kInvalidArgument, "unknown mesh format '" + format + "' (use one of obj, ply, stl, glb)");
}

Mesh Mesh::Part(int label) const {
  if (!parts) throw Error(ErrorCode::kInvalidArgument, "mesh has no part labels");
  std::vector<uint8_t> labels = FaceParts(*this);
  std::vector<int64_t> remap(num_vertices(), -1);
  std::vector<std::size_t> sel;
  for (std::size_t f = 0; f < labels.size(); ++f)
    if (labels[f] == label) {
      sel.push_back(f);
      for (int c = 0; c < 3; ++c) remap[(*faces)[3 * f + c]] = 0;
    }
  Mesh out;
  auto new_parts = std::make_shared<std::vector<uint8_t>>();
  auto new_sd = sd_mm ? std::make_shared<std::vector<float>>() : nullptr;
  int64_t next = 0;
  for (std::size_t v = 0; v < remap.size(); ++v)
    if (remap[v] == 0) {
      remap[v] = next++;
      out.vertices.insert(out.vertices.end(), &vertices[3 * v], &vertices[3 * v] + 3);
      new_parts->push_back((*parts)[v]);
      if (new_sd) new_sd->push_back((*sd_mm)[v]);
    }
  out.sd_mm = new_sd;
  auto new_faces = std::make_shared<std::vector<uint32_t>>();
  new_faces->reserve(sel.size() * 3);
  for (std::size_t f : sel)
    for (int c = 0; c < 3; ++c) new_faces->push_back(uint32_t(remap[(*faces)[3 * f + c]]));
  out.faces = new_faces;
  out.parts = new_parts;
  out.part_names = part_names;  // full names, so labels keep their meaning
  return out;
}

std::vector<std::pair<std::string, Mesh>> Mesh::SplitParts() const {
  std::vector<std::pair<std::string, Mesh>> out;
  if (!parts || !part_names) return out;
  std::vector<uint8_t> labels = FaceParts(*this);
  for (std::size_t p = 0; p < part_names->size(); ++p)
    if (std::find(labels.begin(), labels.end(), uint8_t(p)) != labels.end())
      out.emplace_back((*part_names)[p], Part(int(p)));
  return out;
}

void Mesh::Save(const std::string& path) const {
  std::size_t dot = path.find_last_of('.');
  std::size_t slash = path.find_last_of('/');
  std::string ext = (dot == std::string::npos || (slash != std::string::npos && dot < slash)) ? "" : path.substr(dot + 1);
  for (char& c : ext) c = char(std::tolower(static_cast<unsigned char>(c)));
  if (ext != "obj" && ext != "ply" && ext != "stl" && ext != "glb")
    throw Error(ErrorCode::kInvalidArgument, path + ": unknown mesh format '" + ext + "' (use one of obj, ply, stl, glb)");
  std::string data = ToBytes(ext);
  std::string tmp = path + ".partial";
  FILE* f = std::fopen(tmp.c_str(), "wb");
  if (!f) throw Error(ErrorCode::kRuntime, tmp + ": cannot open for writing (" + std::strerror(errno) + ")");
  bool ok = std::fwrite(data.data(), 1, data.size(), f) == data.size();
  ok = (std::fclose(f) == 0) && ok;
  if (!ok || std::rename(tmp.c_str(), path.c_str()) != 0) {
    std::remove(tmp.c_str());
    throw Error(ErrorCode::kRuntime, path + ": write failed (" + std::strerror(errno) + ")");
  }
}

}  // namespace cranio
