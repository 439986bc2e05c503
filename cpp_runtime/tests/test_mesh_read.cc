// cranio-cli's scan reader (tools/mesh_read.cc): OBJ/PLY/STL layouts, STL welding in numpy.unique order,
// malformed files reported with the file's name, and (when tests/test_cpp_runtime.py provides
// CRANIO_MESH_PARITY_DIR) exact equality with the Python runtime's read_mesh on the files it wrote.
#include <gtest/gtest.h>

#include <cmath>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <string>
#include <vector>

#include "mesh_read.h"
#include "test_util.h"

using namespace cranio_test;
using cranio_io::DecodeMesh;
using cranio_io::ScanMesh;
using cranio_io::ScanReadError;

namespace {

ScanMesh Decode(const std::string& data, const std::string& ext) {
  return DecodeMesh(reinterpret_cast<const uint8_t*>(data.data()), data.size(), ext, "scan." + ext);
}

std::string ErrorOf(const std::string& data, const std::string& ext) {
  try {
    Decode(data, ext);
  } catch (const ScanReadError& e) {
    return e.what();
  }
  return "";
}

template <typename T>
void Put(std::string& s, T v, bool big = false) {
  char b[sizeof(T)];
  std::memcpy(b, &v, sizeof(T));
  if (big) std::reverse(b, b + sizeof(T));
  s.append(b, sizeof(T));
}

TEST(MeshRead, ObjPolygonsAndIndexForms) {
  const ScanMesh m = Decode(
      "# comment\nv 0 0 0\nv 1 0 0 1.0\nv 1 1 0\nv 0 1 0\r\nvn 0 0 1\nvt 0 0\n"
      "f 1/1/1 2/2/1 3/3/1 4/4/1\nf -4 -2 -1\n\ng x\nf 1//1 3//1 2//1\n",
      "obj");
  ASSERT_EQ(m.num_vertices(), 4u);
  EXPECT_EQ(m.vertices, (std::vector<double>{0, 0, 0, 1, 0, 0, 1, 1, 0, 0, 1, 0}));
  // the quad is fanned (0,1,2), (0,2,3); relative indices count from the vertices read so far
  EXPECT_EQ(m.faces, (std::vector<uint32_t>{0, 1, 2, 0, 2, 3, 0, 2, 3, 0, 2, 1}));
  const ScanMesh cloud = Decode("v +1e1 2 3\nv 4 5 6\nv 7 8 9e0\nv 0.1 -0 -1e-999\n", "obj");
  EXPECT_EQ(cloud.vertices[0], 10.0);
  EXPECT_EQ(cloud.vertices[9], 0.1);
  EXPECT_TRUE(std::signbit(cloud.vertices[10]));
  EXPECT_EQ(cloud.vertices[11], 0.0);  // as Python's float(): underflow is 0, overflow inf (refused below)
  EXPECT_TRUE(cloud.faces.empty());
}

TEST(MeshRead, PlyAsciiAndBinary) {
  const ScanMesh a = Decode(
      "ply\nformat ascii 1.0\ncomment x\nelement vertex 4\nproperty float x\nproperty float y\nproperty float z\n"
      "property uchar red\nelement face 2\nproperty list uchar int vertex_indices\nend_header\n"
      "0 0 0 255\n1 0 0 0\n1 1 0 0\n0 1 0 9\n3 0 1 2\n4 0 1 2 3\n",
      "ply");
  EXPECT_EQ(a.num_vertices(), 4u);
  EXPECT_EQ(a.faces, (std::vector<uint32_t>{0, 1, 2, 0, 1, 2, 0, 2, 3}));
  for (bool big : {false, true}) {
    std::string s = std::string("ply\nformat ") + (big ? "binary_big_endian" : "binary_little_endian") +
                    " 1.0\nelement vertex 3\nproperty double x\nproperty short nx\nproperty double y\n"
                    "property double z\nelement face 1\nproperty list uchar uint vertex_indices\nend_header\n";
    const double xyz[3][3] = {{1.5, -2, 3}, {4, 5.25, 6}, {7, 8, -9.125}};
    for (const auto& p : xyz) {
      Put(s, p[0], big);
      Put(s, int16_t(-7), big);
      Put(s, p[1], big);
      Put(s, p[2], big);
    }
    Put(s, uint8_t(3));
    for (uint32_t i : {2u, 1u, 0u}) Put(s, i, big);
    const ScanMesh b = Decode(s, "ply");
    EXPECT_EQ(b.vertices, (std::vector<double>{1.5, -2, 3, 4, 5.25, 6, 7, 8, -9.125})) << big;
    EXPECT_EQ(b.faces, (std::vector<uint32_t>{2, 1, 0})) << big;
  }
}

TEST(MeshRead, StlIsWeldedInSortedOrder) {
  std::string bin(80, ' ');
  Put(bin, uint32_t(2));
  const float tris[2][3][3] = {{{1, 0, 0}, {0, 0, 0}, {0, 1, 0}}, {{0, 1, 0}, {0, 0, 0}, {-0.0f, 0, 1}}};
  for (const auto& t : tris) {
    for (int k = 0; k < 3; ++k) Put(bin, 0.0f);
    for (const auto& p : t)
      for (float x : p) Put(bin, x);
    Put(bin, uint16_t(0));
  }
  const ScanMesh m = Decode(bin, "stl");
  // unique rows sorted lexicographically (-0.0 == 0.0): (0,0,0) (0,0,1) (0,1,0) (1,0,0)
  EXPECT_EQ(m.vertices, (std::vector<double>{0, 0, 0, 0, 0, 1, 0, 1, 0, 1, 0, 0}));
  EXPECT_EQ(m.faces, (std::vector<uint32_t>{3, 0, 2, 2, 0, 1}));
  const ScanMesh a = Decode(
      "solid t\n facet normal 0 0 1\n  outer loop\n   vertex 1 0 0\n   vertex 0 0 0\n   vertex 0 1 0\n  endloop\n"
      " endfacet\nendsolid t\n",
      "stl");
  EXPECT_EQ(a.vertices, (std::vector<double>{0, 0, 0, 0, 1, 0, 1, 0, 0}));
  EXPECT_EQ(a.faces, (std::vector<uint32_t>{2, 0, 1}));
}

TEST(MeshRead, MalformedFilesNameTheProblem) {
  auto has = [](const std::string& err, const std::string& what) {
    EXPECT_NE(err.find(what), std::string::npos) << "got: '" << err << "', expected: " << what;
    EXPECT_EQ(err.rfind("scan.", 0), 0u) << err;  // the file's name comes first
  };
  has(ErrorOf("", "obj"), "file is empty (0 bytes)");
  has(ErrorOf("v 0 0 0\n", "obj"), "mesh has only 1 vertices");
  has(ErrorOf("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 7\n", "obj"), "face index out of range for 3 vertices");
  has(ErrorOf("v 0 0 0\nv 1 0 0\nv 0 1 inf\n", "obj"), "vertex coordinates contain NaN or inf");
  has(ErrorOf("v 0 0 0\nv 1 0 0\nv 0 1 1e999\n", "obj"), "vertex coordinates contain NaN or inf");
  has(ErrorOf("v 0 0 0\nv 1 0 0\nv 0 1_0 1\n", "obj"), "malformed OBJ file (could not convert string to float: '1_0')");
  has(ErrorOf("v 0 0 0\nv 1 0 0\nv 0 1 0x1p3\n", "obj"), "could not convert string to float: '0x1p3'");
  has(ErrorOf("v 0 0 zero\n", "obj"), "malformed OBJ file");
  has(ErrorOf("v 0 0\n", "obj"), "malformed OBJ file");
  has(ErrorOf("f a b c\n", "obj"), "malformed OBJ file");
  has(ErrorOf("not a ply", "ply"), "not a PLY file");
  has(ErrorOf("ply\nformat weird 1.0\nend_header\n", "ply"), "unsupported PLY format 'weird'");
  has(ErrorOf("ply\nelement face 0\nend_header\n", "ply"), "unsupported PLY format None");
  has(ErrorOf("ply\nformat ascii 1.0\nelement face 0\nproperty list uchar int vertex_indices\nend_header\n", "ply"),
      "mesh has only 0 vertices");  // as Python: only the binary reader says "no vertex element"
  has(ErrorOf("ply\nformat binary_little_endian 1.0\nelement face 0\nproperty list uchar int vertex_indices\n"
              "end_header\n",
              "ply"),
      "PLY has no vertex element");
  has(ErrorOf("ply\nformat binary_little_endian 1.0\nelement vertex 9\nproperty float x\nproperty float y\n"
              "property float z\nend_header\nabc",
              "ply"),
      "malformed PLY file (buffer is smaller than requested size)");
  has(ErrorOf("ply\nformat binary_little_endian 1.0\nelement vertex 1\nproperty quad x\nend_header\n0000", "ply"),
      "unknown PLY property type 'quad'");
  has(ErrorOf("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nend_header\n1 2\n3 4\n5 6\n",
              "ply"),
      "malformed PLY file ('z' is not in list)");
  has(ErrorOf("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n"
              "end_header\n1 2 3\n4 5\n",
              "ply"),
      "malformed PLY file");
  // a huge element count without properties (found by fuzz_mesh_read: Python would loop over it forever)
  has(ErrorOf("ply\nformat ascii 1.0\nelement vertex 22535752154405492\nend_header\n0 1 2\n", "ply"),
      "element 'vertex' has no properties");
  EXPECT_EQ(Decode("ply\nformat ascii 1.0\nelement junk 22535752154405492\nelement vertex 3\nproperty float x\n"
                   "property float y\nproperty float z\nend_header\n0 0 0\n1 0 0\n0 1 0\n",
                   "ply")
                .num_vertices(),
            3u);
  has(ErrorOf("hello", "stl"), "not an STL file (binary size mismatch and no 'solid' header)");
  has(ErrorOf("solid x\nvertex 0 0 0\nvertex 1 0 0\nendsolid\n", "stl"), "ASCII STL vertex count is not a multiple of 3");
  std::string truncated(80, ' ');
  Put(truncated, uint32_t(1000));  // claims 1000 triangles, has none: not binary, not "solid" either
  has(ErrorOf(truncated, "stl"), "not an STL file");
  has(ErrorOf("v 0 0 0", "off"), "unsupported mesh format 'off'");
  EXPECT_THROW(cranio_io::ReadMeshFile("/nonexistent/scan.ply"), ScanReadError);
  try {
    cranio_io::ReadMeshFile("/tmp");
    ADD_FAILURE();
  } catch (const ScanReadError& e) {
    EXPECT_NE(std::string(e.what()).find("not a regular file"), std::string::npos);
  }
}

// Written by tests/test_cpp_runtime.py: for each scan file NAME, NAME.verts.f32 and NAME.faces.u32 (raw
// little-endian arrays of Python's read_mesh(NAME): float32 vertices, uint32 faces) or NAME.error (its message).
TEST(MeshRead, MatchesPythonReadMesh) {
  const char* dir = std::getenv("CRANIO_MESH_PARITY_DIR");
  if (!dir) GTEST_SKIP() << "CRANIO_MESH_PARITY_DIR not set (tests/test_cpp_runtime.py sets it)";
  int checked = 0;
  for (const auto& entry : fs::directory_iterator(dir)) {
    const fs::path p = entry.path();
    const std::string ext = p.extension().string();
    if (ext != ".obj" && ext != ".ply" && ext != ".stl") continue;
    const fs::path err = p.string() + ".error";
    if (fs::exists(err)) {
      EXPECT_THROW(cranio_io::ReadMeshFile(p.string()), ScanReadError) << p;
      ++checked;
      continue;
    }
    const ScanMesh m = cranio_io::ReadMeshFile(p.string());
    const auto vb = ReadBytes(p.string() + ".verts.f32"), fb = ReadBytes(p.string() + ".faces.u32");
    ASSERT_EQ(vb.size(), m.vertices.size() * 4) << p;
    ASSERT_EQ(fb.size(), m.faces.size() * 4) << p;
    for (std::size_t i = 0; i < m.vertices.size(); ++i) {
      float want;
      std::memcpy(&want, &vb[4 * i], 4);
      const float got = float(m.vertices[i]);
      ASSERT_EQ(std::memcmp(&want, &got, 4), 0) << p << " vertex value " << i << ": " << got << " vs " << want;
    }
    ASSERT_EQ(std::memcmp(fb.data(), m.faces.data(), fb.size()), 0) << p << " faces differ";
    ++checked;
  }
  EXPECT_GT(checked, 0) << "no scan files in " << dir;
  std::printf("MeshRead parity: %d files equal to Python's read_mesh\n", checked);
}

}  // namespace
