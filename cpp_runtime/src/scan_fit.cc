// The scan fit of sdk/cranio/scan_fit.py, written for C++ (Eigen, nanoflann): the same steps (spread check,
// pose search over a fixed candidate table, MAP fit, scoring/refusal), constants and candidate order, with
// no attempt to reproduce numpy's summation order or random generator (there are no random draws). The
// two agree numerically, within the tolerances in docs/runtime_cpp.md "Scan fit".
#include "scan_fit.h"

#include <algorithm>
#include <charconv>
#include <array>
#include <cmath>
#include <cstdio>
#include <limits>
#include <numeric>

#define NANOFLANN_FIRST_MATCH  // equal distances: the lower index first (deterministic)
#include <nanoflann.hpp>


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

double Sum(const std::vector<double>& v) { return std::accumulate(v.begin(), v.end(), 0.0); }
double Mean(const std::vector<double>& v) { return Sum(v) / double(v.size()); }

double Median(std::vector<double> v) {  // as np.median: the mean of the two middle values for even sizes
  std::sort(v.begin(), v.end());
  const std::size_t n = v.size();
  if (n % 2) return v[n / 2];
  return (v[n / 2 - 1] + v[n / 2]) / 2.0;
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

  // S(jaw1) - S(jaw0) [P,3] at coefficients c: only the jaw-weighted part moves, (BW c + bw_mean - bw_one h) (D1 - D0)
  Points JawDifference(double jaw1, double jaw0, const Eigen::VectorXd& coef) const {
    const Mat3 dd = (RotationMatrix(axis_ * jaw1) - RotationMatrix(axis_ * jaw0)).transpose();
    const Eigen::VectorXd wc = bw_basis_ * coef;
    Points out(np_, 3);
    for (Eigen::Index p = 0; p < np_; ++p) {
      const Vec3 x(wc[3 * p] + bw_mean_(p, 0) - bw_one_[p] * hinge_[0], wc[3 * p + 1] + bw_mean_(p, 1) - bw_one_[p] * hinge_[1],
                   wc[3 * p + 2] + bw_mean_(p, 2) - bw_one_[p] * hinge_[2]);
      for (int r = 0; r < 3; ++r) out(p, r) = (x[0] * dd(0, r) + x[1] * dd(1, r)) + x[2] * dd(2, r);
    }
    return out;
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

// A number in a message: shortest round-trip digits ("0.001", "1e-05", "nan"), not Python's repr layout.
static std::string Num(double v) {
  if (std::isnan(v)) return "nan";
  if (std::isinf(v)) return v > 0 ? "inf" : "-inf";
  char b[32];
  return std::string(b, std::to_chars(b, b + sizeof b, v).ptr);
}

std::string Units::Repr() const { return is_number ? Num(factor) : "'" + name + "'"; }

double ScanUnitsToMm(const Points& v, const Units& u) {
  if (u.is_number) {
    if (!std::isfinite(u.factor) || u.factor <= 0)
      Fail("units factor must be a positive number of mm per scan unit, got " + Num(u.factor));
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

// ------------------------------------------------------------------------------- the fit, in steps

namespace {

// scan_fit.py's constants (see there for why each has its value)
constexpr int kPoseDirections = 64, kPoseRolls = 12, kPoseModelPoints = 160, kPoseCoarseStride = 3, kPoseKeep = 24,
              kPoseIcpIters = 8;
constexpr double kFeatureRadiusMm = 45.0, kFeatureWeight = 3.0, kScoreCapMm = 10.0;
constexpr double kNoFacePoseMm = 3.5, kNoFacePoseSoftMm = 2.8, kNoFaceFitMm = 2.5, kNoFaceFeatureMm = 2.5;
constexpr double kMinSpreadMm[2] = {20.0, 8.0};
constexpr double kPlausibleZ = 3.090232306167813;
constexpr double kMapPriorRamp = 10.0, kPoseVoxelMm = 4.0;  // FitOptions::iterations defaults to scan_fit.py's MAP_ITERATIONS

std::string G3(double v) {  // Python's f"{v:.3g}"
  char b[64];
  std::snprintf(b, sizeof b, "%.3g", v);
  return b;
}

[[noreturn]] void NoFace(const std::string& reason) { throw NoFaceFound(reason); }

// n unit vectors spread evenly over the sphere (golden-angle spiral): a fixed table.
Points FibonacciDirections(int n) {
  Points out(n, 3);
  for (int k = 0; k < n; ++k) {
    const double i = k + 0.5, z = 1.0 - 2.0 * i / n, r = std::sqrt(std::max(0.0, 1.0 - z * z));
    const double phi = kPi * (3.0 - std::sqrt(5.0)) * i;
    out(k, 0) = r * std::cos(phi);
    out(k, 1) = r * std::sin(phi);
    out(k, 2) = z;
  }
  return out;
}

// Centred scatter matrix c^T c of the points (divided by n when `normalise`).
Mat3 Scatter(const Points& p, Vec3* mean, bool normalise) {
  const Vec3 mu = p.colwise().mean().transpose();
  const Points c = p.rowwise() - mu.transpose();
  if (mean) *mean = mu;
  Mat3 s = c.transpose() * c;
  return normalise ? Mat3(s / double(p.rows())) : s;
}

// Refuse point sets no face scan can be: nearly collinear or nearly planar (principal spreads).
void CheckScanSpread(const Points& points) {
  Eigen::SelfAdjointEigenSolver<Mat3> es(Scatter(points, nullptr, true), Eigen::EigenvaluesOnly);
  const Vec3 ev = es.eigenvalues();
  const double sd[3] = {std::sqrt(std::max(ev[2], 0.0)), std::sqrt(std::max(ev[1], 0.0)), std::sqrt(std::max(ev[0], 0.0))};
  const std::string spread = "(spread " + G3(sd[0]) + " x " + G3(sd[1]) + " x " + G3(sd[2]) + " mm, ";
  if (sd[1] < kMinSpreadMm[0])
    NoFace("the points are nearly collinear " + spread + "a face needs >= " + G4(kMinSpreadMm[0]) +
           " mm across its second axis)");
  if (sd[2] < kMinSpreadMm[1])
    NoFace("the points are nearly planar " + spread + "a face is >= " + G4(kMinSpreadMm[1]) + " mm deep)");
}

// Weighted mean of distances truncated at kScoreCapMm.
double RobustScore(const std::vector<double>& d, const std::vector<double>& w) {
  double num = 0, den = 0;
  for (std::size_t i = 0; i < d.size(); ++i) {
    num += w[i] * std::min(d[i], kScoreCapMm);
    den += w[i];
  }
  return num / den;
}

// What the pose search needs of the face model: a fixed stride of mean-face vertices, their weights, the
// nose tip (head frame: +z forward, +y up).
struct PoseModel {
  Points points;
  std::vector<double> weights;
  Vec3 nose;
  explicit PoseModel(const FaceModel& m) {
    const Eigen::Index nv = m.mean.rows(), step = std::max<Eigen::Index>(1, nv / kPoseModelPoints);
    Eigen::Index top = 0;
    m.mean.col(2).maxCoeff(&top);
    nose = Row(m.mean, top);
    points.resize((nv + step - 1) / step, 3);
    for (Eigen::Index i = 0; i < points.rows(); ++i) {
      points.row(i) = m.mean.row(i * step);
      weights.push_back(Norm3(Row(points, i) - nose) <= kFeatureRadiusMm ? kFeatureWeight : 1.0);
    }
  }
};

struct Pose {
  Mat3 rot;
  Vec3 t;
};

// Deterministic starts: forward directions (Fibonacci table, then the scan's principal axes, then their
// negatives) x kPoseRolls up directions; the nose tip on the scan's most extreme point along the forward.
std::vector<Pose> PoseCandidates(const Points& points, const PoseModel& pm) {
  Eigen::SelfAdjointEigenSolver<Mat3> es(Scatter(points, nullptr, false));
  const Mat3 axes = es.eigenvectors();
  Points dirs(kPoseDirections + 6, 3);
  dirs.topRows(kPoseDirections) = FibonacciDirections(kPoseDirections);
  for (int j = 0; j < 3; ++j) {
    dirs.row(kPoseDirections + j) = axes.col(j).transpose();
    dirs.row(kPoseDirections + 3 + j) = -axes.col(j).transpose();
  }
  std::vector<Pose> out;
  for (Eigen::Index d = 0; d < dirs.rows(); ++d) {
    const Vec3 f = Row(dirs, d);
    Eigen::Index best = 0;
    (points * f).maxCoeff(&best);
    const Vec3 p = Row(points, best);
    int across = 0;
    for (int j = 1; j < 3; ++j)
      if (std::abs(f.dot(axes.col(j))) < std::abs(f.dot(axes.col(across)))) across = j;
    Vec3 u0 = axes.col(across) - axes.col(across).dot(f) * f;
    u0 /= Norm3(u0);
    const Vec3 w0 = Cross(f, u0);
    for (int k = 0; k < kPoseRolls; ++k) {
      const double ang = 2.0 * kPi * k / kPoseRolls;
      const Vec3 up = std::cos(ang) * u0 + std::sin(ang) * w0;
      Pose c;
      c.rot.col(0) = Cross(up, f);
      c.rot.col(1) = up;
      c.rot.col(2) = f;
      c.t = p - c.rot * pm.nose;
      out.push_back(c);
    }
  }
  return out;
}

// Weighted point-to-point ICP of the mean face onto the scan points; pairs beyond max(2.5 x median, 3 mm)
// dropped each iteration.
Pose RigidIcp(const PoseModel& pm, const NearestNeighbours& nn, Pose pose, int iters) {
  std::vector<int64_t> idx;
  std::vector<double> d2;
  const Eigen::Index n = pm.points.rows();
  Points dst(n, 3);
  std::vector<double> d(static_cast<std::size_t>(n)), w(static_cast<std::size_t>(n));
  for (int it = 0; it < iters; ++it) {
    nn.Query(Transform(pm.points, 1.0, pose.rot, pose.t), 1, &idx, &d2);
    for (Eigen::Index i = 0; i < n; ++i) d[std::size_t(i)] = std::sqrt(d2[std::size_t(i)]);
    const double thr = std::max(2.5 * Median(d), 3.0);
    int npos = 0;
    for (Eigen::Index i = 0; i < n; ++i) {
      w[std::size_t(i)] = d[std::size_t(i)] <= thr ? pm.weights[std::size_t(i)] : 0.0;
      npos += w[std::size_t(i)] > 0;
      dst.row(i) = nn.points().row(idx[std::size_t(i)]);
    }
    if (npos < 3) break;
    const Similarity s = SimilarityProcrustes(pm.points, dst, w, false);
    pose.rot = s.rot;
    pose.t = s.t;
  }
  return pose;
}

// Global rigid placement of the mean face: every candidate scored against the scan's points, the
// kPoseKeep best get a rigid ICP and are re-scored against the surface; lowest (score, index) wins.
// Row indices (ascending) of the first point in each occupied cube of side `size` (scan_fit.py voxel_subset).
std::vector<Eigen::Index> VoxelSubset(const Points& p, double size) {
  const Eigen::RowVector3d lo = p.colwise().minCoeff();
  std::vector<std::array<int64_t, 3>> key(std::size_t(p.rows()));
  std::array<int64_t, 3> dims{0, 0, 0};
  for (Eigen::Index i = 0; i < p.rows(); ++i)
    for (int r = 0; r < 3; ++r) {
      key[std::size_t(i)][r] = int64_t(std::floor((p(i, r) - lo[r]) / size));
      dims[r] = std::max(dims[r], key[std::size_t(i)][r] + 1);
    }
  std::vector<std::pair<int64_t, Eigen::Index>> flat(key.size());
  for (std::size_t i = 0; i < key.size(); ++i)
    flat[i] = {(key[i][0] * dims[1] + key[i][1]) * dims[2] + key[i][2], Eigen::Index(i)};
  std::sort(flat.begin(), flat.end());  // by voxel, then index: the first of each run is the voxel's first point
  std::vector<Eigen::Index> out;
  for (std::size_t i = 0; i < flat.size(); ++i)
    if (i == 0 || flat[i].first != flat[i - 1].first) out.push_back(flat[i].second);
  std::sort(out.begin(), out.end());
  return out;
}

Pose PoseSearch(const ScanSurface& surf, const PoseModel& pm, double* score) {
  const std::vector<Pose> cands = PoseCandidates(surf.used, pm);
  // the coarse ranking queries a voxel thinning of the scan: a query far from the surface (most candidates)
  // costs a dense k-d tree dearly, and the ranking needs no sub-voxel distances
  const std::vector<Eigen::Index> sub = VoxelSubset(surf.used, kPoseVoxelMm);
  Points thin(Eigen::Index(sub.size()), 3);
  for (std::size_t i = 0; i < sub.size(); ++i) thin.row(Eigen::Index(i)) = surf.used.row(sub[i]);
  const NearestNeighbours coarse_nn(thin);
  // coarse scores on every kPoseCoarseStride-th pose point: most candidates are far off and cheap to rank
  Points pts((pm.points.rows() + kPoseCoarseStride - 1) / kPoseCoarseStride, 3);
  std::vector<double> wts;
  for (Eigen::Index i = 0; i < pts.rows(); ++i) {
    pts.row(i) = pm.points.row(i * kPoseCoarseStride);
    wts.push_back(pm.weights[std::size_t(i * kPoseCoarseStride)]);
  }
  std::vector<double> coarse(cands.size());
  std::vector<int64_t> idx;
  std::vector<double> d2, d(static_cast<std::size_t>(pts.rows()));
  for (std::size_t c = 0; c < cands.size(); ++c) {
    coarse_nn.Query(Transform(pts, 1.0, cands[c].rot, cands[c].t), 1, &idx, &d2);
    for (std::size_t i = 0; i < d.size(); ++i) d[i] = std::sqrt(d2[i]);
    coarse[c] = RobustScore(d, wts);
  }
  std::vector<std::size_t> order(cands.size());
  std::iota(order.begin(), order.end(), std::size_t(0));
  std::stable_sort(order.begin(), order.end(), [&](std::size_t a, std::size_t b) { return coarse[a] < coarse[b]; });
  struct Scored {
    double score;
    std::size_t index;
    Pose pose;
  };
  std::vector<Scored> best;
  for (std::size_t j = 0; j < std::min<std::size_t>(kPoseKeep, order.size()); ++j) {
    const Pose p = RigidIcp(pm, *surf.nn, cands[order[j]], kPoseIcpIters);
    best.push_back({RobustScore(surf.Query(Transform(pm.points, 1.0, p.rot, p.t)).dist, pm.weights), order[j], p});
  }
  std::sort(best.begin(), best.end(), [](const Scored& a, const Scored& b) {
    return a.score < b.score || (a.score == b.score && a.index < b.index);
  });
  *score = best[0].score;
  return best[0].pose;
}

struct State {
  Mat3 rot;
  Vec3 t;
  double jaw;
  Eigen::VectorXd coef;
};

// Shape, expression, jaw and pose by Gauss-Newton on the posterior (scan_fit.py MapFit).
class MapFit {
 public:
  MapFit(const FaceModel& m, const ScanSurface& surf, const FitOptions& o) : lin(m), surf_(surf), o_(o) {
    k = m.num_shape;
    e = m.num_expression;
    for (int i = 0; i < k; ++i) ia_.push_back(i);
    if (o.fit_expression)
      for (int i = 0; i < e; ++i) ia_.push_back(k + i);
    n_pose_ = 6 + (o.fit_jaw ? 1 : 0);
  }

  // One Gauss-Newton step; returns the largest parameter change.
  double Step(State* s, int it) const {
    const int na = int(ia_.size()), n = n_pose_ + na;
    Eigen::MatrixXd& a = a_;  // reused across steps (no 2 MB allocation per step)
    Eigen::VectorXd b;
    lin.Design(s->jaw, &a, &b);
    const Points samp = Samples(a, b, s->coef);  // head frame
    const Points moved = Transform(samp, 1.0, s->rot, s->t);
    const ScanSurface::Closest cl = surf_.Query(moved);
    const double thr = std::max(3.0 * Median(cl.dist), it > 3 ? 2.0 * o_.noise_mm : 10.0);
    const Eigen::Index P = samp.rows();
    std::vector<char> use(static_cast<std::size_t>(P));
    int nuse = 0;
    for (Eigen::Index p = 0; p < P; ++p) {
      use[std::size_t(p)] = cl.dist[std::size_t(p)] <= thr && !cl.on_b[std::size_t(p)];
      nuse += use[std::size_t(p)];
    }
    if (nuse < 10) NoFace("the face model lost the scan (fewer than 10 model samples near it)");
    const double wv = std::min(1.0, o_.effective_samples / nuse) / (o_.noise_mm * o_.noise_mm);
    Points dsj;
    if (o_.fit_jaw) {
      const double eps = 1e-3;
      dsj = lin.JawDifference(s->jaw + eps, s->jaw - eps, s->coef) / (2 * eps);
    }
    // stacked weighted rows per used sample (point-to-plane row, then the three point-to-point rows), so the
    // normal equations are one matrix product
    rows_.resize(4 * P, n);  // the first 4 * nuse rows are used; kept across steps
    Eigen::MatrixXd& rows = rows_;
    Eigen::MatrixXd jac(3, n);
    Eigen::VectorXd rr(4 * nuse);
    const double sw = std::sqrt(wv), sp = std::sqrt(wv * o_.point_weight);
    Eigen::Index row = 0;
    for (Eigen::Index p = 0; p < P; ++p) {
      if (!use[std::size_t(p)]) continue;
      const Vec3 x = Row(samp, p);
      Mat3 sk;
      sk << 0, -x[2], x[1], x[2], 0, -x[0], -x[1], x[0], 0;
      jac.block(0, 0, 3, 3) = -(s->rot * sk);
      jac.block(0, 3, 3, 3) = Mat3::Identity();
      int col = 6;
      if (o_.fit_jaw) jac.col(col++) = s->rot * Row(dsj, p);
      for (int j = 0; j < na; ++j) {
        const int c = ia_[std::size_t(j)];
        jac.col(col + j) = s->rot * Vec3(a(3 * p, c), a(3 * p + 1, c), a(3 * p + 2, c));
      }
      const Vec3 nrm = Row(cl.normal, p), res = Row(moved, p) - Row(cl.q, p);
      rows.row(row) = sw * (nrm.transpose() * jac);
      rr[row] = sw * nrm.dot(res);
      rows.block(row + 1, 0, 3, n) = sp * jac;
      rr.segment<3>(row + 1) = sp * res;
      row += 4;
    }
    // H = rows^T rows: only the lower triangle is computed (half the work), then mirrored
    Eigen::MatrixXd h = Eigen::MatrixXd::Zero(n, n);
    h.selfadjointView<Eigen::Lower>().rankUpdate(rows.topRows(4 * nuse).transpose());
    h.triangularView<Eigen::StrictlyUpper>() = h.transpose();
    Eigen::VectorXd g = rows.topRows(4 * nuse).transpose() * rr;
    // coarse to fine: a stiff prior for the first iterations lets pose and jaw settle first
    const double ramp = std::min(1.0, 0.1 + it / kMapPriorRamp);
    for (int j = 0; j < na; ++j) {
      const bool is_shape = ia_[std::size_t(j)] < k;
      const double pa = (is_shape ? o_.shape_prior : o_.expression_prior) * ramp;
      h(n_pose_ + j, n_pose_ + j) += 1.0 / (pa * pa);
      g[n_pose_ + j] += s->coef[ia_[std::size_t(j)]] / (pa * pa);
    }
    const Eigen::VectorXd hd = h.diagonal();
    for (int j = 0; j < n; ++j) h(j, j) += 1e-6 * hd[j] + 1e-9;
    const Eigen::VectorXd st = -h.ldlt().solve(g);
    if (!st.allFinite()) Fail("scan fit diverged: the normal equations have no finite solution");
    s->rot = s->rot * RotationMatrix(st.head<3>());
    s->t += st.segment<3>(3);
    if (o_.fit_jaw) s->jaw = std::clamp(s->jaw + st[6], o_.jaw_lo, o_.jaw_hi);
    // the range the model was built for: identity within +-4 SD, expressions -1 .. 1.5
    for (int j = 0; j < na; ++j) {
      const int c = ia_[std::size_t(j)];
      const bool is_shape = c < k;
      s->coef[c] = std::clamp(s->coef[c] + st[n_pose_ + j], is_shape ? -o_.shape_limit : o_.expression_lo,
                              is_shape ? o_.shape_limit : o_.expression_hi);
    }
    return st.cwiseAbs().maxCoeff();
  }

  State Run(State s, int iterations) const {
    for (int it = 0; it < iterations; ++it)
      if (Step(&s, it) < o_.tol) break;
    return s;
  }

  Points Sampled(const State& s) const {
    Eigen::MatrixXd a;
    Eigen::VectorXd b;
    lin.Design(s.jaw, &a, &b);
    return Transform(Samples(a, b, s.coef), 1.0, s.rot, s.t);
  }

  LinearFace lin;
  int k = 0, e = 0;

 private:
  const ScanSurface& surf_;
  const FitOptions& o_;
  std::vector<int> ia_;
  int n_pose_ = 6;
  mutable Eigen::MatrixXd a_, rows_;  // workspaces of Step
};

// The fitted face's residuals (scan_fit.py score_fit): robust score (as the pose search's, weights of the fit's
// samples on the mean face), median distance of the nose/eye samples, inliers and their mean distance.
struct FitScore {
  double score_mm = 0, feature_mm = 0, residual_mm = 0, inlier_fraction = 0;
};

FitScore ScoreFit(const MapFit& fit, const ScanSurface& surf, const PoseModel& pm, const State& fin, const FitOptions& o) {
  Eigen::MatrixXd a0;
  Eigen::VectorXd b0;
  fit.lin.Design(0.0, &a0, &b0);
  const Points mean_samples = Samples(a0, b0, Eigen::VectorXd::Zero(fit.k + fit.e));
  std::vector<double> sw(static_cast<std::size_t>(mean_samples.rows()));
  for (Eigen::Index i = 0; i < mean_samples.rows(); ++i)
    sw[std::size_t(i)] = Norm3(Row(mean_samples, i) - pm.nose) <= kFeatureRadiusMm ? kFeatureWeight : 1.0;
  const ScanSurface::Closest cl = surf.Query(fit.Sampled(fin));
  const double thr = std::max(3.0 * Median(cl.dist), 2.0 * o.noise_mm);
  std::vector<double> inl, feat;
  for (std::size_t i = 0; i < cl.dist.size(); ++i) {
    if (cl.dist[i] <= thr && !cl.on_b[i]) inl.push_back(cl.dist[i]);
    if (sw[i] > 1.0) feat.push_back(cl.dist[i]);
  }
  FitScore sc;
  sc.score_mm = RobustScore(cl.dist, sw);
  sc.feature_mm = Median(feat);
  sc.residual_mm = inl.empty() ? std::nan("") : Mean(inl);
  sc.inlier_fraction = double(inl.size()) / double(cl.dist.size());
  return sc;
}

}  // namespace

void ShapePlausibility(const Eigen::VectorXd& shape, double* distance, double* limit) {
  const double k = double(shape.size());
  const double q = k * std::pow(1.0 - 2.0 / (9.0 * k) + kPlausibleZ * std::sqrt(2.0 / (9.0 * k)), 3);
  *distance = shape.norm();
  *limit = std::sqrt(q);
}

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
  CheckScanSpread(surf.used);
  const PoseModel pm(m);
  double pose_score = 0;
  const Pose pose = PoseSearch(surf, pm, &pose_score);
  if (pose_score > kNoFacePoseMm)
    NoFace("the best placement of the mean face leaves a robust residual of " + G3(pose_score) +
           " mm (a face scan leaves < " + G4(kNoFacePoseMm) + " mm)");
  const MapFit fit(m, surf, o);
  const State fin = fit.Run(State{pose.rot, pose.t, 0.0, Eigen::VectorXd::Zero(fit.k + fit.e)}, o.iterations);

  const FitScore sc = ScoreFit(fit, surf, pm, fin, o);
  FitResult r;
  r.score_mm = sc.score_mm;
  r.feature_mm = sc.feature_mm;
  if (r.score_mm > kNoFaceFitMm || r.feature_mm > kNoFaceFeatureMm)
    NoFace("the fitted face model stays " + G3(r.score_mm) + " mm from the scan (" + G3(r.feature_mm) +
           " mm around the nose and eyes; a face scan: < " + G4(kNoFaceFitMm) + " and < " + G4(kNoFaceFeatureMm) + " mm)");
  r.shape = fin.coef.head(fit.k);
  r.expression = fin.coef.tail(fit.e);
  r.jaw = fin.jaw;
  r.rotation = fin.rot;
  r.translation = fin.t / mm;
  r.scale = 1.0 / mm;
  r.residual_mm = sc.residual_mm;
  r.inlier_fraction = sc.inlier_fraction;
  r.pose_score_mm = pose_score;
  ShapePlausibility(r.shape, &r.mahalanobis, &r.mahalanobis_limit);
  r.plausible = r.mahalanobis <= r.mahalanobis_limit;
  if (pose_score > kNoFacePoseSoftMm && !r.plausible)
    NoFace("the best placement of the mean face leaves a robust residual of " + G3(pose_score) + " mm (a face scan leaves < " +
           G4(kNoFacePoseSoftMm) + " mm) and fitting the scan takes an implausible shape (Mahalanobis distance " +
           G3(r.mahalanobis) + ", limit " + G3(r.mahalanobis_limit) + ")");
  r.vertices = Transform(DecodeFace(m, r.shape, r.expression, fin.jaw), 1.0, fin.rot, fin.t) / mm;
  return r;
}

}  // namespace scan_fit
}  // namespace cranio
