// libFuzzer target: cranio-cli's scan reader (OBJ / PLY ascii+binary / STL ascii+binary, welding) on
// arbitrary bytes; the first byte picks the format, the rest is the file.
#include <cstdint>

#include "mesh_read.h"

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  if (size < 1) return 0;
  static const char* kExts[] = {"obj", "ply", "stl"};
  try {
    cranio_io::ScanMesh m = cranio_io::DecodeMesh(data + 1, size - 1, kExts[data[0] % 3], "fuzz");
    for (uint32_t f : m.faces)  // the reader promises in-range indices
      if (f >= m.num_vertices()) __builtin_trap();
  } catch (const cranio_io::ScanReadError&) {
  }
  return 0;
}
