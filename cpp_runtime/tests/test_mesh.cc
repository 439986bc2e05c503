// Mesh writers produce the Python runtime's exact bytes (expected strings written from sdk/cranio/mesh.py).
#include <gtest/gtest.h>

#include <cmath>
#include <cstdio>
#include <cstring>
#include <filesystem>
#include <random>
#include <vector>

#include "cranio/cranio.h"
#include "json_write.h"
#include "sha256.h"

namespace {

cranio::Mesh Tetra() {
  cranio::Mesh m;
  m.vertices = {0.f, 0.f, 0.f, 1.5f, 0.f, 0.f, 0.f, 2.25f, 0.f, 0.1f, 0.2f, 3.f};
  m.faces = std::make_shared<std::vector<uint32_t>>(std::vector<uint32_t>{0, 2, 1, 0, 1, 3, 2, 3, 1});
  m.parts = std::make_shared<std::vector<uint8_t>>(std::vector<uint8_t>{0, 0, 1, 1});
  m.part_names = std::make_shared<std::vector<std::string>>(std::vector<std::string>{"cranium", "mandible"});
  return m;
}

}  // namespace

TEST(Mesh, ObjMatchesPythonWriter) {
  std::string obj = Tetra().ToBytes("obj");
  EXPECT_EQ(obj,
            "# cranio skull mesh, millimetres, head frame (+x subject's left, +y up, +z anterior)\n"
            "v 0 0 0\nv 1.5 0 0\nv 0 2.25 0\nv 0.100000001 0.200000003 3\n"
            "vn 0 -0.825644612 -0.564190507\nvn 0.999444902 0 -0.0333148316\nvn 0.830313444 0.553542256 -0.0645799339\n"
            "vn 0.906183124 0 0.422885478\n"
            "o cranium\nf 1//1 3//3 2//2\nf 1//1 2//2 4//4\no mandible\nf 3//3 4//4 2//2\n");
}

// The OBJ writer formats with std::to_chars(general, 9); it must give printf("%.9g")'s bytes (what Python's
// writer emits) on every kind of float32: random bit patterns over the whole exponent range, subnormals,
// signed zeros, powers of ten and values at the fixed/exponent switch.
TEST(Mesh, ObjNumbersMatchPrintf) {
  std::vector<float> vals = {0.f, -0.f, 1e-5f, 9.99999975e-5f, 1e-4f, 123456789.f, 999999999.f, 1e9f, 1e16f, 3.4028235e38f,
                             -3.4028235e38f, 1.17549435e-38f, 1.4e-45f, 5e-40f, 0.5f, -2.5f, 100000000.f, 1e-45f};
  uint32_t state = 12345u;
  for (int i = 0; i < 30000; ++i) {  // xorshift32 bit patterns, NaN/inf skipped (meshes are finite)
    state ^= state << 13; state ^= state >> 17; state ^= state << 5;
    float f;
    std::memcpy(&f, &state, sizeof f);
    if (std::isfinite(f)) vals.push_back(f);
  }
  while (vals.size() % 3) vals.push_back(1.f);
  cranio::Mesh m;
  m.vertices = vals;
  const std::string obj = m.ToBytes("obj");
  std::string want = "# cranio skull mesh, millimetres, head frame (+x subject's left, +y up, +z anterior)\n";
  char buf[128];
  for (std::size_t i = 0; i < vals.size(); i += 3) {
    std::snprintf(buf, sizeof buf, "v %.9g %.9g %.9g\n", double(vals[i]), double(vals[i + 1]), double(vals[i + 2]));
    want += buf;
  }
  ASSERT_GE(obj.size(), want.size());
  EXPECT_EQ(obj.substr(0, want.size()), want);
}

TEST(Mesh, PlyAndStlLayout) {
  cranio::Mesh m = Tetra();
  std::string ply = m.ToBytes("ply");
  const std::string head =
      "ply\nformat binary_little_endian 1.0\ncomment cranio skull mesh, millimetres, head frame\n"
      "comment part labels: 0=cranium 1=mandible\nelement vertex 4\nproperty float x\nproperty float y\n"
      "property float z\nproperty float nx\nproperty float ny\nproperty float nz\nproperty uchar part\n"
      "element face 3\nproperty list uchar uint vertex_indices\nend_header\n";
  ASSERT_EQ(ply.substr(0, head.size()), head);
  EXPECT_EQ(ply.size(), head.size() + 4 * 25 + 3 * 13);  // x y z nx ny nz part; n i0 i1 i2
  float y2;
  std::memcpy(&y2, ply.data() + head.size() + 2 * 25 + 4, 4);
  EXPECT_EQ(y2, 2.25f);
  EXPECT_EQ(uint8_t(ply[head.size() + 3 * 25 + 24]), 1);  // part of vertex 3
  // Whole files: SHA-256 of sdk/cranio/mesh.py's output for the same mesh.
  EXPECT_EQ(cranio::Sha256Hex(ply.data(), ply.size()), "eb4b93c9184c4396047084ec3080ba2e5b54bca47da5b67c7c14db2d8cdc1624");
  std::string stl = m.ToBytes("stl");
  ASSERT_EQ(stl.size(), 84u + 3 * 50);
  EXPECT_EQ(stl.substr(0, 42), "cranio skull mesh, millimetres, head frame");
  uint32_t n;
  std::memcpy(&n, stl.data() + 80, 4);
  EXPECT_EQ(n, 3u);
  float normal[3];
  std::memcpy(normal, stl.data() + 84, 12);  // face (0, 2, 1) lies in z = 0, wound clockwise from +z
  EXPECT_EQ(normal[0], 0.f);
  EXPECT_EQ(normal[1], 0.f);
  EXPECT_EQ(normal[2], -1.f);
  EXPECT_EQ(cranio::Sha256Hex(stl.data(), stl.size()), "d0ee07300d69b2e8865d8c5dc2b5b42d646c86dde4afd1cf50b5daf2c328b967");
}

TEST(Mesh, GlbMatchesPythonWriter) {
  std::string glb = Tetra().ToBytes("glb");
  EXPECT_EQ(glb.substr(0, 4), "glTF");
  // SHA-256 of sdk/cranio/mesh.py's to_glb for the same mesh.
  EXPECT_EQ(cranio::Sha256Hex(glb.data(), glb.size()), "1e5189676ce45b4b993a8ae90b7e59adb49bdbec11259ec389cf1f80e2a1a021");
}

TEST(Mesh, PartsAreReindexedLikePython) {
  cranio::Mesh m = Tetra();
  auto parts = m.SplitParts();
  ASSERT_EQ(parts.size(), 2u);
  EXPECT_EQ(parts[0].first, "cranium");
  EXPECT_EQ(parts[0].second.num_vertices(), 4u);  // triangles 0 and 1 (first vertex 0) use all 4 vertices
  EXPECT_EQ(*parts[0].second.faces, (std::vector<uint32_t>{0, 2, 1, 0, 1, 3}));
  EXPECT_EQ(parts[1].first, "mandible");
  const cranio::Mesh& md = parts[1].second;  // triangle (2, 3, 1) -> (1, 2, 0)
  EXPECT_EQ(*md.faces, (std::vector<uint32_t>{1, 2, 0}));
  EXPECT_EQ(*md.parts, (std::vector<uint8_t>{0, 1, 1}));
  EXPECT_EQ(md.vertices[0], 1.5f);
}

TEST(Mesh, SaveIsAtomicAndChecksFormat) {
  auto dir = std::filesystem::temp_directory_path() / "cranio_mesh_test";
  std::filesystem::create_directories(dir);
  cranio::Mesh m = Tetra();
  m.Save((dir / "t.obj").string());
  EXPECT_TRUE(std::filesystem::exists(dir / "t.obj"));
  EXPECT_FALSE(std::filesystem::exists(dir / "t.obj.partial"));
  EXPECT_THROW(m.Save((dir / "t.xyz").string()), cranio::Error);
  EXPECT_THROW(m.Save((dir / "missing_dir" / "t.obj").string()), cranio::Error);
  std::filesystem::remove_all(dir);
  cranio::Mesh bad = Tetra();
  (*std::const_pointer_cast<std::vector<uint32_t>>(bad.faces))[0] = 99;
  EXPECT_THROW(bad.ToBytes("obj"), cranio::Error);
}

TEST(JsonWrite, Float32ValuesRoundTripExactly) {
  // The parity contract for JSON is the values: every float32, widened to double and printed by nlohmann,
  // parses back to the same float32 bits (shortest round-trip digits; not always Python repr's digits).
  using cranio::json_write::Json;
  std::mt19937 g(7);
  std::vector<float> v = {0.0f, -0.0f, 1.0f, 0.1f, 1e-5f, 3.4028234663852886e38f, 1.17549435e-38f, 1.4e-45f, -916.99151611328125f};
  for (int i = 0; i < 200000; ++i) {
    uint32_t u = g();
    float f;
    std::memcpy(&f, &u, 4);
    if (std::isfinite(f)) v.push_back(f);
  }
  const std::string text = cranio::json_write::Dump(cranio::json_write::Floats(v.data(), v.size(), "v"));
  const Json back = Json::parse(text);
  ASSERT_EQ(back.size(), v.size());
  for (std::size_t i = 0; i < v.size(); ++i) {
    const float f = float(back[i].get<double>());
    ASSERT_EQ(std::memcmp(&f, &v[i], 4), 0) << i << " " << v[i] << " " << back[i].dump();
  }
  const float bad[] = {1.0f, NAN};
  EXPECT_THROW(cranio::json_write::Floats(bad, 2, "v"), cranio::json_write::NonFinite);
  EXPECT_THROW(cranio::json_write::Finite(INFINITY, "x"), cranio::json_write::NonFinite);
  // a file name that is not UTF-8: U+FFFD, as the Python CLI's fsio.display (valid UTF-8, no exception)
  EXPECT_EQ(cranio::json_write::Dump(Json("caf\xe9.png")), "\"caf\xef\xbf\xbd.png\"");
  EXPECT_EQ(cranio::json_write::Dump(Json::object({{"b", 1}, {"a", 2.5}}), 1), "{\n \"b\": 1,\n \"a\": 2.5\n}");
}
