// Port of sdk/cranio/scan_fit.py. Function names and comments follow the Python file so the two can be read
// side by side; numbers computed outside BLAS-sized products (sums of a few terms, medians, quantiles,
// means of 1-D arrays) use numpy's order (sequential for short rows, numpy's pairwise summation for 1-D
// reductions) so the discrete decisions (inlier thresholds, trimmed sets, candidate ranking) agree.
#include "scan_fit.h"

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <limits>
#include <numeric>

#define NANOFLANN_FIRST_MATCH  // equal distances: the lower index first (deterministic)
#include <nanoflann.hpp>

#include "numpy_rng.h"
#include "pyjson.h"
#include "scan_fit_tables.h"

namespace cranio {
namespace scan_fit {
namespace {

using Mat3 = Eigen::Matrix3d;
using Vec3 = Eigen::Vector3d;
constexpr double kPi = 3.14159265358979323846;

[[noreturn]] void Fail(const std::string& m) { throw FitError(m); }

std::string G4(double v) {  // Python's f"{v:.4g}"
  char b[64];
  std::snprintf(b, sizeof b, "%.4g", v);
  return b;
}

// numpy's pairwise summation of a contiguous float64 array (add.reduce, used by sum/mean of 1-D arrays).
double PairwiseSum(const double* a, std::size_t n) {
  if (n < 8) {
    double r = -0.0;
    for (std::size_t i = 0; i < n; ++i) r += a[i];
    return r;
  }
  if (n <= 128) {
    double r[8];
    for (int j = 0; j < 8; ++j) r[j] = a[j];
    std::size_t i = 8;
    for (; i < n - (n % 8); i += 8)
      for (int j = 0; j < 8; ++j) r[j] += a[i + std::size_t(j)];
    double res = ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7]));
    for (; i < n; ++i) res += a[i];
    return res;
  }
  std::size_t n2 = n / 2;
  n2 -= n2 % 8;
  return PairwiseSum(a, n2) + PairwiseSum(a + n2, n - n2);
}
double Sum(const std::vector<double>& v) { return 0.0 + PairwiseSum(v.data(), v.size()); }
double Mean(const std::vector<double>& v) { return Sum(v) / double(v.size()); }

double Median(std::vector<double> v) {  // np.median of a 1-D array
  std::sort(v.begin(), v.end());
  const std::size_t n = v.size();
  if (n % 2) return v[n / 2];
  return (v[n / 2 - 1] + v[n / 2]) / 2.0;
}

double Quantile(std::vector<double> v, double q) {  // np.quantile(v, q), method "linear"
  std::sort(v.begin(), v.end());
  const std::size_t n = v.size();
  const double virt = double(n - 1) * q;
  std::size_t lo, hi;
  if (virt >= double(n - 1)) {
    lo = hi = n - 1;
  } else {
    lo = std::size_t(std::floor(virt));
    hi = lo + 1;
  }
  const double gamma = virt - double(lo);
  const double a = v[lo], b = v[hi], diff = b - a;
  return gamma >= 0.5 ? b - diff * (1 - gamma) : a + diff * gamma;
}

// Mean of the smallest max(1, int(keep * n)) values (np.sort(d)[:m].mean()).
double TrimmedMean(std::vector<double> d, double keep) {
  std::sort(d.begin(), d.end());
  std::size_t m = std::max<std::size_t>(1, std::size_t(keep * double(d.size())));
  d.resize(m);
  return Mean(d);
}

double Norm3(const Vec3& v) { return std::sqrt((v[0] * v[0] + v[1] * v[1]) + v[2] * v[2]); }

Vec3 Cross(const Vec3& a, const Vec3& b) {  // np.cross order
  return Vec3(a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]);
}

Vec3 Row(const Points& p, Eigen::Index i) { return Vec3(p(i, 0), p(i, 1), p(i, 2)); }

// scale * src @ rot.T + t
Points Transform(const Points& src, double scale, const Mat3& rot, const Vec3& t) {
  Points out(src.rows(), 3);
  for (Eigen::Index i = 0; i < src.rows(); ++i) {
    const Vec3 x = scale * Row(src, i);
    for (int r = 0; r < 3; ++r) out(i, r) = (rot(r, 0) * x[0] + rot(r, 1) * x[1] + rot(r, 2) * x[2]) + t[r];
  }
  return out;
}

double AngleDeg(const Mat3& a, const Mat3& b) {
  const Mat3 m = a.transpose() * b;
  const double c = std::clamp((((m(0, 0) + m(1, 1)) + m(2, 2)) - 1) / 2, -1.0, 1.0);
  return std::acos(c) * 180.0 / kPi;
}

struct Similarity {
  double scale = 1;
  Mat3 rot = Mat3::Identity();
  Vec3 t = Vec3::Zero();
};

// Weighted Umeyama: (scale, R, t) minimising sum w |scale R src + t - dst|^2 (proper R).
Similarity SimilarityProcrustes(const Points& src, const Points& dst, const std::vector<double>& weights, bool with_scale) {
  const Eigen::Index n = src.rows();
  double wsum = Sum(weights);
  int npos = 0;
  for (double w : weights) npos += w > 0;
  if (wsum <= 0 || npos < 3) Fail("similarity_procrustes: need at least 3 points with positive weight");
  Eigen::VectorXd w(n);
  for (Eigen::Index i = 0; i < n; ++i) w[i] = weights[std::size_t(i)] / wsum;
  const Vec3 ms = (w.transpose() * src).transpose(), md = (w.transpose() * dst).transpose();
  Points a = src.rowwise() - ms.transpose(), b = dst.rowwise() - md.transpose();
  Mat3 cov = (b.array().colwise() * w.array()).matrix().transpose() * a;
  Eigen::JacobiSVD<Mat3> svd(cov, Eigen::ComputeFullU | Eigen::ComputeFullV);
  const Mat3 u = svd.matrixU(), vt = svd.matrixV().transpose();
  Vec3 d(1, 1, 1);
  if (u.determinant() * vt.determinant() < 0) d[2] = -1;
  Similarity s;
  s.rot = u * d.asDiagonal() * vt;
  double var_s = 0;
  {
    std::vector<double> terms(static_cast<std::size_t>(n));
    for (Eigen::Index i = 0; i < n; ++i) terms[std::size_t(i)] = w[i] * ((a(i, 0) * a(i, 0) + a(i, 1) * a(i, 1)) + a(i, 2) * a(i, 2));
    var_s = Sum(terms);
  }
  const Vec3 sv = svd.singularValues();
  s.scale = with_scale ? ((sv[0] * d[0] + sv[1] * d[1]) + sv[2] * d[2]) / var_s : 1.0;
  s.t = md - s.scale * (s.rot * ms);
  return s;
}

// (centroid, proper principal axes as columns) of a surface: area-weighted over triangles when given.
struct Frame {
  Vec3 c;
  Mat3 axes;
};

Frame PrincipalFrame(const Points& points, const Triangles* faces) {
  Mat3 cov;
  Frame f;
  if (!faces) {
    const Eigen::Index n = points.rows();
    Vec3 c = Vec3::Zero();
    for (Eigen::Index i = 0; i < n; ++i) c += Row(points, i);
    c /= double(n);
    Points x = points.rowwise() - c.transpose();
    const Vec3 avg = x.colwise().mean().transpose();  // np.cov centres again
    x = x.rowwise() - avg.transpose();
    cov = x.transpose() * x / double(n - 1);
    f.c = c;
  } else {
    const Eigen::Index nf = faces->rows();
    Points cen(nf, 3);
    std::vector<double> area(static_cast<std::size_t>(nf));
    for (Eigen::Index i = 0; i < nf; ++i) {
      const Vec3 a = Row(points, (*faces)(i, 0)), b = Row(points, (*faces)(i, 1)), c = Row(points, (*faces)(i, 2));
      for (int r = 0; r < 3; ++r) cen(i, r) = ((a[r] + b[r]) + c[r]) / 3.0;
      area[std::size_t(i)] = 0.5 * Norm3(Cross(b - a, c - a));
    }
    const double total = std::max(Sum(area), 1e-30);
    Eigen::VectorXd wgt(nf);
    for (Eigen::Index i = 0; i < nf; ++i) wgt[i] = area[std::size_t(i)] / total;
    f.c = (wgt.transpose() * cen).transpose();
    Points d = cen.rowwise() - f.c.transpose();
    cov = (d.array().colwise() * wgt.array()).matrix().transpose() * d;
  }
  Eigen::SelfAdjointEigenSolver<Mat3> es(cov);
  f.axes = es.eigenvectors();
  const double s = f.axes.determinant();
  f.axes.col(0) *= s > 0 ? 1.0 : (s < 0 ? -1.0 : 0.0);  // np.sign: proper, so candidates are rotations
  return f;
}

std::vector<Mat3> SignedPermutations() {
  static const int perms[6][3] = {{0, 1, 2}, {0, 2, 1}, {1, 0, 2}, {1, 2, 0}, {2, 0, 1}, {2, 1, 0}};
  std::vector<Mat3> out;
  for (const auto& perm : perms)
    for (double sx : {1.0, -1.0})
      for (double sy : {1.0, -1.0})
        for (double sz : {1.0, -1.0}) {
          Mat3 p = Mat3::Zero();
          p(0, perm[0]) = sx;
          p(1, perm[1]) = sy;
          p(2, perm[2]) = sz;
          if (p.determinant() > 0) out.push_back(p);
        }
  return out;
}

std::vector<Mat3> UniformRotations(int n, uint64_t seed) {
  if (n != scan_fit_tables::kNumUniformRotations || seed != uint64_t(scan_fit_tables::kUniformRotationsSeed))
    Fail("only the precomputed spread rotations (n_random=40, seed=0) are available");
  std::vector<Mat3> out(static_cast<std::size_t>(n));
  for (int i = 0; i < n; ++i)
    for (int r = 0; r < 3; ++r)
      for (int c = 0; c < 3; ++c) out[std::size_t(i)](r, c) = scan_fit_tables::kUniformRotations[i][3 * r + c];
  return out;
}

// ------------------------------------------------------------------------------- scan surface

class ScanSurface {
 public:
  ScanSurface(const Points& v, const Triangles* faces, int k_vertices = 3) : vertices(v), k_(k_vertices) {
    if (v.rows() < 10) Fail("scan has only " + std::to_string(v.rows()) + " vertices; need at least 10");
    if (!v.allFinite()) Fail("scan vertices contain NaN or inf");
    const Eigen::Index nv = v.rows();
    boundary.assign(std::size_t(nv), 0);
    if (!faces) {
      nn = std::make_unique<NearestNeighbours>(v);
      used = v;
      PointCloudGeometry();
      return;
    }
    if (faces->rows() == 0) Fail("scan faces must be [F,3], got (0, 3)");
    for (Eigen::Index i = 0; i < faces->size(); ++i)
      if (faces->data()[i] < 0 || faces->data()[i] >= nv)
        Fail("scan faces must be integer indices in [0, " + std::to_string(nv) + ")");
    tri = *faces;
    has_faces = true;
    // vertices no triangle uses cannot carry a closest point: keep them out of the index
    std::vector<char> is_used(static_cast<std::size_t>(nv), 0);
    for (Eigen::Index i = 0; i < tri.size(); ++i) is_used[std::size_t(tri.data()[i])] = 1;
    for (Eigen::Index i = 0; i < nv; ++i)
      if (is_used[std::size_t(i)]) ids.push_back(i);
    used.resize(Eigen::Index(ids.size()), 3);
    for (std::size_t i = 0; i < ids.size(); ++i) used.row(Eigen::Index(i)) = v.row(ids[i]);
    nn = std::make_unique<NearestNeighbours>(used);
    // vertex -> incident faces (CSR), in the order of a stable argsort of the flat face array
    vf_start.assign(std::size_t(nv) + 1, 0);
    for (Eigen::Index i = 0; i < tri.size(); ++i) ++vf_start[std::size_t(tri.data()[i]) + 1];
    for (std::size_t i = 0; i < std::size_t(nv); ++i) vf_start[i + 1] += vf_start[i];
    vf.resize(std::size_t(tri.size()));
    std::vector<int64_t> fill(vf_start.begin(), vf_start.end() - 1);
    for (Eigen::Index i = 0; i < tri.size(); ++i) vf[std::size_t(fill[std::size_t(tri.data()[i])]++)] = i / 3;
    // open-boundary vertices: on an edge used by exactly one triangle
    std::vector<std::pair<int64_t, int64_t>> edges;
    edges.reserve(std::size_t(tri.size()));
    for (Eigen::Index f = 0; f < tri.rows(); ++f)
      for (int k = 0; k < 3; ++k) {
        int64_t a = tri(f, k), b = tri(f, (k + 1) % 3);
        edges.emplace_back(std::min(a, b), std::max(a, b));
      }
    std::sort(edges.begin(), edges.end());
    for (std::size_t i = 0; i < edges.size();) {
      std::size_t j = i;
      while (j < edges.size() && edges[j] == edges[i]) ++j;
      if (j - i == 1) boundary[std::size_t(edges[i].first)] = boundary[std::size_t(edges[i].second)] = 1;
      i = j;
    }
    normals.resize(tri.rows(), 3);
    for (Eigen::Index f = 0; f < tri.rows(); ++f) {
      const Vec3 a = Row(v, tri(f, 0)), b = Row(v, tri(f, 1)), c = Row(v, tri(f, 2));
      const Vec3 n = Cross(b - a, c - a);
      const double ln = std::max(Norm3(n), 1e-30);
      for (int r = 0; r < 3; ++r) normals(f, r) = n[r] / ln;
    }
  }

  struct Closest {
    Points q, normal;
    std::vector<double> dist;
    std::vector<char> on_b;
  };

  // Closest points on the scan surface (see scan_fit.py ScanSurface.closest).
  Closest Query(const Points& p) const {
    const Eigen::Index np = p.rows();
    Closest c;
    c.q.resize(np, 3);
    c.normal.resize(np, 3);
    c.dist.resize(std::size_t(np));
    c.on_b.resize(std::size_t(np));
    std::vector<int64_t> idx;
    std::vector<double> d2;
    const int k = has_faces ? k_ : 1;
    nn->Query(p, k, &idx, &d2);
    const int kk = int(std::min<int64_t>(k, nn->size()));
    if (!has_faces) {
      for (Eigen::Index i = 0; i < np; ++i) {
        const int64_t j = idx[std::size_t(i) * std::size_t(kk)];
        c.q.row(i) = vertices.row(j);
        c.dist[std::size_t(i)] = std::sqrt(d2[std::size_t(i) * std::size_t(kk)]);
        c.on_b[std::size_t(i)] = boundary[std::size_t(j)];
        c.normal.row(i) = normals.row(j);
      }
      return c;
    }
    for (Eigen::Index i = 0; i < np; ++i) {
      const Vec3 pi = Row(p, i);
      double best = std::numeric_limits<double>::infinity();
      Vec3 bq = Vec3::Zero();
      int64_t bf = -1;
      for (int j = 0; j < kk; ++j) {
        const int64_t vtx = ids[std::size_t(idx[std::size_t(i) * std::size_t(kk) + std::size_t(j)])];
        for (int64_t s = vf_start[std::size_t(vtx)]; s < vf_start[std::size_t(vtx) + 1]; ++s) {
          const int64_t f = vf[std::size_t(s)];
          const Vec3 q = ClosestPointOnTriangle(pi, Row(vertices, tri(f, 0)), Row(vertices, tri(f, 1)), Row(vertices, tri(f, 2)));
          const Vec3 dq = q - pi;
          const double dd = (dq[0] * dq[0] + dq[1] * dq[1]) + dq[2] * dq[2];
          if (dd < best || bf < 0) {
            best = dd;
            bq = q;
            bf = f;
          }
        }
      }
      c.q.row(i) = bq.transpose();
      c.dist[std::size_t(i)] = std::sqrt(best);
      // a closest point on the open boundary means the scan does not cover that model part
      const int64_t nearest = ids[std::size_t(idx[std::size_t(i) * std::size_t(kk)])];
      c.on_b[std::size_t(i)] = boundary[std::size_t(nearest)] && c.dist[std::size_t(i)] > 1e-9;
      c.normal.row(i) = normals.row(bf);
    }
    return c;
  }

  const Points& vertices;
  Points used;  // vertices that can carry a closest point (meshes: those some triangle uses)
  bool has_faces = false;
  Triangles tri;
  std::vector<char> boundary;
  std::vector<int64_t> ids, vf_start, vf;
  Points normals;  // per triangle (meshes) or per point (point clouds)
  std::unique_ptr<NearestNeighbours> nn;

 private:
  // Unoriented normals (smallest principal axis of each 16-neighbourhood) and open-boundary points of a
  // point cloud: where the neighbours' centroid sits off the point within the tangent plane by more than
  // 0.35 of the mean neighbour distance.
  void PointCloudGeometry(int k = 16) {
    std::vector<int64_t> idx;
    std::vector<double> d2;
    nn->Query(vertices, k, &idx, &d2);
    const int kk = int(std::min<int64_t>(k, nn->size()));
    const Eigen::Index n = vertices.rows();
    normals.resize(n, 3);
    for (Eigen::Index i = 0; i < n; ++i) {
      const std::size_t base = std::size_t(i) * std::size_t(kk);
      Vec3 cen = Vec3::Zero();
      for (int j = 0; j < kk; ++j) cen += Row(vertices, idx[base + std::size_t(j)]);
      cen /= double(kk);
      Mat3 cov = Mat3::Zero();
      for (int j = 0; j < kk; ++j) {
        const Vec3 d = Row(vertices, idx[base + std::size_t(j)]) - cen;
        cov += d * d.transpose();
      }
      Eigen::SelfAdjointEigenSolver<Mat3> es(cov);
      const Vec3 pn = es.eigenvectors().col(0);
      normals.row(i) = pn.transpose();
      const Vec3 off = cen - Row(vertices, i);
      const double along = (off[0] * pn[0] + off[1] * pn[1]) + off[2] * pn[2];
      const Vec3 off_t = off - along * pn;
      std::vector<double> dist(static_cast<std::size_t>(std::max(kk - 1, 0)));
      for (int j = 1; j < kk; ++j) dist[std::size_t(j - 1)] = std::sqrt(d2[base + std::size_t(j)]);
      const double spread = dist.empty() ? std::nan("") : Mean(dist);
      boundary[std::size_t(i)] = Norm3(off_t) > 0.35 * std::max(spread, 1e-12);
    }
  }

  int k_;
};

// ------------------------------------------------------------------------------- alignment

struct IcpResult {
  Similarity s;
  double score = 0;
  int variant = 0;
};

// Point-to-point trimmed ICP of src onto nn's points; returns (scale, R, t, trimmed mean mm).
IcpResult TrimmedIcp(const Points& src, const NearestNeighbours& nn, Mat3 rot, Vec3 t, double scale, int iters,
                     double keep, bool with_scale) {
  std::vector<int64_t> idx;
  std::vector<double> d2;
  Similarity s;
  s.rot = rot;
  s.t = t;
  s.scale = scale;
  const Eigen::Index n = src.rows();
  Points dst(n, 3);
  std::vector<double> d(static_cast<std::size_t>(n)), w(static_cast<std::size_t>(n));
  for (int it = 0; it < iters; ++it) {
    nn.Query(Transform(src, s.scale, s.rot, s.t), 1, &idx, &d2);
    for (Eigen::Index i = 0; i < n; ++i) d[std::size_t(i)] = std::sqrt(d2[std::size_t(i)]);
    const double q = Quantile(d, keep);
    for (Eigen::Index i = 0; i < n; ++i) {
      w[std::size_t(i)] = d[std::size_t(i)] <= q ? 1.0 : 0.0;
      dst.row(i) = nn.points().row(idx[std::size_t(i)]);
    }
    s = SimilarityProcrustes(src, dst, w, with_scale);
  }
  nn.Query(Transform(src, s.scale, s.rot, s.t), 1, &idx, &d2);
  for (Eigen::Index i = 0; i < n; ++i) d[std::size_t(i)] = std::sqrt(d2[std::size_t(i)]);
  IcpResult r;
  r.s = s;
  r.score = TrimmedMean(d, keep);
  return r;
}

// Indices of n points spread over the set (greedy farthest-point sampling).
std::vector<int64_t> FarthestPoints(const Points& points, int n, uint64_t seed) {
  numpy_rng::Generator rng(seed);
  const Eigen::Index np = points.rows();
  std::vector<int64_t> idx{rng.Integers(np)};
  auto sq = [&](Eigen::Index i, int64_t j) {
    const double dx = points(i, 0) - points(j, 0), dy = points(i, 1) - points(j, 1), dz = points(i, 2) - points(j, 2);
    return (dx * dx + dy * dy) + dz * dz;
  };
  std::vector<double> d(static_cast<std::size_t>(np));
  for (Eigen::Index i = 0; i < np; ++i) d[std::size_t(i)] = sq(i, idx[0]);
  for (int k = 1; k < std::min<int64_t>(n, np); ++k) {
    const int64_t j = int64_t(std::max_element(d.begin(), d.end()) - d.begin());
    idx.push_back(j);
    for (Eigen::Index i = 0; i < np; ++i) d[std::size_t(i)] = std::min(d[std::size_t(i)], sq(i, j));
  }
  return idx;
}

// Starts for scans that hold much more than the face: at each of n_anchors spread-out scan points, the
// model's mid-face point there with its forward axis along the scan normal (both signs), n_roll rolls.
std::vector<Similarity> AnchorCandidates(const Points& v, const Triangles* model_faces, const ScanSurface& surface,
                                         int n_anchors = 32, int n_roll = 12, uint64_t seed = 0) {
  const Frame fr = PrincipalFrame(v, model_faces);
  Vec3 fwd(0, 0, 1);
  if (model_faces) {
    fwd = Vec3::Zero();
    for (Eigen::Index f = 0; f < model_faces->rows(); ++f) {
      const Vec3 a = Row(v, (*model_faces)(f, 0)), b = Row(v, (*model_faces)(f, 1)), c = Row(v, (*model_faces)(f, 2));
      fwd += Cross(b - a, c - a);
    }
  }
  fwd /= Norm3(fwd);
  Eigen::Index mid_i = 0;
  double best = std::numeric_limits<double>::infinity();
  for (Eigen::Index i = 0; i < v.rows(); ++i) {
    const Vec3 off = Row(v, i) - fr.c;
    const double along = (off[0] * fwd[0] + off[1] * fwd[1]) + off[2] * fwd[2];
    const double ray = Norm3(off - along * fwd) - 0.05 * along;
    if (ray < best) {
      best = ray;
      mid_i = i;
    }
  }
  const Vec3 mid = Row(v, mid_i);  // mid-face point (near the nose)
  Vec3 a = Cross(fwd, std::abs(fwd[0]) < 0.9 ? Vec3(1, 0, 0) : Vec3(0, 1, 0));
  a /= Norm3(a);
  Mat3 fm;
  fm.col(0) = a;
  fm.col(1) = Cross(fwd, a);
  fm.col(2) = fwd;
  const std::vector<int64_t> pick = FarthestPoints(surface.used, n_anchors, seed);
  Points anchors(Eigen::Index(pick.size()), 3);
  for (std::size_t i = 0; i < pick.size(); ++i) anchors.row(Eigen::Index(i)) = surface.used.row(pick[i]);
  const ScanSurface::Closest cl = surface.Query(anchors);
  std::vector<Similarity> out;
  for (Eigen::Index i = 0; i < anchors.rows(); ++i) {
    const Vec3 p = Row(anchors, i), n = Row(cl.normal, i);
    for (double sgn : {1.0, -1.0}) {
      const Vec3 z = sgn * n;
      Vec3 x = Cross(z, std::abs(z[0]) < 0.9 ? Vec3(1, 0, 0) : Vec3(0, 1, 0));
      x /= Norm3(x);
      for (int k = 0; k < n_roll; ++k) {
        const double ang = 2 * kPi * k / n_roll;
        const Vec3 xr = std::cos(ang) * x + std::sin(ang) * Cross(z, x);
        Mat3 fs;
        fs.col(0) = xr;
        fs.col(1) = Cross(z, xr);
        fs.col(2) = z;
        Similarity s;
        s.rot = fs * fm.transpose();
        s.t = p - s.rot * mid;
        out.push_back(s);
      }
    }
  }
  return out;
}

// Robust similarity head -> scan without any placement prior; every refined candidate, best first.
std::vector<IcpResult> InitialAlignment(const std::vector<Points>& variants, const Points& scan_points, bool with_scale,
                                        int n_random, int iters, double keep, uint64_t seed, const Frame& model_frame,
                                        const Frame& scan_frame, const std::vector<Similarity>& extra) {
  const Points& src = variants[0];
  NearestNeighbours nn(scan_points);
  const Vec3 cs = model_frame.c, cd = scan_frame.c;
  const Mat3 es = model_frame.axes, ed = scan_frame.axes;
  std::vector<Mat3> cands;
  for (const Mat3& p : SignedPermutations()) cands.push_back((ed * p) * es.transpose());
  for (const Mat3& r : UniformRotations(n_random, seed)) cands.push_back(r);
  const double scale0 = 1.0;  // with_scale is never used by the fit
  std::vector<IcpResult> results;
  for (const Mat3& r : cands) results.push_back(TrimmedIcp(src, nn, r, cd - scale0 * (r * cs), scale0, iters, keep, with_scale));
  for (const Similarity& e : extra) results.push_back(TrimmedIcp(src, nn, e.rot, e.t, scale0, iters, keep, with_scale));
  // refine the best few longer, with each model variant: a near miss can overtake
  std::stable_sort(results.begin(), results.end(), [](const IcpResult& x, const IcpResult& y) { return x.score < y.score; });
  results.resize(std::min<std::size_t>(6, results.size()));
  std::vector<IcpResult> refined;
  for (const IcpResult& r : results)
    for (std::size_t i = 0; i < variants.size(); ++i) {
      IcpResult x = TrimmedIcp(variants[i], nn, r.s.rot, r.s.t, r.s.scale, 3 * iters, keep, with_scale);
      x.variant = int(i);
      refined.push_back(x);
    }
  std::stable_sort(refined.begin(), refined.end(), [](const IcpResult& x, const IcpResult& y) { return x.score < y.score; });
  return refined;
}

// Face samples (vertices, then triangle centroids) as an affine function of the coefficients for a given
// jaw angle: S(c) = B V0 + (B W) V0 (Rj - I)^T - (B W 1) h^T (Rj - I)^T with V0 affine in c.
class LinearFace {
 public:
  LinearFace(const FaceModel& m) : nb_(int(m.basis.size())) {
    const Eigen::Index nv = m.mean.rows(), nf = m.faces.rows();
    np_ = nv + nf;
    // samples = Bsamp @ X for X = mean or a basis component; bw = Bsamp * jaw_weights
    auto sample = [&](const Points& x, bool weighted, Eigen::Index p, int r) {
      if (p < nv) return weighted ? m.jaw_weights[p] * x(p, r) : x(p, r);
      const Eigen::Index f = p - nv;
      int64_t v3[3] = {m.faces(f, 0), m.faces(f, 1), m.faces(f, 2)};
      std::sort(v3, v3 + 3);  // the dense product sums over vertex index
      double s = 0;
      for (int k = 0; k < 3; ++k) {
        const double c = 1.0 / 3.0;  // repeated corners add up, as np.add.at
        s += (weighted ? c * m.jaw_weights[v3[k]] : c) * x(v3[k], r);
      }
      return s;
    };
    b_basis_.resize(3 * np_, nb_);
    bw_basis_.resize(3 * np_, nb_);
    for (int b = 0; b < nb_; ++b)
      for (Eigen::Index p = 0; p < np_; ++p)
        for (int r = 0; r < 3; ++r) {
          b_basis_(3 * p + r, b) = sample(m.basis[std::size_t(b)], false, p, r);
          bw_basis_(3 * p + r, b) = sample(m.basis[std::size_t(b)], true, p, r);
        }
    b_mean_.resize(np_, 3);
    bw_mean_.resize(np_, 3);
    bw_one_.resize(np_);
    for (Eigen::Index p = 0; p < np_; ++p) {
      for (int r = 0; r < 3; ++r) {
        b_mean_(p, r) = sample(m.mean, false, p, r);
        bw_mean_(p, r) = sample(m.mean, true, p, r);
      }
      if (p < nv) {
        bw_one_[p] = m.jaw_weights[p];
      } else {
        const Eigen::Index f = p - nv;
        int64_t v3[3] = {m.faces(f, 0), m.faces(f, 1), m.faces(f, 2)};
        std::sort(v3, v3 + 3);
        double s = 0;
        for (int k = 0; k < 3; ++k) s += (1.0 / 3.0) * m.jaw_weights[v3[k]];
        bw_one_[p] = s;
      }
    }
    hinge_ = m.hinge;
    axis_ = m.axis;
  }

  // (A [P*3, B], b [P*3]) with samples = (A c + b).reshape(P, 3).
  void Design(double jaw, Eigen::MatrixXd* a, Eigen::VectorXd* b) const {
    const Mat3 d = (RotationMatrix(axis_ * jaw) - Mat3::Identity()).transpose();
    a->resize(3 * np_, nb_);
    b->resize(3 * np_);
    for (int c = 0; c < nb_; ++c)
      for (Eigen::Index p = 0; p < np_; ++p) {
        const double x0 = bw_basis_(3 * p, c), x1 = bw_basis_(3 * p + 1, c), x2 = bw_basis_(3 * p + 2, c);
        for (int r = 0; r < 3; ++r)
          (*a)(3 * p + r, c) = b_basis_(3 * p + r, c) + ((x0 * d(0, r) + x1 * d(1, r)) + x2 * d(2, r));
      }
    const Vec3 hd = (hinge_.transpose() * d).transpose();
    for (Eigen::Index p = 0; p < np_; ++p)
      for (int r = 0; r < 3; ++r)
        (*b)(3 * p + r) = (b_mean_(p, r) + ((bw_mean_(p, 0) * d(0, r) + bw_mean_(p, 1) * d(1, r)) + bw_mean_(p, 2) * d(2, r))) -
                          bw_one_[p] * hd[r];
  }

  Eigen::Index num_samples() const { return np_; }

 private:
  int nb_;
  Eigen::Index np_ = 0;
  Eigen::MatrixXd b_basis_, bw_basis_;
  Points b_mean_, bw_mean_;
  Eigen::VectorXd bw_one_;
  Vec3 hinge_, axis_;
};

Points Samples(const Eigen::MatrixXd& a, const Eigen::VectorXd& b, const Eigen::VectorXd& coef) {
  const Eigen::VectorXd s = a * coef + b;
  Points out(s.size() / 3, 3);
  for (Eigen::Index i = 0; i < out.rows(); ++i)
    for (int r = 0; r < 3; ++r) out(i, r) = s[3 * i + r];
  return out;
}

}  // namespace

// ------------------------------------------------------------------------------- public helpers

Eigen::Matrix3d RotationMatrix(const Eigen::Vector3d& r) {
  const double t = Norm3(r);
  if (t < 1e-12) return Mat3::Identity();
  const Vec3 k = r / t;
  Mat3 kx;
  kx << 0, -k[2], k[1], k[2], 0, -k[0], -k[1], k[0], 0;
  return (Mat3::Identity() + std::sin(t) * kx) + (1 - std::cos(t)) * (kx * kx);
}

Eigen::Vector3d RotationVector(const Eigen::Matrix3d& rot) {
  const double c = std::clamp((((rot(0, 0) + rot(1, 1)) + rot(2, 2)) - 1) / 2, -1.0, 1.0);
  const double t = std::acos(c);
  const Vec3 w(rot(2, 1) - rot(1, 2), rot(0, 2) - rot(2, 0), rot(1, 0) - rot(0, 1));
  if (t < 1e-7) return w / 2;
  if (kPi - t < 1e-4) {  // near pi: axis from the symmetric part (R + I)/2 = k k^T
    const Mat3 m = (rot + Mat3::Identity()) / 2;
    int i = 0;
    for (int j = 1; j < 3; ++j)
      if (m(j, j) > m(i, i)) i = j;
    Vec3 k = m.row(i).transpose();
    k /= Norm3(k);
    return k * t;
  }
  return w / (2 * std::sin(t)) * t;
}

Eigen::Vector3d ClosestPointOnTriangle(const Vec3& p, const Vec3& a, const Vec3& b, const Vec3& c) {
  auto dot = [](const Vec3& x, const Vec3& y) { return (x[0] * y[0] + x[1] * y[1]) + x[2] * y[2]; };
  const Vec3 ab = b - a, ac = c - a, ap = p - a;
  const double d1 = dot(ab, ap), d2 = dot(ac, ap);
  const Vec3 bp = p - b;
  const double d3 = dot(ab, bp), d4 = dot(ac, bp);
  const Vec3 cp = p - c;
  const double d5 = dot(ab, cp), d6 = dot(ac, cp);
  const double va = d3 * d6 - d5 * d4, vb = d5 * d2 - d1 * d6, vc = d1 * d4 - d3 * d2;
  const double eps = 1e-30;
  // scan_fit.py assigns interior, edges bc, ac, ab, then vertices c, b, a (later ones win)
  if (d1 <= 0 && d2 <= 0) return a;
  if (d3 >= 0 && d4 <= d3) return b;
  if (d6 >= 0 && d5 <= d6) return c;
  if (vc <= 0 && d1 >= 0 && d3 <= 0) return a + ab * (d1 / std::max(d1 - d3, eps));
  if (vb <= 0 && d2 >= 0 && d6 <= 0) return a + ac * (d2 / std::max(d2 - d6, eps));
  if (va <= 0 && (d4 - d3) >= 0 && (d5 - d6) >= 0) {
    const double t = (d4 - d3) / std::max((d4 - d3) + (d5 - d6), eps);
    return b + (c - b) * t;
  }
  double denom = (va + vb) + vc;
  if (std::abs(denom) < 1e-30) denom = 1e-30;
  const double v = vb / denom, w = vc / denom;
  return (a + ab * v) + ac * w;
}

Points DecodeFace(const FaceModel& m, const Eigen::VectorXd& shape, const Eigen::VectorXd& expression, double jaw) {
  Points v0 = m.mean;
  for (int b = 0; b < m.num_shape; ++b) v0 += shape[b] * m.basis[std::size_t(b)];
  for (int e = 0; e < m.num_expression; ++e) v0 += expression[e] * m.basis[std::size_t(m.num_shape + e)];
  const Mat3 rj = RotationMatrix(m.axis * jaw);
  const Vec3 off = (Mat3::Identity() - rj) * m.hinge;
  Points out(v0.rows(), 3);
  for (Eigen::Index i = 0; i < v0.rows(); ++i) {
    const double w = m.jaw_weights[i];
    const Mat3 mat = Mat3::Identity() + w * (rj - Mat3::Identity());
    const Vec3 x = Row(v0, i);
    for (int r = 0; r < 3; ++r) out(i, r) = ((mat(r, 0) * x[0] + mat(r, 1) * x[1]) + mat(r, 2) * x[2]) + w * off[r];
  }
  return out;
}

FaceModel MakeFaceModel(const float* mean, int nv, const float* shape_basis, int k, const float* expression_basis, int e,
                        const float* jaw_weights, const float* jaw_hinge, const uint32_t* faces, int nf) {
  if (nv <= 0 || k < 0 || e < 0 || !mean || !jaw_weights || !jaw_hinge || (k && !shape_basis) || (e && !expression_basis))
    Fail("face model arrays have inconsistent shapes: mean [V,3], shape_basis [K,V,3], expression_basis [E,V,3], "
         "jaw_weights [V], jaw_hinge [2,3]");
  FaceModel m;
  m.num_shape = k;
  m.num_expression = e;
  auto points = [&](const float* p, const char* name) {
    Points x(nv, 3);
    for (Eigen::Index i = 0; i < x.size(); ++i) x.data()[i] = double(p[i]);
    if (!x.allFinite()) Fail(std::string("face model array ") + name + " contains NaN or inf");
    return x;
  };
  m.mean = points(mean, "mean");
  for (int b = 0; b < k; ++b) m.basis.push_back(points(shape_basis + std::size_t(b) * std::size_t(nv) * 3, "shape_basis"));
  for (int b = 0; b < e; ++b)
    m.basis.push_back(points(expression_basis + std::size_t(b) * std::size_t(nv) * 3, "expression_basis"));
  m.jaw_weights.resize(nv);
  for (int i = 0; i < nv; ++i) m.jaw_weights[i] = jaw_weights[i];
  if (!m.jaw_weights.allFinite()) Fail("face model array jaw_weights contains NaN or inf");
  for (int r = 0; r < 3; ++r) {
    m.hinge[r] = jaw_hinge[r];
    m.axis[r] = jaw_hinge[3 + r];
  }
  if (!m.hinge.allFinite() || !m.axis.allFinite()) Fail("face model array jaw_hinge contains NaN or inf");
  m.faces.resize(faces ? nf : 0, 3);
  for (Eigen::Index i = 0; i < m.faces.size(); ++i) {
    if (faces[i] >= uint32_t(nv)) Fail("face model faces index out of range");
    m.faces.data()[i] = int64_t(faces[i]);
  }
  return m;
}

std::string Units::Repr() const { return is_number ? pyjson::FloatRepr(factor) : "'" + name + "'"; }

double ScanUnitsToMm(const Points& v, const Units& u) {
  if (u.is_number) {
    if (!std::isfinite(u.factor) || u.factor <= 0)
      Fail("units factor must be a positive number of mm per scan unit, got " + pyjson::FloatRepr(u.factor));
    return u.factor;
  }
  static const std::pair<const char*, double> kUnits[] = {{"mm", 1.0}, {"cm", 10.0}, {"m", 1000.0}, {"in", 25.4}};
  if (u.name != "auto") {
    for (const auto& x : kUnits)
      if (u.name == x.first) return x.second;
    Fail("units must be one of ['cm', 'in', 'm', 'mm'], 'auto' or a number; got " + u.Repr());
  }
  // face/head scans: 0.08-1 m across -> metres < 3, centimetres 3..80, millimetres 80..3000 (np.nanmax/nanmin)
  Vec3 lo = Vec3::Constant(std::numeric_limits<double>::quiet_NaN()), hi = lo;
  for (Eigen::Index i = 0; i < v.rows(); ++i)
    for (int r = 0; r < 3; ++r) {
      const double x = v(i, r);
      if (std::isnan(x)) continue;
      if (std::isnan(lo[r]) || x < lo[r]) lo[r] = x;
      if (std::isnan(hi[r]) || x > hi[r]) hi[r] = x;
    }
  const double diag = Norm3(hi - lo);
  static const std::pair<double, double> kRanges[] = {{0.04, 3.0}, {3.0, 80.0}, {80.0, 3000.0}};
  static const double kFactor[] = {1000.0, 10.0, 1.0};
  for (int i = 0; i < 3; ++i)
    if (kRanges[i].first <= diag && diag < kRanges[i].second) return kFactor[i];
  Fail("cannot tell the scan's units from its bounding-box diagonal " + G4(diag));
}

// ------------------------------------------------------------------------------- nearest neighbours

namespace {
struct FloatCloud {
  std::vector<float> pts;
  std::size_t kdtree_get_point_count() const { return pts.size() / 3; }
  float kdtree_get_pt(std::size_t i, std::size_t d) const { return pts[3 * i + d]; }
  template <class BBox>
  bool kdtree_get_bbox(BBox&) const { return false; }
};
using KdTree = nanoflann::KDTreeSingleIndexAdaptor<nanoflann::L2_Simple_Adaptor<float, FloatCloud, float>, FloatCloud, 3, uint32_t>;
}  // namespace

struct NearestNeighbours::Tree {
  FloatCloud cloud;
  std::unique_ptr<KdTree> index;
};

NearestNeighbours::NearestNeighbours(const Points& points) : points_(points), tree_(std::make_unique<Tree>()) {
  if (points.rows() == 0) Fail("nearest neighbours: no points");
  if (points.rows() > int64_t(std::numeric_limits<uint32_t>::max())) Fail("nearest neighbours: too many points");
  tree_->cloud.pts.resize(std::size_t(points.size()));
  for (Eigen::Index i = 0; i < points.size(); ++i) tree_->cloud.pts[std::size_t(i)] = float(points.data()[i]);
  tree_->index = std::make_unique<KdTree>(3, tree_->cloud, nanoflann::KDTreeSingleIndexAdaptorParams(10));
}

NearestNeighbours::~NearestNeighbours() = default;

void NearestNeighbours::Query(const Points& q, int k, std::vector<int64_t>* indices, std::vector<double>* d2) const {
  const std::size_t kk = std::size_t(std::min<int64_t>(k, points_.rows()));
  const std::size_t nq = std::size_t(q.rows());
  indices->assign(nq * kk, 0);
  d2->assign(nq * kk, 0.0);
  std::vector<uint32_t> idx(kk);
  std::vector<float> dist(kk);
  std::vector<std::pair<double, int64_t>> row(kk);
  for (std::size_t i = 0; i < nq; ++i) {
    const float qf[3] = {float(q(Eigen::Index(i), 0)), float(q(Eigen::Index(i), 1)), float(q(Eigen::Index(i), 2))};
    const std::size_t found = tree_->index->knnSearch(qf, kk, idx.data(), dist.data());
    if (found != kk) Fail("nearest neighbours: search returned too few points");
    for (std::size_t j = 0; j < kk; ++j) {
      const Eigen::Index p = Eigen::Index(idx[j]);
      const double dx = points_(p, 0) - q(Eigen::Index(i), 0), dy = points_(p, 1) - q(Eigen::Index(i), 1),
                   dz = points_(p, 2) - q(Eigen::Index(i), 2);
      row[j] = {(dx * dx + dy * dy) + dz * dz, int64_t(idx[j])};
    }
    std::stable_sort(row.begin(), row.end(), [](const auto& x, const auto& y) { return x.first < y.first; });
    for (std::size_t j = 0; j < kk; ++j) {
      (*indices)[i * kk + j] = row[j].second;
      (*d2)[i * kk + j] = row[j].first;
    }
  }
}

// ------------------------------------------------------------------------------- the fit

FitResult FitFaceToScan(const Points& sv, const Triangles* scan_faces, const FaceModel& m, const Units& units,
                        const FitOptions& o) {
  if (!sv.allFinite()) Fail("scan vertices contain NaN or inf");
  const double mm = ScanUnitsToMm(sv, units);
  const Points scan_mm = sv * mm;
  ScanSurface surf(scan_mm, scan_faces);
  const Vec3 ext3 = (surf.used.colwise().maxCoeff() - surf.used.colwise().minCoeff()).transpose();
  const double ext = Norm3(ext3);
  if (!(40.0 <= ext && ext <= 3000.0))
    Fail("scan bounding-box diagonal is " + G4(ext) + " mm: does not look like a face scan in millimetres (units=" +
         units.Repr() + "; pass the right units, e.g. units='m' or 'auto')");
  const bool with_scale = false;
  const int k = m.num_shape, e = m.num_expression, nb = k + e;
  const Triangles* model_faces = m.faces.rows() ? &m.faces : nullptr;
  const LinearFace lin(m);
  std::vector<int> ia;
  for (int i = 0; i < k; ++i) ia.push_back(i);
  if (o.fit_expression)
    for (int i = 0; i < e; ++i) ia.push_back(k + i);
  const int na = int(ia.size());
  Eigen::VectorXd prior_a(na), lo_c(na), hi_c(na);
  for (int j = 0; j < na; ++j) {
    const bool is_shape = ia[std::size_t(j)] < k;
    prior_a[j] = is_shape ? o.shape_prior : o.expression_prior;
    lo_c[j] = is_shape ? -o.shape_limit : o.expression_lo;
    hi_c[j] = is_shape ? o.shape_limit : o.expression_hi;
  }
  const int n_pose = 6 + (o.fit_jaw ? 1 : 0);
  const int n = n_pose + na;
  const double eps_jaw = 1e-3;
  const double scale = 1.0;

  struct State {
    Mat3 rot;
    Vec3 t;
    double jaw;
    Eigen::VectorXd coef;
  };

  // Gauss-Newton on point-to-plane residuals (plus a small point-to-point term that keeps flat regions from
  // sliding) over pose, jaw and the linear coefficients, correspondences recomputed every iteration.
  auto refine = [&](State s, int first, int last) {
    Eigen::MatrixXd a, ap, am;
    Eigen::VectorXd b, bp, bm;
    for (int it = first; it < last; ++it) {
      lin.Design(s.jaw, &a, &b);
      const Points samp = Samples(a, b, s.coef);  // head frame
      const Points moved = Transform(samp, scale, s.rot, s.t);
      const ScanSurface::Closest cl = surf.Query(moved);
      const double thr = std::max(3.0 * Median(cl.dist), it > 3 ? 2.0 * o.noise_mm : 10.0);
      const Eigen::Index P = samp.rows();
      Eigen::VectorXd w(P);
      int nw = 0;
      for (Eigen::Index p = 0; p < P; ++p) {
        w[p] = (cl.dist[std::size_t(p)] <= thr && !cl.on_b[std::size_t(p)]) ? 1.0 / (o.noise_mm * o.noise_mm) : 0.0;
        nw += w[p] > 0;
      }
      if (nw < 10) Fail("scan fit lost the face: fewer than 10 model samples near the scan");
      Points dsj;
      if (o.fit_jaw) {
        lin.Design(s.jaw + eps_jaw, &ap, &bp);
        lin.Design(s.jaw - eps_jaw, &am, &bm);
        const Eigen::VectorXd sp = ap * s.coef + bp, sm = am * s.coef + bm;
        dsj.resize(P, 3);
        for (Eigen::Index p = 0; p < P; ++p)
          for (int r = 0; r < 3; ++r) dsj(p, r) = (sp[3 * p + r] - sm[3 * p + r]) / (2 * eps_jaw);
      }
      // Jacobian of the moved points [P*3, n] wrt (omega, dt, [djaw], dc); rotation updated on the right:
      // moved = s R (x + omega x x) + t
      Eigen::MatrixXd jac(3 * P, n), jp(P, n);
      Eigen::VectorXd res(3 * P), rp(P);
      for (Eigen::Index p = 0; p < P; ++p) {
        const Vec3 x = Row(samp, p);
        Mat3 sk;
        sk << 0, -x[2], x[1], x[2], 0, -x[0], -x[1], x[0], 0;
        jac.block(3 * p, 0, 3, 3) = -scale * (s.rot * sk);
        jac.block(3 * p, 3, 3, 3) = Mat3::Identity();
        int col = 6;
        if (o.fit_jaw) jac.block(3 * p, col++, 3, 1) = scale * (s.rot * Row(dsj, p));
        for (int j = 0; j < na; ++j) {
          const int c = ia[std::size_t(j)];
          const Vec3 ac(a(3 * p, c), a(3 * p + 1, c), a(3 * p + 2, c));
          jac.block(3 * p, col + j, 3, 1) = scale * (s.rot * ac);
        }
        const Vec3 nrm = Row(cl.normal, p);
        for (int r = 0; r < 3; ++r) res[3 * p + r] = moved(p, r) - cl.q(p, r);
        jp.row(p) = nrm.transpose() * jac.block(3 * p, 0, 3, n);
        rp[p] = (nrm[0] * res[3 * p] + nrm[1] * res[3 * p + 1]) + nrm[2] * res[3 * p + 2];
      }
      Eigen::VectorXd w3(3 * P);
      for (Eigen::Index p = 0; p < P; ++p) w3.segment(3 * p, 3).setConstant(w[p]);
      const Eigen::MatrixXd jpw = jp.array().colwise() * w.array();
      const Eigen::MatrixXd jw = jac.array().colwise() * w3.array();
      Eigen::MatrixXd h = jpw.transpose() * jp + o.point_weight * (jw.transpose() * jac);
      Eigen::VectorXd g = jpw.transpose() * rp + o.point_weight * (jw.transpose() * res);
      // coarse to fine: a stiff prior for the first iterations lets pose and jaw settle before the
      // coefficients can bend the face into a wrong local fit
      const double ramp = std::min(1.0, 0.1 + it / 10.0);
      for (int j = 0; j < na; ++j) {
        const double pa = prior_a[j] * ramp;
        h(n_pose + j, n_pose + j) += 1.0 / (pa * pa);
        g[n_pose + j] += s.coef[ia[std::size_t(j)]] / (pa * pa);
      }
      const Eigen::VectorXd hd = h.diagonal();
      for (int j = 0; j < n; ++j) h(j, j) += 1e-6 * hd[j] + 1e-9;
      const Eigen::VectorXd step = -h.partialPivLu().solve(g);
      if (!step.allFinite()) Fail("scan fit diverged: the normal equations have no finite solution");
      s.rot = s.rot * RotationMatrix(step.head<3>());
      s.t = s.t + step.segment<3>(3);
      int off = 6;
      if (o.fit_jaw) s.jaw = std::clamp(s.jaw + step[off++], o.jaw_lo, o.jaw_hi);
      // keep coefficients in the range the model was built for (identity within +-4 SD, designed
      // expressions between -1 and 1.5 of their full action)
      for (int j = 0; j < na; ++j) {
        const int c = ia[std::size_t(j)];
        s.coef[c] = std::clamp(s.coef[c] + step[off + j], lo_c[j], hi_c[j]);
      }
      if (step.cwiseAbs().maxCoeff() < o.tol) break;
    }
    return s;
  };

  // Trimmed mean distance (best 80%) of the model samples that land inside the scan.
  auto score = [&](const State& s) {
    Eigen::MatrixXd a;
    Eigen::VectorXd b;
    lin.Design(s.jaw, &a, &b);
    const ScanSurface::Closest cl = surf.Query(Transform(Samples(a, b, s.coef), scale, s.rot, s.t));
    std::vector<double> inside;
    for (std::size_t i = 0; i < cl.dist.size(); ++i)
      if (!cl.on_b[i]) inside.push_back(cl.dist[i]);
    return TrimmedMean(inside.size() >= 10 ? inside : cl.dist, 0.8);
  };

  // 1. global placement, 2. refinement
  numpy_rng::Generator rng(o.seed);
  Points pts = surf.used;
  if (pts.rows() > o.max_init_points) {
    std::vector<int64_t> pick = rng.ChoiceWithoutReplacement(pts.rows(), o.max_init_points);
    std::sort(pick.begin(), pick.end());
    Points sub(Eigen::Index(pick.size()), 3);
    for (std::size_t i = 0; i < pick.size(); ++i) sub.row(Eigen::Index(i)) = pts.row(pick[i]);
    pts = sub;
  }
  const Eigen::VectorXd zero = Eigen::VectorXd::Zero(nb);
  // the jaw angle has its own local minima, so every hypothesis starts from several openings
  std::vector<double> jaws;
  for (double j : o.fit_jaw ? std::vector<double>{0.0, 0.15, 0.3, 0.45} : std::vector<double>{0.0})
    if (o.jaw_lo <= j && j <= o.jaw_hi) jaws.push_back(j);
  if (jaws.empty()) jaws.push_back(0.0);
  std::vector<Points> variants;
  for (double j : jaws) variants.push_back(DecodeFace(m, Eigen::VectorXd::Zero(k), Eigen::VectorXd::Zero(e), j));
  // a scan much larger than the face (head, shoulders) also gets normal-aligned anchor starts
  const Vec3 mext = (m.mean.colwise().maxCoeff() - m.mean.colwise().minCoeff()).transpose();
  std::vector<Similarity> extra;
  if (ext > 1.4 * Norm3(mext)) extra = AnchorCandidates(variants[0], model_faces, surf, 32, 12, o.seed);
  const std::vector<IcpResult> cands =
      InitialAlignment(variants, pts, with_scale, 40, 8, 0.7, o.seed, PrincipalFrame(variants[0], model_faces),
                       PrincipalFrame(surf.vertices, surf.has_faces ? &surf.tri : nullptr), extra);
  // several hypotheses (distinct rotations) get a short refinement; the best one continues
  std::vector<IcpResult> hyps;
  for (const IcpResult& c : cands) {
    bool distinct = true;
    for (const IcpResult& h : hyps) distinct = distinct && AngleDeg(c.s.rot, h.s.rot) > 10.0;
    if (distinct) hyps.push_back(c);
    if (int(hyps.size()) == o.hypotheses) break;
  }
  const int short_it = std::min(12, o.iterations);
  std::vector<State> tried;
  std::vector<double> scores;
  for (const IcpResult& h : hyps) {
    tried.push_back(refine(State{h.s.rot, h.s.t, jaws[std::size_t(h.variant)], zero}, 0, short_it));
    scores.push_back(score(tried.back()));
  }
  const std::size_t best = std::size_t(std::min_element(scores.begin(), scores.end()) - scores.begin());
  const double init_score = hyps[best].score;
  const State fin = refine(tried[best], short_it, o.iterations);

  Eigen::MatrixXd a;
  Eigen::VectorXd b;
  lin.Design(fin.jaw, &a, &b);
  const ScanSurface::Closest cl = surf.Query(Transform(Samples(a, b, fin.coef), scale, fin.rot, fin.t));
  const double thr = std::max(3.0 * Median(cl.dist), 2.0 * o.noise_mm);
  std::vector<double> inl;
  for (std::size_t i = 0; i < cl.dist.size(); ++i)
    if (cl.dist[i] <= thr && !cl.on_b[i]) inl.push_back(cl.dist[i]);
  FitResult r;
  r.shape = fin.coef.head(k);
  r.expression = fin.coef.tail(e);
  r.jaw = fin.jaw;
  r.rotation = fin.rot;
  r.translation = fin.t / mm;
  r.scale = scale / mm;
  r.residual_mm = inl.empty() ? std::nan("") : Mean(inl);
  r.inlier_fraction = double(inl.size()) / double(cl.dist.size());
  r.init_score_mm = init_score;
  r.vertices = Transform(DecodeFace(m, r.shape, r.expression, fin.jaw), scale, fin.rot, fin.t) / mm;
  return r;
}

}  // namespace scan_fit
}  // namespace cranio
