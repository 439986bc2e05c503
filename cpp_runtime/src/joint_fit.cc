// The joint multi-view fit: sdk/cranio/joint_fit.py joint_fit in the same steps, the same float64 arithmetic
// where it is cheap to follow (element-wise formulas, the damping rule, the stopping rule, the Rodrigues
// update), Eigen for the products and the solve (numpy: BLAS and LAPACK gesv; here partial-pivoting LU too).
// Model of view v: camera point C = s_v R_v V(shape, expr_v, jaw_v) + t_v (px, relative to the principal
// point), observed landmark x = C_x / (1 + C_z / f_v), y = C_y / (1 + C_z / f_v), z = k_v C_z.
#include "joint_fit.h"

#include <algorithm>
#include <limits>
#include <string>

namespace cranio {
namespace {

constexpr double kFullFrameDiagonalMm = 43.2666;  // joint_fit.py FULL_FRAME_DIAGONAL_MM

[[noreturn]] void Bad(const std::string& m) { throw std::invalid_argument("JointFit: " + m); }

// face.py rotation_matrix (Rodrigues) in float64.
Eigen::Matrix3d Rodrigues(const Eigen::Vector3d& r) {
  const double t = std::sqrt(r.dot(r));
  if (t < 1e-12) return Eigen::Matrix3d::Identity();
  const Eigen::Vector3d k = r / t;
  Eigen::Matrix3d kx;
  kx << 0, -k[2], k[1], k[2], 0, -k[0], -k[1], k[0], 0;
  const Eigen::Matrix3d kk = kx * kx;
  return Eigen::Matrix3d::Identity() + std::sin(t) * kx + (1 - std::cos(t)) * kk;
}

struct State {
  Eigen::VectorXd shape;
  std::vector<Eigen::Matrix3d> rot;
  std::vector<double> logs;
  std::vector<Eigen::Vector3d> trans;
  std::vector<Eigen::VectorXd> expr;
  std::vector<double> jaw, u, lz;
};

class Fitter {
 public:
  Fitter(const JointFaceModel& m, const std::vector<JointView>& views, const JointFitSettings& cfg)
      : m_(m), cfg_(cfg), n_(int(views.size())), nvert_(m.num_vertices), k_(m.num_shape), e_(m.num_expression),
        nv_(10 + m.num_expression) {
    zw_ << 1.0, 1.0, cfg.z_weight;
    obs_.resize(std::size_t(n_));
    valid_.resize(std::size_t(n_));
    u0_.resize(std::size_t(n_));
    iod_.resize(std::size_t(n_));
    for (int v = 0; v < n_; ++v) {
      const JointView& jv = views[std::size_t(v)];
      const double w = jv.width, h = jv.height;
      Eigen::VectorXd o(3 * nvert_);
      std::vector<char> ok(static_cast<std::size_t>(nvert_));
      for (int p = 0; p < nvert_; ++p) {
        const double x = jv.landmarks[std::size_t(3 * p)] - w / 2, y = jv.landmarks[std::size_t(3 * p + 1)] - h / 2,
                     z = jv.landmarks[std::size_t(3 * p + 2)] - 0.0;
        ok[std::size_t(p)] = std::isfinite(x) && std::isfinite(y) && std::isfinite(z);
        o[3 * p] = ok[std::size_t(p)] ? x : 0.0;
        o[3 * p + 1] = ok[std::size_t(p)] ? y : 0.0;
        o[3 * p + 2] = ok[std::size_t(p)] ? z : 0.0;
      }
      const bool given = std::isfinite(jv.focal_px) && jv.focal_px > 0;
      u0_[std::size_t(v)] = std::log(given ? jv.focal_px : DefaultFocalPx(w, h, cfg));
      double iod = 0.0;
      if (nvert_ > 263 && ok[33] && ok[263]) iod = std::hypot(o[3 * 33] - o[3 * 263], o[3 * 33 + 1] - o[3 * 263 + 1]);
      iod_[std::size_t(v)] = iod > 0 ? iod : 1.0;
      obs_[std::size_t(v)] = std::move(o);
      valid_[std::size_t(v)] = std::move(ok);
    }
  }

  JointFitResult Run(const std::vector<JointView>& views) {
    State s;
    s.shape = Eigen::VectorXd::Zero(k_);
    for (const JointView& jv : views) s.shape += jv.shape;  // np.mean(..., 0): summed in view order, then / n
    s.shape /= double(n_);
    for (const JointView& jv : views) {
      s.rot.push_back(Rodrigues(jv.rotation));
      s.logs.push_back(std::log(jv.scale));
      s.trans.push_back(jv.translation - Eigen::Vector3d(jv.width / 2, jv.height / 2, 0.0));
      s.expr.push_back(jv.expression);
      s.jaw.push_back(jv.jaw);
    }
    s.u = u0_;
    s.lz.assign(std::size_t(n_), 0.0);

    const int npar = k_ + n_ * nv_;
    const double dw = cfg_.data_weight;
    double lam = 1e-3;
    int it = 0;
    std::vector<Eigen::VectorXd> pred;
    std::vector<Eigen::MatrixXd> jacs;
    for (it = 1; it <= cfg_.iterations; ++it) {
      Forward(s, &pred, &jacs);
      // per-view noise from the residuals (floor noise_floor_iod x inter-ocular distance), Huber weights
      std::vector<double> sig(static_cast<std::size_t>(n_));
      std::vector<Eigen::VectorXd> wgt(static_cast<std::size_t>(n_));
      for (int v = 0; v < n_; ++v) {
        const Eigen::VectorXd& o = obs_[std::size_t(v)];
        const Eigen::VectorXd& pr = pred[std::size_t(v)];
        const std::vector<char>& ok = valid_[std::size_t(v)];
        double ss = 0, cnt = 0;
        for (int p = 0; p < nvert_; ++p) {
          if (!ok[std::size_t(p)]) continue;
          cnt += 1;
          for (int c = 0; c < 3; ++c) {
            const double r = (o[3 * p + c] - pr[3 * p + c]) * zw_[c];
            ss += r * r;
          }
        }
        cnt *= 3.0;
        sig[std::size_t(v)] = std::max(std::sqrt(ss / std::max(cnt, 1.0)), cfg_.noise_floor_iod * iod_[std::size_t(v)]);
        const double cut = cfg_.huber * sig[std::size_t(v)];
        Eigen::VectorXd w(nvert_);
        for (int p = 0; p < nvert_; ++p) {
          double e2 = 0;
          for (int c = 0; c < 3; ++c) {
            const double r = (o[3 * p + c] - pr[3 * p + c]) * zw_[c];
            e2 += r * r;
          }
          const double en = std::sqrt(e2);
          w[p] = ok[std::size_t(p)] ? (en <= cut ? 1.0 : cut / std::max(en, 1e-300)) : 0.0;
        }
        wgt[std::size_t(v)] = std::move(w);
      }
      const double c0 = Cost(pred, s, wgt, sig);
      Eigen::MatrixXd hess = Eigen::MatrixXd::Zero(npar, npar);
      Eigen::VectorXd grad = Eigen::VectorXd::Zero(npar);
      for (int v = 0; v < n_; ++v) {
        Eigen::VectorXd sw(3 * nvert_);
        for (int p = 0; p < nvert_; ++p)
          for (int c = 0; c < 3; ++c) sw[3 * p + c] = std::sqrt(dw * wgt[std::size_t(v)][p]) * zw_[c] / sig[std::size_t(v)];
        const Eigen::MatrixXd jv = sw.asDiagonal() * jacs[std::size_t(v)];
        const Eigen::VectorXd rv = (obs_[std::size_t(v)] - pred[std::size_t(v)]).cwiseProduct(sw);
        Eigen::MatrixXd hb = Eigen::MatrixXd::Zero(k_ + nv_, k_ + nv_);
        hb.selfadjointView<Eigen::Lower>().rankUpdate(jv.transpose());
        hb.triangularView<Eigen::StrictlyUpper>() = hb.transpose();
        const Eigen::VectorXd gb = jv.transpose() * rv;
        const int b = k_ + v * nv_;
        hess.block(0, 0, k_, k_) += hb.block(0, 0, k_, k_);
        hess.block(0, b, k_, nv_) += hb.block(0, k_, k_, nv_);
        hess.block(b, 0, nv_, k_) += hb.block(k_, 0, nv_, k_);
        hess.block(b, b, nv_, nv_) += hb.block(k_, k_, nv_, nv_);
        grad.segment(0, k_) += gb.segment(0, k_);
        grad.segment(b, nv_) += gb.segment(k_, nv_);
      }
      Eigen::VectorXd prior_h = Eigen::VectorXd::Zero(npar);
      prior_h.head(k_).setOnes();
      grad.head(k_) -= s.shape;
      const double pe = std::pow(cfg_.expression_sd, -2.0), pj = std::pow(cfg_.jaw_sd, -2.0),
                   pf = std::pow(cfg_.focal_log_sd, -2.0), pz = std::pow(cfg_.z_scale_log_sd, -2.0);
      for (int v = 0; v < n_; ++v) {
        const int b = k_ + v * nv_;
        const std::size_t vi = std::size_t(v);
        prior_h.segment(b + 7, e_).setConstant(pe);
        grad.segment(b + 7, e_) -= s.expr[vi] * pe;
        prior_h[b + 7 + e_] = pj;
        grad[b + 7 + e_] -= (s.jaw[vi] - cfg_.jaw_mean) * pj;
        prior_h[b + 8 + e_] = pf;
        grad[b + 8 + e_] -= (s.u[vi] - u0_[vi]) * pf;
        prior_h[b + 9 + e_] = pz;
        grad[b + 9 + e_] -= s.lz[vi] * pz;
      }
      hess.diagonal() += prior_h;
      const Eigen::VectorXd diag = hess.diagonal();
      bool stepped = false;
      double c1 = 0;
      for (int t = 0; t < cfg_.damping_tries; ++t) {
        Eigen::MatrixXd a = hess;
        a.diagonal() += lam * diag;
        const Eigen::VectorXd dx = a.partialPivLu().solve(grad);
        State cand;
        cand.shape = s.shape + dx.head(k_);
        for (int v = 0; v < n_; ++v) {
          const int b = k_ + v * nv_;
          const std::size_t vi = std::size_t(v);
          cand.rot.push_back(Rodrigues(dx.segment<3>(b)) * s.rot[vi]);
          cand.logs.push_back(s.logs[vi] + dx[b + 3]);
          cand.trans.push_back(s.trans[vi] + dx.segment<3>(b + 4));
          cand.expr.push_back(s.expr[vi] + dx.segment(b + 7, e_));
          cand.jaw.push_back(s.jaw[vi] + dx[b + 7 + e_]);
          cand.u.push_back(s.u[vi] + dx[b + 8 + e_]);
          cand.lz.push_back(s.lz[vi] + dx[b + 9 + e_]);
        }
        std::vector<Eigen::VectorXd> cpred;
        Forward(cand, &cpred, nullptr);
        c1 = Cost(cpred, cand, wgt, sig);
        if (c1 < c0) {
          s = std::move(cand);
          stepped = true;
          lam = std::max(lam / 3.0, 1e-7);
          break;
        }
        lam *= 10.0;
      }
      if (!stepped) break;
      if (c0 - c1 <= 1e-9 * c0) break;
    }
    if (it > cfg_.iterations) it = cfg_.iterations;  // Python's for loop leaves `it` at its last value
    Forward(s, &pred, nullptr);
    JointFitResult res;
    res.shape = s.shape;
    res.expression = s.expr;
    res.jaw = s.jaw;
    res.rotation = s.rot;
    res.translation = s.trans;
    res.iterations = cfg_.iterations >= 1 ? it : 0;
    for (int v = 0; v < n_; ++v) {
      const std::size_t vi = std::size_t(v);
      res.scale.push_back(std::exp(s.logs[vi]));
      res.focal_px.push_back(std::exp(s.u[vi]));
      double ss = 0, cnt = 0;
      for (int p = 0; p < nvert_; ++p) {
        if (!valid_[vi][std::size_t(p)]) continue;
        cnt += 1;
        for (int c = 0; c < 3; ++c) {
          const double r = (obs_[vi][3 * p + c] - pred[vi][3 * p + c]) * zw_[c];
          ss += r * r;
        }
      }
      res.noise_px.push_back(std::sqrt(ss / std::max(3.0 * cnt, 1.0)));
    }
    return res;
  }

 private:
  // The jaw's per-vertex affine map: vert = M_p v0_p + c_p (joint_fit.py jaw_affine).
  void JawAffine(double j, std::vector<Eigen::Matrix3d>* mm, std::vector<Eigen::Vector3d>* cc) const {
    const Eigen::Matrix3d rj = Rodrigues(m_.axis * j);
    const Eigen::Matrix3d eye = Eigen::Matrix3d::Identity();
    const Eigen::Matrix3d dr = rj - eye;
    const Eigen::Vector3d ch = (eye - rj) * m_.hinge;
    mm->resize(std::size_t(nvert_));
    cc->resize(std::size_t(nvert_));
    for (int p = 0; p < nvert_; ++p) {
      const double w = m_.jaw_weights[p];
      (*mm)[std::size_t(p)] = eye + w * dr;
      (*cc)[std::size_t(p)] = w * ch;
    }
  }

  static Eigen::Vector3d Apply(const Eigen::Matrix3d& a, const Eigen::Vector3d& x) {  // einsum("ij,j->i")
    return Eigen::Vector3d(a(0, 0) * x[0] + a(0, 1) * x[1] + a(0, 2) * x[2], a(1, 0) * x[0] + a(1, 1) * x[1] + a(1, 2) * x[2],
                           a(2, 0) * x[0] + a(2, 1) * x[1] + a(2, 2) * x[2]);
  }

  void Forward(const State& s, std::vector<Eigen::VectorXd>* preds, std::vector<Eigen::MatrixXd>* jacs) const {
    preds->assign(std::size_t(n_), Eigen::VectorXd());
    if (jacs) jacs->assign(std::size_t(n_), Eigen::MatrixXd());
    const Eigen::VectorXd base = m_.mean + m_.shape_basis * s.shape;
    std::vector<Eigen::Matrix3d> mj, mp, mm;
    std::vector<Eigen::Vector3d> cj, cp, cm;
    for (int v = 0; v < n_; ++v) {
      const std::size_t vi = std::size_t(v);
      const Eigen::VectorXd v0 = base + m_.expression_basis * s.expr[vi];
      JawAffine(s.jaw[vi], &mj, &cj);
      const double sc = std::exp(s.logs[vi]);
      const Eigen::Matrix3d& r = s.rot[vi];
      const double q = std::exp(-s.u[vi]), kap = std::exp(s.lz[vi]);
      Eigen::VectorXd pr(3 * nvert_);
      Eigen::MatrixXd jac;
      if (jacs) {
        jac.resize(3 * nvert_, k_ + nv_);
        JawAffine(s.jaw[vi] + kEps, &mp, &cp);
        JawAffine(s.jaw[vi] - kEps, &mm, &cm);
      }
      const Eigen::Matrix3d srot = sc * r;
      for (int p = 0; p < nvert_; ++p) {
        const std::size_t pi = std::size_t(p);
        const Eigen::Vector3d v0p = v0.segment<3>(3 * p);
        const Eigen::Vector3d vert = Apply(mj[pi], v0p) + cj[pi];
        const Eigen::Vector3d su = sc * Apply(r, vert);
        const Eigen::Vector3d cam = su + s.trans[vi];
        const double den = 1.0 + q * cam[2];
        pr[3 * p] = cam[0] / den;
        pr[3 * p + 1] = cam[1] / den;
        pr[3 * p + 2] = kap * cam[2];
        if (!jacs) continue;
        const double den2 = den * den;
        Eigen::Matrix3d d = Eigen::Matrix3d::Zero();  // d pred / d cam
        d(0, 0) = d(1, 1) = 1.0 / den;
        d(0, 2) = -q * cam[0] / den2;
        d(1, 2) = -q * cam[1] / den2;
        d(2, 2) = kap;
        const Eigen::Matrix3d a = (d * srot) * mj[pi];  // d pred / d V0
        Eigen::Matrix3d sk = Eigen::Matrix3d::Zero();  // d cam / d omega (update exp(omega) R) = -[s R V]x
        sk(0, 1) = su[2], sk(0, 2) = -su[1], sk(1, 2) = su[0];
        sk(1, 0) = -su[2], sk(2, 0) = su[1], sk(2, 1) = -su[0];
        const Eigen::Vector3d dvert = (Apply(mp[pi] - mm[pi], v0p) + cp[pi] - cm[pi]) / (2 * kEps);
        const int row = 3 * p;
        jac.block(row, 0, 3, k_).noalias() = a * m_.shape_basis.block(row, 0, 3, k_);
        jac.block<3, 3>(row, k_) = d * sk;
        jac.block<3, 1>(row, k_ + 3) = d * su;
        jac.block<3, 3>(row, k_ + 4) = d;
        jac.block(row, k_ + 7, 3, e_).noalias() = a * m_.expression_basis.block(row, 0, 3, e_);
        jac.block<3, 1>(row, k_ + 7 + e_) = d * Apply(srot, dvert);
        jac(row, k_ + 8 + e_) = q * cam[0] * cam[2] / den2;
        jac(row + 1, k_ + 8 + e_) = q * cam[1] * cam[2] / den2;
        jac(row + 2, k_ + 8 + e_) = 0.0;
        jac(row, k_ + 9 + e_) = 0.0;
        jac(row + 1, k_ + 9 + e_) = 0.0;
        jac(row + 2, k_ + 9 + e_) = kap * cam[2];
      }
      (*preds)[vi] = std::move(pr);
      if (jacs) (*jacs)[vi] = std::move(jac);
    }
  }

  double Cost(const std::vector<Eigen::VectorXd>& pred, const State& s, const std::vector<Eigen::VectorXd>& wgt,
              const std::vector<double>& sig) const {
    double data = 0;
    for (int v = 0; v < n_; ++v) {
      const std::size_t vi = std::size_t(v);
      for (int p = 0; p < nvert_; ++p)
        for (int c = 0; c < 3; ++c) {
          const double r = (obs_[vi][3 * p + c] - pred[vi][3 * p + c]) * zw_[c] / sig[vi];
          data += wgt[vi][p] * r * r;
        }
    }
    double ex = 0, ja = 0, fo = 0, zs = 0;
    for (int v = 0; v < n_; ++v) {
      const std::size_t vi = std::size_t(v);
      for (int i = 0; i < e_; ++i) {
        const double x = s.expr[vi][i] / cfg_.expression_sd;
        ex += x * x;
      }
      const double j = (s.jaw[vi] - cfg_.jaw_mean) / cfg_.jaw_sd, f = (s.u[vi] - u0_[vi]) / cfg_.focal_log_sd,
                   z = s.lz[vi] / cfg_.z_scale_log_sd;
      ja += j * j;
      fo += f * f;
      zs += z * z;
    }
    return cfg_.data_weight * data + s.shape.dot(s.shape) + ex + ja + fo + zs;
  }

  static constexpr double kEps = 1e-4;  // the numerical jaw derivative's step
  const JointFaceModel& m_;
  const JointFitSettings& cfg_;
  const int n_, nvert_, k_, e_, nv_;
  Eigen::Vector3d zw_;
  std::vector<Eigen::VectorXd> obs_;  // [V*3] landmarks relative to the principal point, 0 where invalid
  std::vector<std::vector<char>> valid_;
  std::vector<double> u0_, iod_;
};

}  // namespace

double DefaultFocalPx(double width, double height, const JointFitSettings& settings) {
  return settings.focal_35mm / kFullFrameDiagonalMm * std::hypot(width, height);
}

JointFaceModel MakeJointFaceModel(const float* mean, int nv, const float* sb, int k, const float* eb, int e,
                                  const float* jw, const float* hinge) {
  if (nv <= 0 || k < 0 || e < 0 || !mean || !jw || !hinge || (k && !sb) || (e && !eb))
    Bad("face model arrays missing or empty");
  JointFaceModel m;
  m.num_vertices = nv, m.num_shape = k, m.num_expression = e;
  m.mean.resize(3 * nv);
  for (int i = 0; i < 3 * nv; ++i) m.mean[i] = double(mean[i]);
  m.shape_basis.resize(3 * nv, k);
  for (int c = 0; c < k; ++c)
    for (int i = 0; i < 3 * nv; ++i) m.shape_basis(i, c) = double(sb[std::size_t(c) * std::size_t(3 * nv) + std::size_t(i)]);
  m.expression_basis.resize(3 * nv, e);
  for (int c = 0; c < e; ++c)
    for (int i = 0; i < 3 * nv; ++i)
      m.expression_basis(i, c) = double(eb[std::size_t(c) * std::size_t(3 * nv) + std::size_t(i)]);
  m.jaw_weights.resize(nv);
  for (int i = 0; i < nv; ++i) m.jaw_weights[i] = double(jw[i]);
  for (int r = 0; r < 3; ++r) {
    m.hinge[r] = double(hinge[r]);
    m.axis[r] = double(hinge[3 + r]);
  }
  return m;
}

JointFitResult JointFit(const JointFaceModel& model, const std::vector<JointView>& views, const JointFitSettings& cfg) {
  if (views.empty()) Bad("no views");
  for (std::size_t v = 0; v < views.size(); ++v) {
    const JointView& jv = views[v];
    const std::string w = "view " + std::to_string(v) + ": ";
    if (jv.landmarks.size() < std::size_t(3 * model.num_vertices))
      Bad(w + std::to_string(jv.landmarks.size() / 3) + " landmarks for a face model of " +
          std::to_string(model.num_vertices) + " vertices");
    if (jv.shape.size() != model.num_shape || jv.expression.size() != model.num_expression)
      Bad(w + "init shape/expression sizes " + std::to_string(jv.shape.size()) + "/" + std::to_string(jv.expression.size()) +
          ", expected " + std::to_string(model.num_shape) + "/" + std::to_string(model.num_expression));
    if (!(std::isfinite(jv.scale) && jv.scale > 0)) Bad(w + "init scale must be a positive number");
    if (!(std::isfinite(jv.width) && std::isfinite(jv.height) && jv.width > 0 && jv.height > 0))
      Bad(w + "image size must be positive");
  }
  Fitter f(model, views, cfg);
  return f.Run(views);
}

}  // namespace cranio
