// Times cranio::scan_fit::FitFaceToScan alone (no bundle load, no ONNX): built and run by
// benchmarks/scan_fit_eval.py. Args: model.bin scan.bin runs. model.bin: int32 V K E F, then float32 mean
// [V,3], shape basis [K,V,3], expression basis [E,V,3], jaw weights [V], jaw hinge [2,3], uint32 faces [F,3].
// scan.bin: int32 M F, float64 vertices [M,3], int64 faces [F,3]. Prints the best CPU time (s, this process: a loaded
// shared machine inflates wall time, not CPU time) and the result.
#include <ctime>
#include <cstdio>
#include <fstream>
#include <iterator>
#include <string>
#include <vector>

#include "scan_fit.h"

namespace sf = cranio::scan_fit;

int main(int argc, char** argv) {
  if (argc != 4) return 2;
  std::ifstream fm(argv[1], std::ios::binary), fs(argv[2], std::ios::binary);
  std::vector<char> bm((std::istreambuf_iterator<char>(fm)), {}), bs((std::istreambuf_iterator<char>(fs)), {});
  const int32_t* hm = reinterpret_cast<const int32_t*>(bm.data());
  const int v = hm[0], k = hm[1], e = hm[2], f = hm[3];
  const float* x = reinterpret_cast<const float*>(hm + 4);
  const float *mean = x, *sb = mean + 3 * v, *eb = sb + 3 * v * k, *jw = eb + 3 * v * e, *jh = jw + v;
  const uint32_t* faces = reinterpret_cast<const uint32_t*>(jh + 6);
  const sf::FaceModel model = sf::MakeFaceModel(mean, v, sb, k, eb, e, jw, jh, faces, f);
  const int32_t* hs = reinterpret_cast<const int32_t*>(bs.data());
  const int m = hs[0], nf = hs[1];
  const double* sv = reinterpret_cast<const double*>(hs + 2);
  const int64_t* st = reinterpret_cast<const int64_t*>(sv + 3 * m);
  sf::Points pts = Eigen::Map<const sf::Points>(sv, m, 3);
  sf::Triangles tris = Eigen::Map<const sf::Triangles>(st, nf, 3);
  sf::Units u;
  double best = 1e30;
  sf::FitResult r;
  for (int i = 0; i < std::stoi(argv[3]); ++i) {
    timespec a{}, b{};
    clock_gettime(CLOCK_PROCESS_CPUTIME_ID, &a);
    r = sf::FitFaceToScan(pts, nf ? &tris : nullptr, model, u);
    clock_gettime(CLOCK_PROCESS_CPUTIME_ID, &b);
    best = std::min(best, double(b.tv_sec - a.tv_sec) + 1e-9 * double(b.tv_nsec - a.tv_nsec));
  }
  std::printf("%.4f %.4f %.4f\n", best, r.residual_mm, r.mahalanobis);
  return 0;
}
