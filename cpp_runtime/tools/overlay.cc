// Port of sdk/cranio/overlay.py render_overlay and render_view. Every number that reaches an OpenCV call is
// computed in numpy's dtype and order (float32 where numpy works in float32, double where it widens), so the
// two runtimes hand OpenCV the same integer coordinates and colours; the z-buffer, shading and blending of
// the filled skull are the same float64 operations in the same order and the same integer arithmetic as
// overlay.py (compiled with -ffp-contract=off: no fused multiply-adds), so the pixels are equal.
#include "overlay.h"

#include <algorithm>
#include <cmath>
#include <limits>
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

// overlay.py _LIGHT (towards the light, camera frame), _AMBIENT, _DIFFUSE, _OUTLINE (RGB)
constexpr double kLight[3] = {-0.3, -0.45, -1.0};
constexpr double kAmbient = 0.3, kDiffuse = 0.7;
constexpr uint8_t kOutline[3] = {40, 50, 60};
// overlay.py _LANDMARK_RADIUS (quarter pixels per line thickness), _LANDMARK_ALPHA (of 255)
constexpr int kLandmarkRadius = 3, kLandmarkAlpha = 128;
// overlay.py _SD_RAMP_MM, _SD_COLOURS (uncertainty mode: blue -> yellow -> red)
constexpr double kSdRamp[2] = {1.0, 3.0};
constexpr double kSdColours[3][3] = {{0.23, 0.42, 0.85}, {0.98, 0.85, 0.30}, {0.86, 0.18, 0.15}};

// overlay.py _shaded_colours: RGB per triangle, its part's colour times ambient + diffuse * |cos| to the light.
std::vector<std::array<uint8_t, 3>> ShadedColours(const std::vector<float>& p, const std::vector<uint32_t>& tri,
                                                  const std::vector<uint8_t>& parts,
                                                  const std::vector<std::string>& names,
                                                  const std::vector<float>* sd = nullptr) {
  const std::size_t F = tri.size() / 3;
  int max_label = 0;
  for (std::size_t f = 0; f < F; ++f) max_label = std::max(max_label, int(parts[tri[3 * f]]));
  std::vector<std::array<double, 3>> table(std::max<std::size_t>(names.size(), std::size_t(max_label) + 1));
  for (std::size_t l = 0; l < table.size(); ++l) {
    auto it = PartColours().find(l < names.size() ? names[l] : "");
    table[l] = it != PartColours().end() ? it->second : std::array<double, 3>{0.9, 0.9, 0.9};
  }
  const double ln = std::sqrt((kLight[0] * kLight[0] + kLight[1] * kLight[1]) + kLight[2] * kLight[2]);
  const double l0 = kLight[0] / ln, l1 = kLight[1] / ln, l2 = kLight[2] / ln;
  std::vector<std::array<uint8_t, 3>> out(F);
  for (std::size_t f = 0; f < F; ++f) {
    const float* a = &p[std::size_t(tri[3 * f]) * 3];
    const float* b = &p[std::size_t(tri[3 * f + 1]) * 3];
    const float* c = &p[std::size_t(tri[3 * f + 2]) * 3];
    const double e1[3] = {double(b[0]) - double(a[0]), double(b[1]) - double(a[1]), double(b[2]) - double(a[2])};
    const double e2[3] = {double(c[0]) - double(a[0]), double(c[1]) - double(a[1]), double(c[2]) - double(a[2])};
    const double n0 = e1[1] * e2[2] - e1[2] * e2[1], n1 = e1[2] * e2[0] - e1[0] * e2[2],
                 n2 = e1[0] * e2[1] - e1[1] * e2[0];
    const double nl = (n0 * l0 + n1 * l1) + n2 * l2;
    const double nn = std::sqrt((n0 * n0 + n1 * n1) + n2 * n2);
    const double cosine = nn > 0.0 ? std::fabs(nl) / nn : 0.0;  // both sides lit: independent of the winding
    const double shade = kAmbient + kDiffuse * cosine;
    std::array<double, 3> col = table[parts[tri[3 * f]]];
    if (sd) {  // overlay.py _sd_colours: the ramp colour of the triangle's mean SD
      const double m = ((double((*sd)[tri[3 * f]]) + double((*sd)[tri[3 * f + 1]])) + double((*sd)[tri[3 * f + 2]])) / 3.0;
      const double u = std::min(std::max((m - kSdRamp[0]) / (kSdRamp[1] - kSdRamp[0]), 0.0), 1.0) * 2.0;
      for (int k = 0; k < 3; ++k)
        col[k] = u <= 1.0 ? kSdColours[0][k] + u * (kSdColours[1][k] - kSdColours[0][k])
                          : kSdColours[1][k] + (u - 1.0) * (kSdColours[2][k] - kSdColours[1][k]);
    }
    for (int k = 0; k < 3; ++k) {
      const double v = std::floor(col[k] * shade * 255.0 + 0.5);
      out[f][k] = uint8_t(std::min(255.0, std::max(0.0, v)));
    }
  }
  return out;
}

// overlay.py _window: inclusive pixel bounds of the pixel centres inside the finite points' box, clipped to
// the image; false when empty.
bool Window(const std::vector<float>& p, int h, int w, int win[4]) {
  double lo[2] = {std::numeric_limits<double>::infinity(), std::numeric_limits<double>::infinity()};
  double hi[2] = {-lo[0], -lo[1]};
  bool any = false;
  for (std::size_t i = 0; i + 2 < p.size(); i += 3) {
    const double x = p[i], y = p[i + 1], z = p[i + 2];
    if (!(std::isfinite(x) && std::isfinite(y) && std::isfinite(z))) continue;
    any = true;
    lo[0] = std::min(lo[0], x), hi[0] = std::max(hi[0], x), lo[1] = std::min(lo[1], y), hi[1] = std::max(hi[1], y);
  }
  if (!any) return false;
  const double x0 = std::max(std::ceil(lo[0] - 0.5), 0.0), x1 = std::min(std::floor(hi[0] - 0.5), double(w - 1));
  const double y0 = std::max(std::ceil(lo[1] - 0.5), 0.0), y1 = std::min(std::floor(hi[1] - 0.5), double(h - 1));
  if (!(x0 <= x1 && y0 <= y1)) return false;
  win[0] = int(x0), win[1] = int(y0), win[2] = int(x1), win[3] = int(y1);
  return true;
}

// overlay.py _draw_skull on a BGR image: z-buffer, shaded colours blended at alpha, silhouette line. The
// buffers cover the skull's window only, not the whole photo.
void DrawSkull(cv::Mat& bgr, const std::vector<float>& p, const cranio::Mesh& mesh, double alpha, int thick,
               bool by_sd = false) {
  int win[4];
  if (!Window(p, bgr.rows, bgr.cols, win)) return;
  const int h = win[3] - win[1] + 1, w = win[2] - win[0] + 1;
  const std::vector<int32_t> ids = Rasterize(p, *mesh.faces, bgr.rows, bgr.cols, win);
  std::vector<uint8_t> mask(ids.size());
  bool any = false;
  for (std::size_t i = 0; i < ids.size(); ++i) any |= (mask[i] = ids[i] >= 0) != 0;
  if (!any) return;
  const std::vector<std::string> names = mesh.part_names ? *mesh.part_names : std::vector<std::string>{};
  const auto colours = ShadedColours(p, *mesh.faces, *mesh.parts, names, by_sd ? mesh.sd_mm.get() : nullptr);
  const int a = int(std::nearbyint(alpha * 255));  // Python round(): half to even
  for (int y = 0; y < h; ++y) {
    uint8_t* row = bgr.ptr<uint8_t>(y + win[1]) + 3 * win[0];
    for (int x = 0; x < w; ++x) {
      const int32_t id = ids[std::size_t(y) * w + x];
      if (id < 0) continue;
      const auto& c = colours[std::size_t(id)];
      for (int k = 0; k < 3; ++k) {  // BGR pixel, RGB colour
        const int photo = row[3 * x + 2 - k];
        row[3 * x + 2 - k] = uint8_t((a * int(c[k]) + (255 - a) * photo + 127) / 255);
      }
    }
  }
  // overlay.py _outline: mask pixels within `thick` 4-neighbour steps of the outside (the window's border is
  // outside: the skull covers nothing beyond it)
  std::vector<uint8_t> inner = mask, next(mask.size());
  for (int it = 0; it < thick; ++it) {
    for (int y = 0; y < h; ++y)
      for (int x = 0; x < w; ++x) {
        const std::size_t i = std::size_t(y) * w + x;
        next[i] = inner[i] && y > 0 && inner[i - w] && y + 1 < h && inner[i + w] && x > 0 && inner[i - 1] &&
                  x + 1 < w && inner[i + 1];
      }
    inner.swap(next);
  }
  for (int y = 0; y < h; ++y) {
    uint8_t* row = bgr.ptr<uint8_t>(y + win[1]) + 3 * win[0];
    for (int x = 0; x < w; ++x) {
      const std::size_t i = std::size_t(y) * w + x;
      if (mask[i] && !inner[i])
        for (int k = 0; k < 3; ++k) row[3 * x + 2 - k] = kOutline[k];
    }
  }
}

}  // namespace

std::vector<int32_t> Rasterize(const std::vector<float>& points, const std::vector<uint32_t>& tri, int height,
                               int width, const int* window) {
  const int wx0 = window ? window[0] : 0, wy0 = window ? window[1] : 0;
  const int wx1 = window ? window[2] : width - 1, wy1 = window ? window[3] : height - 1;
  width = std::max(0, wx1 - wx0 + 1), height = std::max(0, wy1 - wy0 + 1);  // from here on: the window's size
  std::vector<int32_t> ids(std::size_t(height) * std::size_t(width), -1);
  std::vector<double> zbuf(ids.size(), std::numeric_limits<double>::infinity());
  const std::size_t F = tri.size() / 3;
  for (std::size_t f = 0; f < F; ++f) {
    double v[3][3];
    bool finite = true;
    for (int k = 0; k < 3; ++k)
      for (int d = 0; d < 3; ++d) {
        v[k][d] = double(points[std::size_t(tri[3 * f + k]) * 3 + d]);
        finite &= std::isfinite(v[k][d]);
      }
    const double ax = v[0][0], ay = v[0][1], az = v[0][2], bx = v[1][0], by = v[1][1], bz = v[1][2];
    const double cx = v[2][0], cy = v[2][1], cz = v[2][2];
    const double area = (bx - ax) * (cy - ay) - (by - ay) * (cx - ax);
    if (!finite || area == 0.0) continue;
    const double x0 = std::max(std::ceil(std::min(std::min(ax, bx), cx) - 0.5), double(wx0));
    const double x1 = std::min(std::floor(std::max(std::max(ax, bx), cx) - 0.5), double(wx1));
    const double y0 = std::max(std::ceil(std::min(std::min(ay, by), cy) - 0.5), double(wy0));
    const double y1 = std::min(std::floor(std::max(std::max(ay, by), cy) - 0.5), double(wy1));
    if (!(x0 <= x1 && y0 <= y1)) continue;
    for (int y = int(y0); y <= int(y1); ++y) {
      const double py = double(y) + 0.5;
      for (int x = int(x0); x <= int(x1); ++x) {
        const double px = double(x) + 0.5;
        const double w0 = ((cx - bx) * (py - by) - (cy - by) * (px - bx)) / area;
        const double w1 = ((ax - cx) * (py - cy) - (ay - cy) * (px - cx)) / area;
        const double w2 = ((bx - ax) * (py - ay) - (by - ay) * (px - ax)) / area;
        if (!(w0 >= 0.0 && w1 >= 0.0 && w2 >= 0.0)) continue;
        const double z = (w0 * az + w1 * bz) + w2 * cz;
        const std::size_t i = std::size_t(y - wy0) * std::size_t(width) + std::size_t(x - wx0);
        if (z < zbuf[i]) {  // strict: on equal depth the lower triangle index stays (overlay.py's lexsort)
          zbuf[i] = z;
          ids[i] = int32_t(f);
        }
      }
    }
  }
  return ids;
}

std::vector<uint8_t> RenderView(const cranio::Mesh& mesh, const std::string& view, int size) {
  if (view != "front" && view != "side") throw std::invalid_argument("view must be front or side, got " + view);
  if (size < 16 || size > 8192) throw std::invalid_argument("view size must be in [16, 8192]");
  cv::Mat img(size, size, CV_8UC3, cv::Scalar(255, 255, 255));
  const std::vector<float>& v = mesh.vertices;
  const std::size_t V = v.size() / 3;
  if (V > 0 && mesh.faces && mesh.parts) {
    std::vector<double> u(V), vv(V), z(V);
    for (std::size_t i = 0; i < V; ++i) {  // head frame -> image u right, v down, depth away from the viewer
      const double x = v[3 * i], y = v[3 * i + 1], zz = v[3 * i + 2];
      if (view == "front") {
        u[i] = x, vv[i] = -y, z[i] = -zz;
      } else {
        u[i] = -zz, vv[i] = -y, z[i] = -x;
      }
    }
    const auto [umin, umax] = std::minmax_element(u.begin(), u.end());
    const auto [vmin, vmax] = std::minmax_element(vv.begin(), vv.end());
    const double extent = std::max(*umax - *umin, *vmax - *vmin);
    const double scale = extent > 0 ? (0.9 * size) / extent : 1.0;
    const double half = 0.5 * size, uc = 0.5 * (*umin + *umax), vc = 0.5 * (*vmin + *vmax);
    std::vector<float> pts(3 * V);
    for (std::size_t i = 0; i < V; ++i) {
      pts[3 * i] = float((u[i] - uc) * scale + half);
      pts[3 * i + 1] = float((vv[i] - vc) * scale + half);
      pts[3 * i + 2] = float(z[i] * scale);
    }
    const int thick = std::max(1, int(std::nearbyint(double(size) / 800.0)));
    DrawSkull(img, pts, mesh, 1.0, thick);
  }
  cv::Mat rgb;
  cv::cvtColor(img, rgb, cv::COLOR_BGR2RGB);
  return std::vector<uint8_t>(rgb.data, rgb.data + std::size_t(size) * std::size_t(size) * 3);
}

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

cranio::Mesh SkullInHeadFrame(const cranio::Face& face) {
  if (!face.from_scan) return face.skull;
  double R[3][3];
  RotationMatrix(face.face_params.rotation, R);
  const double s = face.face_params.scale;
  const auto& t = face.face_params.translation;
  cranio::Mesh head = face.skull;  // topology shared, vertices replaced
  std::vector<float>& v = head.vertices;
  for (std::size_t i = 0; i + 2 < v.size(); i += 3) {
    const double d0 = double(v[i]) - double(t[0]), d1 = double(v[i + 1]) - double(t[1]),
                 d2 = double(v[i + 2]) - double(t[2]);
    for (int j = 0; j < 3; ++j) v[i + j] = float(((d0 * R[0][j] + d1 * R[1][j]) + d2 * R[2][j]) / s);
  }
  return head;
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
    if (mode != OverlayMode::kWireframe) {  // uncertainty: filled, coloured by the SD (part colours without one)
      DrawSkull(out, p, face.skull, alpha, thick, mode == OverlayMode::kUncertainty);
    } else {
      cv::Mat layer = out.clone();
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
      cv::Mat blended;
      cv::addWeighted(layer, alpha, out, 1.0 - alpha, 0.0, blended);
      out = blended;
    }
    if (draw_landmarks && !face.landmarks.empty()) {  // small half-transparent dots, the bone visible under them
      cv::Mat layer = out.clone();
      for (std::size_t i = 0; i + 2 < face.landmarks.size(); i += 3)
        cv::circle(layer, cv::Point(RoundToInt32(face.landmarks[i] * 4.0f), RoundToInt32(face.landmarks[i + 1] * 4.0f)),
                   kLandmarkRadius * thick, cv::Scalar(60, 200, 60), -1, cv::LINE_AA, 2);
      for (int y = 0; y < out.rows; ++y) {  // overlay.py's integer blend where the dots changed a pixel
        uint8_t* o = out.ptr<uint8_t>(y);
        const uint8_t* l = layer.ptr<uint8_t>(y);
        for (int x = 0; x < out.cols; ++x, o += 3, l += 3)
          if (o[0] != l[0] || o[1] != l[1] || o[2] != l[2])
            for (int k = 0; k < 3; ++k)
              o[k] = uint8_t((kLandmarkAlpha * int(l[k]) + (255 - kLandmarkAlpha) * int(o[k]) + 127) / 255);
      }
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
