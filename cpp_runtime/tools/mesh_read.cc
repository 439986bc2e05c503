// The rules of sdk/cranio/mesh.py read_mesh (_read_obj, _read_ply, _read_stl, _weld), on the same values. Malformed files (an
// unknown PLY type, a face element without a list, a negative list length) are reported as malformed,
// as the Python reader does. Line and token splitting follow Python's
// str.splitlines()/str.split() for ASCII text (non-ASCII whitespace is not treated as a separator).
#include "mesh_read.h"
#include "input_file.h"


#include <algorithm>
#include <charconv>
#include <cstdlib>
#include <cerrno>
#include <cmath>
#include <cstdio>
#include <cstring>
#include <numeric>


namespace cranio_io {
namespace {


// What Python reports as "malformed ... (reason)" (ValueError, IndexError, struct.error in the readers).
struct Malformed : std::runtime_error {
  using std::runtime_error::runtime_error;
};
// What Python raises as ScanError inside the readers (reported as "<file>: <message>").
struct Problem : std::runtime_error {
  using std::runtime_error::runtime_error;
};

bool IsSpace(unsigned char c) { return c == ' ' || (c >= '\t' && c <= '\r') || (c >= 0x1c && c <= 0x1f); }
bool IsLineBreak(unsigned char c) { return c == '\n' || c == '\r' || c == '\v' || c == '\f' || (c >= 0x1c && c <= 0x1e); }
bool IsByteSpace(unsigned char c) { return c == ' ' || (c >= '\t' && c <= '\r'); }  // bytes.split()

// str.splitlines() over ASCII text ("\r\n" is one break).
std::vector<std::string> SplitLines(const std::string& s) {
  std::vector<std::string> out;
  std::size_t start = 0;
  for (std::size_t i = 0; i < s.size(); ++i) {
    if (!IsLineBreak(static_cast<unsigned char>(s[i]))) continue;
    out.push_back(s.substr(start, i - start));
    if (s[i] == '\r' && i + 1 < s.size() && s[i + 1] == '\n') ++i;
    start = i + 1;
  }
  if (start < s.size()) out.push_back(s.substr(start));
  return out;
}

std::vector<std::string> Split(const std::string& s, bool (*space)(unsigned char)) {
  std::vector<std::string> out;
  std::size_t i = 0;
  while (i < s.size()) {
    while (i < s.size() && space(static_cast<unsigned char>(s[i]))) ++i;
    std::size_t j = i;
    while (j < s.size() && !space(static_cast<unsigned char>(s[j]))) ++j;
    if (j > i) out.push_back(s.substr(i, j - i));
    i = j;
  }
  return out;
}

// Numbers are read by the standard library (std::from_chars: correctly rounded, so every decimal token
// gives the double Python's float() gives). The rule both readers share: decimal or exponent form, an
// optional sign, inf/infinity/nan; no underscores (Python's float("1_0") is 10.0, its reader refuses it).
double Float(const std::string& tok) {
  const char* b = tok.data();
  const char* e = b + tok.size();
  if (e - b > 1 && *b == '+' && b[1] != '-' && b[1] != '+') ++b;
  double v = 0;
  const auto r = std::from_chars(b, e, v);
  if (r.ptr != e || (r.ec != std::errc() && r.ec != std::errc::result_out_of_range) || tok.find('(') != std::string::npos)
    throw Malformed("could not convert string to float: '" + tok + "'");
  if (r.ec == std::errc::result_out_of_range) v = std::strtod(tok.c_str(), nullptr);  // +-inf or 0, as float()
  return v;
}

int64_t Int(const std::string& tok) {
  const char* b = tok.data();
  const char* e = b + tok.size();
  if (e - b > 1 && *b == '+' && b[1] != '-') ++b;
  int64_t v = 0;
  const auto r = std::from_chars(b, e, v);
  if (r.ec != std::errc() || r.ptr != e) throw Malformed("invalid literal for int() with base 10: '" + tok + "'");
  return v;
}

// Polygons fan-triangulated: (p0, p[i], p[i+1]).
void Fan(const std::vector<std::vector<int64_t>>& polys, std::vector<int64_t>* tris) {
  for (const auto& poly : polys)
    for (std::size_t i = 1; i + 1 < poly.size(); ++i) {
      tris->push_back(poly[0]);
      tris->push_back(poly[i]);
      tris->push_back(poly[i + 1]);
    }
}

struct Raw {
  std::vector<double> v;
  std::vector<int64_t> f;
  bool has_vertices = true;
};

Raw ReadObj(const std::string& text) {
  Raw r;
  std::vector<std::vector<int64_t>> polys;
  for (const std::string& line : SplitLines(text)) {
    const std::vector<std::string> t = Split(line, IsSpace);
    if (t.empty()) continue;
    if (t[0] == "v") {
      if (t.size() < 4) throw Malformed("vertex line with fewer than 3 coordinates: '" + line + "'");
      for (int k = 1; k <= 3; ++k) r.v.push_back(Float(t[std::size_t(k)]));
    } else if (t[0] == "f") {
      const int64_t n = int64_t(r.v.size() / 3);
      std::vector<int64_t> poly;
      for (std::size_t k = 1; k < t.size(); ++k) {
        const int64_t i = Int(t[k].substr(0, t[k].find('/')));
        poly.push_back(i > 0 ? i - 1 : n + i);
      }
      polys.push_back(poly);
    }
  }
  Fan(polys, &r.f);
  return r;
}

struct PlyType {
  char kind;  // 'i' signed, 'u' unsigned, 'f' float
  int size;
};

bool PlyTypeOf(const std::string& name, PlyType* t) {
  static const struct { const char* n; PlyType t; } kTypes[] = {
      {"char", {'i', 1}},   {"int8", {'i', 1}},    {"uchar", {'u', 1}},  {"uint8", {'u', 1}},  {"short", {'i', 2}},
      {"int16", {'i', 2}},  {"ushort", {'u', 2}},  {"uint16", {'u', 2}}, {"int", {'i', 4}},    {"int32", {'i', 4}},
      {"uint", {'u', 4}},   {"uint32", {'u', 4}},  {"float", {'f', 4}},  {"float32", {'f', 4}}, {"double", {'f', 8}},
      {"float64", {'f', 8}}};
  for (const auto& x : kTypes)
    if (name == x.n) {
      *t = x.t;
      return true;
    }
  return false;
}

PlyType NeedType(const std::string& name) {
  PlyType t;
  if (!PlyTypeOf(name, &t)) throw Malformed("unknown PLY property type '" + name + "'");
  return t;
}

// One binary value widened to double (integers exactly, as numpy's astype(float64)).
double ReadValue(const uint8_t* p, PlyType t, bool big) {
  uint8_t b[8];
  for (int i = 0; i < t.size; ++i) b[i] = big ? p[t.size - 1 - i] : p[i];
  if (t.kind == 'f') {
    if (t.size == 4) {
      float f;
      std::memcpy(&f, b, 4);
      return double(f);
    }
    double d;
    std::memcpy(&d, b, 8);
    return d;
  }
  uint64_t u = 0;
  for (int i = t.size - 1; i >= 0; --i) u = u << 8 | b[i];
  if (t.kind == 'u') return double(u);
  const int shift = 64 - 8 * t.size;
  return double(int64_t(u << shift) >> shift);
}

// numpy's astype(int64) of one value: floats truncate toward zero; NaN/out of range become INT64_MIN (x86).
int64_t ToIndex(double v, PlyType t) {
  if (t.kind != 'f') return int64_t(v);
  if (!(v >= -9223372036854775808.0 && v < 9223372036854775808.0)) return INT64_MIN;
  return int64_t(v);
}

struct PlyElement {
  std::string name;
  int64_t count;
  std::vector<std::vector<std::string>> props;
};

Raw ReadPly(const std::string& data) {
  const std::size_t end = data.find("end_header");
  if (data.compare(0, 3, "ply") != 0 || end == std::string::npos)
    throw Problem("not a PLY file (no 'ply' magic or 'end_header')");
  const std::size_t nl = data.find('\n', end);
  const std::string body = nl == std::string::npos ? data : data.substr(nl + 1);
  std::string fmt;
  bool have_fmt = false;
  std::vector<PlyElement> elements;
  for (const std::string& line : SplitLines(data.substr(0, end))) {
    const std::vector<std::string> t = Split(line, IsSpace);
    if (t.empty()) continue;
    if (t[0] == "format") {
      if (t.size() < 2) throw Malformed("list index out of range");
      fmt = t[1];
      have_fmt = true;
    } else if (t[0] == "element") {
      if (t.size() < 3) throw Malformed("list index out of range");
      const int64_t count = Int(t[2]);
      if (count < 0) throw Malformed("negative element count " + t[2]);
      elements.push_back({t[1], count, {}});
    } else if (t[0] == "property" && !elements.empty()) {
      elements.back().props.emplace_back(t.begin() + 1, t.end());
    }
  }
  for (const PlyElement& el : elements)
    for (const auto& pr : el.props)
      if (pr.empty()) throw Malformed("list index out of range (a 'property' line without type and name)");
  if (!have_fmt || (fmt != "ascii" && fmt != "binary_little_endian" && fmt != "binary_big_endian"))
    throw Problem("unsupported PLY format " + (have_fmt ? "'" + fmt + "'" : std::string("None")));
  Raw r;
  r.has_vertices = false;
  std::vector<std::vector<int64_t>> polys;
  if (fmt == "ascii") {
    const std::vector<std::string> tokens = Split(body, IsByteSpace);
    std::size_t pos = 0;
    auto next = [&]() -> const std::string& {
      if (pos >= tokens.size()) throw Malformed("list index out of range");
      return tokens[pos++];
    };
    for (const PlyElement& el : elements) {
      if (el.props.empty()) {  // rows consume no tokens: Python loops over `count` empty rows (forever, for a
        // huge count) and then fails on the first vertex/face row; report that without the loop
        if (el.count > 0 && (el.name == "vertex" || el.name == "face"))
          throw Malformed("element '" + el.name + "' has no properties");
        continue;
      }
      std::vector<std::string> names;
      for (const auto& pr : el.props) names.push_back(pr.empty() ? "" : pr.back());
      // every row takes at least one token: a count beyond what is left fails now, not after a long loop
      if (uint64_t(el.count) > tokens.size() - pos) throw Malformed("list index out of range");
      for (int64_t row_i = 0; row_i < el.count; ++row_i) {
        std::vector<double> scalars;
        std::vector<bool> is_list;
        std::vector<std::vector<int64_t>> lists;
        for (const auto& pr : el.props) {
          if (!pr.empty() && pr[0] == "list") {
            const int64_t n = Int(next());
            if (n < 0) throw Malformed("negative list length");
            std::vector<int64_t> l;
            for (int64_t k = 0; k < n && pos < tokens.size(); ++k) l.push_back(Int(tokens[pos++]));
            if (pos > tokens.size()) pos = tokens.size();
            lists.push_back(l);
            scalars.push_back(0);
            is_list.push_back(true);
          } else {
            scalars.push_back(Float(next()));
            lists.emplace_back();
            is_list.push_back(false);
          }
        }
        if (el.name == "vertex") {
          r.has_vertices = true;
          for (const char* c : {"x", "y", "z"}) {
            const auto it = std::find(names.begin(), names.end(), c);
            if (it == names.end()) throw Malformed(std::string("'") + c + "' is not in list");
            const std::size_t k = std::size_t(it - names.begin());
            if (is_list[k]) throw Malformed("vertex coordinate is a list");
            r.v.push_back(scalars[k]);
          }
        } else if (el.name == "face") {
          if (is_list.empty() || !is_list[0]) throw Malformed("face element's first property is not a list");
          if (lists[0].size() < 3) throw Malformed("face " + std::to_string(row_i) + " has fewer than 3 vertices");
          polys.push_back(lists[0]);
        }
      }
    }
    Fan(polys, &r.f);
    return r;
  }
  const bool big = fmt == "binary_big_endian";
  std::size_t pos = 0;
  const uint8_t* b = reinterpret_cast<const uint8_t*>(body.data());
  const std::size_t nb = body.size();
  auto need = [&](std::size_t at, std::size_t bytes) {
    if (at > nb || bytes > nb - at) throw Malformed("buffer is smaller than requested size");
  };
  for (const PlyElement& el : elements) {
    bool any_list = false;
    for (const auto& pr : el.props) any_list = any_list || (!pr.empty() && pr[0] == "list");
    if (!any_list) {
      std::vector<PlyType> types;
      std::vector<std::string> names;
      std::size_t item = 0;
      for (const auto& pr : el.props) {
        if (pr.size() < 2) throw Malformed("list index out of range");
        types.push_back(NeedType(pr[0]));
        if (std::find(names.begin(), names.end(), pr[1]) != names.end())
          throw Malformed("field '" + pr[1] + "' occurs more than once");
        names.push_back(pr[1]);
        item += std::size_t(types.back().size);
      }
      if (item == 0) throw Malformed("itemsize cannot be zero in type");
      if (uint64_t(el.count) > (nb + 1) / item + 1) throw Malformed("buffer is smaller than requested size");
      need(pos, item * std::size_t(el.count));
      if (el.name == "vertex") {
        std::size_t off[3], field[3];
        for (int c = 0; c < 3; ++c) {
          const char* cn = c == 0 ? "x" : c == 1 ? "y" : "z";
          const auto it = std::find(names.begin(), names.end(), cn);
          if (it == names.end()) throw Malformed(std::string("no field of name ") + cn);
          field[c] = std::size_t(it - names.begin());
          off[c] = 0;
          for (std::size_t j = 0; j < field[c]; ++j) off[c] += std::size_t(types[j].size);
        }
        r.v.assign(std::size_t(el.count) * 3, 0.0);  // a later vertex element replaces an earlier one
        for (int64_t i = 0; i < el.count; ++i)
          for (int c = 0; c < 3; ++c)
            r.v[std::size_t(i) * 3 + std::size_t(c)] = ReadValue(b + pos + std::size_t(i) * item + off[c], types[field[c]], big);
        r.has_vertices = true;
      }
      pos += item * std::size_t(el.count);
      continue;
    }
    // list properties (faces): read row by row (Python's all-triangle fast path gives the same arrays)
    std::vector<std::vector<int64_t>> rows_first_list;
    for (int64_t i = 0; i < el.count; ++i) {
      bool have_first = false;
      std::vector<int64_t> first;
      for (const auto& pr : el.props) {
        if (pr[0] == "list") {
          if (pr.size() < 3) throw Malformed("list index out of range");
          const PlyType ct = NeedType(pr[1]), it = NeedType(pr[2]);
          need(pos, std::size_t(ct.size));
          const double nd = ReadValue(b + pos, ct, big);
          pos += std::size_t(ct.size);
          if (nd < 0) throw Malformed("negative list length");
          if (!(nd >= 0) || nd > 1e9) throw Malformed("bad list length");
          const std::size_t n = std::size_t(int64_t(nd));
          need(pos, n * std::size_t(it.size));
          std::vector<int64_t> l(n);
          for (std::size_t k = 0; k < n; ++k) l[k] = ToIndex(ReadValue(b + pos + k * std::size_t(it.size), it, big), it);
          pos += n * std::size_t(it.size);
          if (!have_first) {
            first = std::move(l);
            have_first = true;
          }
        } else {
          pos += std::size_t(NeedType(pr[0]).size);
        }
      }
      if (el.name == "face") {
        // the Python reader's fast path returns right after an all-triangle face element
        if (first.size() < 3) throw Malformed("face " + std::to_string(i) + " has fewer than 3 vertices");
        polys.push_back(first);
      }
    }
    if (el.name == "face" && el.props.size() == 1) {
      bool all3 = el.count > 0;
      for (std::size_t k = polys.size() - std::size_t(el.count); all3 && k < polys.size(); ++k) all3 = polys[k].size() == 3;
      if (all3) {
        if (!r.has_vertices) throw Problem("PLY has no vertex element");
        Fan(polys, &r.f);
        return r;
      }
    }
  }
  if (!r.has_vertices) throw Problem("PLY has no vertex element");
  Fan(polys, &r.f);
  return r;
}

// STL stores triangle soup; identical corners are merged so the fit sees a connected surface. Vertices come
// out sorted lexicographically (numpy.unique(axis=0): NaN last, -0.0 == 0.0).
void Weld(const std::vector<double>& corners, Raw* r) {
  const std::size_t n = corners.size() / 3;
  auto less = [&](std::size_t a, std::size_t b) {
    for (int c = 0; c < 3; ++c) {
      const double x = corners[3 * a + std::size_t(c)], y = corners[3 * b + std::size_t(c)];
      if (x < y || (std::isnan(y) && !std::isnan(x))) return true;
      if (y < x || (std::isnan(x) && !std::isnan(y))) return false;
    }
    return false;
  };
  auto same = [&](std::size_t a, std::size_t b) {
    for (int c = 0; c < 3; ++c)
      if (!(corners[3 * a + std::size_t(c)] == corners[3 * b + std::size_t(c)])) return false;
    return true;
  };
  std::vector<std::size_t> order(n);
  std::iota(order.begin(), order.end(), 0);
  std::stable_sort(order.begin(), order.end(), less);
  r->v.clear();
  r->f.assign(n, 0);
  int64_t u = -1;
  for (std::size_t i = 0; i < n; ++i) {
    if (i == 0 || !same(order[i], order[i - 1])) {
      ++u;
      for (int c = 0; c < 3; ++c) r->v.push_back(corners[3 * order[i] + std::size_t(c)]);
    }
    r->f[order[i]] = u;
  }
}

Raw ReadStl(const std::string& data) {
  Raw r;
  if (data.size() >= 84) {
    const uint8_t* p = reinterpret_cast<const uint8_t*>(data.data());
    const uint64_t n = uint64_t(p[80]) | uint64_t(p[81]) << 8 | uint64_t(p[82]) << 16 | uint64_t(p[83]) << 24;
    if (84 + 50 * n == data.size()) {
      std::vector<double> corners(std::size_t(n) * 9);
      for (uint64_t t = 0; t < n; ++t)
        for (int k = 0; k < 9; ++k) corners[std::size_t(t) * 9 + std::size_t(k)] = ReadValue(p + 84 + 50 * t + 12 + 4 * k, {'f', 4}, false);
      Weld(corners, &r);
      return r;
    }
  }
  std::size_t b = 0;
  while (b < data.size() && IsSpace(static_cast<unsigned char>(data[b]))) ++b;
  if (data.compare(b, 5, "solid") != 0) throw Problem("not an STL file (binary size mismatch and no 'solid' header)");
  std::vector<double> pts;
  for (const std::string& line : SplitLines(data)) {
    const std::vector<std::string> t = Split(line, IsSpace);
    if (t.empty() || t[0].compare(0, 6, "vertex") != 0) continue;
    if (t.size() < 4) throw Malformed("vertex line with fewer than 3 coordinates: '" + line + "'");
    for (int k = 1; k <= 3; ++k) pts.push_back(Float(t[std::size_t(k)]));
  }
  if ((pts.size() / 3) % 3) throw Problem("ASCII STL vertex count is not a multiple of 3");
  Weld(pts, &r);
  return r;
}

std::string Upper(std::string s) {
  for (char& c : s) c = char(std::toupper(static_cast<unsigned char>(c)));
  return s;
}

}  // namespace

ScanMesh DecodeMesh(const uint8_t* data, std::size_t size, const std::string& ext, const std::string& p) {
  if (size == 0) throw ScanReadError(p + ": file is empty (0 bytes)");
  const std::string text(reinterpret_cast<const char*>(data), size);
  Raw r;
  try {
    if (ext == "obj") r = ReadObj(text);
    else if (ext == "ply") r = ReadPly(text);
    else if (ext == "stl") r = ReadStl(text);
    else throw ScanReadError(p + ": unsupported mesh format '" + ext + "' (use .obj, .ply or .stl)");
  } catch (const Problem& e) {
    throw ScanReadError(p + ": " + e.what());
  } catch (const Malformed& e) {
    throw ScanReadError(p + ": malformed " + Upper(ext) + " file (" + e.what() + ")");
  }
  const std::size_t nv = r.v.size() / 3;
  if (nv < 3) throw ScanReadError(p + ": mesh has only " + std::to_string(nv) + " vertices");
  for (double x : r.v)
    if (!std::isfinite(x)) throw ScanReadError(p + ": vertex coordinates contain NaN or inf");
  for (int64_t i : r.f)
    if (i < 0 || uint64_t(i) >= nv) throw ScanReadError(p + ": face index out of range for " + std::to_string(nv) + " vertices");
  ScanMesh m;
  m.vertices = std::move(r.v);
  m.faces.assign(r.f.begin(), r.f.end());
  return m;
}

ScanMesh ReadMeshFile(const std::string& path) {
  std::vector<uint8_t> data;
  try {
    data = ReadInputFile(path);
  } catch (const InputFileError& e) {
    throw ScanReadError(e.what());
  }
  std::string name = path.substr(path.find_last_of('/') == std::string::npos ? 0 : path.find_last_of('/') + 1);
  std::size_t dot = name.rfind('.');
  std::string ext = (dot != std::string::npos && dot > 0 && dot < name.size() - 1) ? name.substr(dot + 1) : "";
  for (char& c : ext) c = char(std::tolower(static_cast<unsigned char>(c)));
  return DecodeMesh(data.data(), data.size(), ext, path);
}

}  // namespace cranio_io
