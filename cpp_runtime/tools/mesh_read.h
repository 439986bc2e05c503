// Face-scan file reading for cranio-cli (the library takes decoded buffers): a port of sdk/cranio/mesh.py
// read_mesh. .obj (v / f lines, polygons fan-triangulated, negative = relative indices), .ply (ascii,
// binary little/big endian; vertex x/y/z of any numeric type, face lists of any index type) and .stl
// (binary, or ascii "solid"; triangle soup welded by exact corner equality, vertices in sorted order as
// numpy.unique(axis=0)), so the vertex and face arrays equal the Python runtime's exactly. Numbers are
// read with std::from_chars (correctly rounded, as Python's float()); underscores are refused by both.
#pragma once

#include <cstdint>
#include <stdexcept>
#include <string>
#include <vector>

namespace cranio_io {

struct ScanMesh {
  std::vector<double> vertices;  // [V*3], as parsed (float64); the predictor rounds them to float32 as Python's Mesh
  std::vector<uint32_t> faces;   // [F*3]; empty = a point cloud
  std::size_t num_vertices() const { return vertices.size() / 3; }
  std::size_t num_faces() const { return faces.size() / 3; }
};

class ScanReadError : public std::runtime_error {
 public:
  using std::runtime_error::runtime_error;
};

// `name` prefixes error messages ("scan.ply: malformed PLY file (...)"); ext: "obj", "ply" or "stl".
ScanMesh DecodeMesh(const uint8_t* data, std::size_t size, const std::string& ext, const std::string& name);
// Reads by the path's extension (case-insensitive). Throws ScanReadError naming the file and the problem.
ScanMesh ReadMeshFile(const std::string& path);

}  // namespace cranio_io
