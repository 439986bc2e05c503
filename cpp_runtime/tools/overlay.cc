// Port of sdk/cranio/overlay.py render_overlay. Every number that reaches an OpenCV call is computed in
// numpy's dtype and order (float32 where numpy works in float32, double where it widens), so the two
// runtimes hand OpenCV the same integer coordinates and colours.
#include "overlay.h"

#include <algorithm>
#include <cmath>
#include <map>
#include <numeric>
#include <stdexcept>

#include <opencv2/core.hpp>
#include <opencv2/imgproc.hpp>

namespace cranio_cli {
namespace {

// numpy's float -> int32 cast (round half to even first, as np.round does); values outside int32 become
// INT32_MIN as numpy's cast does on x86, instead of C++'s undefined behaviour.
int32_t RoundToInt32(float v) {
  float r = std::nearbyint(v);
  if (!(r >= -2147483648.0f && r < 2147483648.0f)) return INT32_MIN;
  return int32_t(r);
}

// face.py rotation_matrix: Rodrigues in float64.
void RotationMatrix(const std::array<float, 3>& rv, double R[3][3]) {
  const double r[3] = {rv[0], rv[1], rv[2]};
  const double theta = std::sqrt(r[0] * r[0] + r[1] * r[1] + r[2] * r[2]);
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) R[i][j] = i == j ? 1.0 : 0.0;
  if (theta < 1e-12) return;
  const double k[3] = {r[0] / theta, r[1] / theta, r[2] / theta};
  const double kx[3][3] = {{0, -k[2], k[1]}, {k[2], 0, -k[0]}, {-k[1], k[0], 0}};
  double kk[3][3];
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) kk[i][j] = kx[i][0] * kx[0][j] + kx[i][1] * kx[1][j] + kx[i][2] * kx[2][j];
  const double s = std::sin(theta), c = 1 - std::cos(theta);
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) R[i][j] = R[i][j] + s * kx[i][j] + c * kk[i][j];
}

// mesh.py PART_COLOURS (RGB 0..1); other parts get (0.9, 0.9, 0.9).
const std::map<std::string, std::array<double, 3>>& PartColours() {
  static const std::map<std::string, std::array<double, 3>> c = {{"cranium", {0.91, 0.87, 0.78}},
                                                                  {"mandible", {0.84, 0.78, 0.66}},
                                                                  {"upper_teeth", {1.0, 1.0, 0.94}},
                                                                  {"lower_teeth", {0.97, 0.97, 0.88}}};
  return c;
}

}  // namespace

std::vector<float> SkullInImage(const cranio::Face& face) {
  double R[3][3];
  RotationMatrix(face.face_params.rotation, R);
  const double scale = face.face_params.scale;
  const auto& t = face.face_params.translation;
  const std::vector<float>& v = face.skull.vertices;
  std::vector<float> p(v.size());
  for (std::size_t i = 0; i + 2 < v.size(); i += 3) {
    const double x = v[i], y = v[i + 1], z = v[i + 2];
    for (int r = 0; r < 3; ++r) p[i + r] = float(scale * (x * R[r][0] + y * R[r][1] + z * R[r][2]) + double(t[r]));
  }
  return p;
}

std::vector<uint8_t> RenderOverlay(const uint8_t* rgb, int width, int height, const std::vector<cranio::Face>& faces,
                                   OverlayMode mode, double alpha, bool draw_landmarks, bool draw_boxes) {
  if (!(alpha >= 0.0 && alpha <= 1.0)) throw std::invalid_argument("overlay alpha must be in [0, 1]");
  cv::Mat in(height, width, CV_8UC3, const_cast<uint8_t*>(rgb));
  cv::Mat out;
  cv::cvtColor(in, out, cv::COLOR_RGB2BGR);  // work in BGR for OpenCV drawing, as overlay.py
  const int h = height, w = width;
  const int thick = std::max(1, int(std::nearbyint(double(std::max(h, w)) / 800.0)));  // Python round()
  for (const cranio::Face& face : faces) {
    if (!face.skull.faces || !face.skull.parts) continue;
    const std::vector<float> p = SkullInImage(face);
    const std::vector<uint32_t>& tri = *face.skull.faces;
    const std::size_t F = tri.size() / 3;
    const std::vector<uint8_t>& parts = *face.skull.parts;
    const std::vector<std::string> names = face.skull.part_names ? *face.skull.part_names : std::vector<std::string>{};
    cv::Mat layer = out.clone();
    std::vector<std::vector<cv::Point>> tri_xy;  // fill mode: per triangle
    cv::Mat mask;                                  // fill mode: the skull's silhouette
    if (mode == OverlayMode::kFill) {
      std::vector<float> key(F), shade(F);
      std::vector<int> labels(F);
      int max_label = 0;
      tri_xy.assign(F, std::vector<cv::Point>(3));
      mask = cv::Mat::zeros(h, w, CV_8UC1);
      for (std::size_t f = 0; f < F; ++f) {
        const float* a = &p[std::size_t(tri[3 * f]) * 3];
        const float* b = &p[std::size_t(tri[3 * f + 1]) * 3];
        const float* c = &p[std::size_t(tri[3 * f + 2]) * 3];
        key[f] = -(((a[2] + b[2]) + c[2]) / 3.0f);  // -pts[:, :, 2].mean(axis=1), float32
        const float e1[3] = {b[0] - a[0], b[1] - a[1], b[2] - a[2]};
        const float e2[3] = {c[0] - a[0], c[1] - a[1], c[2] - a[2]};
        const float n0 = e1[1] * e2[2] - e1[2] * e2[1], n1 = e1[2] * e2[0] - e1[0] * e2[2],
                    n2 = e1[0] * e2[1] - e1[1] * e2[0];  // np.cross, float32
        const float norm = std::sqrt((n0 * n0 + n1 * n1) + n2 * n2);
        float s = std::fabs(n2) / std::max(norm, 1e-9f);
        shade[f] = 0.2f + 0.8f * std::pow(s, 1.5f);  // headlight; the power darkens grazing faces
        const float* v3[3] = {a, b, c};
        for (int k = 0; k < 3; ++k) tri_xy[f][k] = cv::Point(RoundToInt32(v3[k][0] * 16.0f), RoundToInt32(v3[k][1] * 16.0f));
        labels[f] = parts[tri[3 * f]];
        max_label = std::max(max_label, labels[f]);
      }
      std::vector<std::array<double, 3>> colours(std::max<std::size_t>(names.size(), std::size_t(max_label) + 1));
      for (std::size_t l = 0; l < colours.size(); ++l) {
        auto it = PartColours().find(l < names.size() ? names[l] : "");
        colours[l] = it != PartColours().end() ? it->second : std::array<double, 3>{0.9, 0.9, 0.9};
      }
      std::vector<std::size_t> order(F);
      std::iota(order.begin(), order.end(), 0);
      std::stable_sort(order.begin(), order.end(), [&](std::size_t x, std::size_t y) { return key[x] < key[y]; });  // far first
      for (std::size_t i : order) {
        const auto& col = colours[std::size_t(labels[i])];
        const double sh = shade[i];
        const double c0 = col[0] * sh * 255.0, c1 = col[1] * sh * 255.0, c2 = col[2] * sh * 255.0;
        cv::fillConvexPoly(layer, tri_xy[i], cv::Scalar(c2, c1, c0), cv::LINE_AA, 4);
        // triangle by triangle: one fillPoly over all of them fills even-odd (holes where triangles overlap)
        cv::fillConvexPoly(mask, tri_xy[i], cv::Scalar(255), cv::LINE_8, 4);
      }
    } else {
      std::vector<cv::Point> xy(p.size() / 3);
      for (std::size_t v = 0; v < xy.size(); ++v) xy[v] = cv::Point(RoundToInt32(p[3 * v] * 16.0f), RoundToInt32(p[3 * v + 1] * 16.0f));
      std::vector<std::pair<uint32_t, uint32_t>> edges;  // np.unique(np.sort(edges, axis=1), axis=0)
      edges.reserve(3 * F);
      for (std::size_t f = 0; f < F; ++f)
        for (int k = 0; k < 3; ++k) {
          uint32_t a = tri[3 * f + k], b = tri[3 * f + (k + 1) % 3];
          edges.emplace_back(std::min(a, b), std::max(a, b));
        }
      std::sort(edges.begin(), edges.end());
      edges.erase(std::unique(edges.begin(), edges.end()), edges.end());
      std::vector<std::vector<cv::Point>> polys;
      polys.reserve(edges.size());
      for (const auto& e : edges) polys.push_back({xy[e.first], xy[e.second]});
      cv::polylines(layer, polys, false, cv::Scalar(220, 230, 240), 1, cv::LINE_AA, 4);
    }
    cv::Mat blended;
    cv::addWeighted(layer, alpha, out, 1.0 - alpha, 0.0, blended);
    out = blended;
    if (mode == OverlayMode::kFill) {
      // a dark silhouette line keeps the skull legible over skin of a similar colour
      std::vector<std::vector<cv::Point>> contours;
      cv::findContours(mask, contours, cv::RETR_EXTERNAL, cv::CHAIN_APPROX_NONE);
      cv::drawContours(out, contours, -1, cv::Scalar(60, 50, 40), thick, cv::LINE_AA);
    }
    if (draw_landmarks && !face.landmarks.empty()) {
      for (std::size_t i = 0; i + 2 < face.landmarks.size(); i += 3)
        cv::circle(out, cv::Point(RoundToInt32(face.landmarks[i] * 4.0f), RoundToInt32(face.landmarks[i + 1] * 4.0f)),
                   4 * thick, cv::Scalar(60, 200, 60), -1, cv::LINE_AA, 2);
    }
    if (draw_boxes) {
      const auto& b = face.box;
      cv::rectangle(out, cv::Point(RoundToInt32(b[0] * 4.0f), RoundToInt32(b[1] * 4.0f)),
                    cv::Point(RoundToInt32(b[2] * 4.0f), RoundToInt32(b[3] * 4.0f)), cv::Scalar(40, 160, 255), thick,
                    cv::LINE_AA, 2);
    }
  }
  cv::Mat rgb_out;
  cv::cvtColor(out, rgb_out, cv::COLOR_BGR2RGB);
  return std::vector<uint8_t>(rgb_out.data, rgb_out.data + std::size_t(w) * std::size_t(h) * 3);
}

}  // namespace cranio_cli
