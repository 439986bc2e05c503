// cranio-cli --overlay: the photo with each predicted skull projected through its fitted weak-perspective
// pose, drawn exactly as sdk/cranio/overlay.py render_overlay does (the skull by our own z-buffer, landmarks
// and boxes with OpenCV core + imgproc).
// CLI-side only: libcranio does not link OpenCV.
#pragma once

#include <cstdint>
#include <string>
#include <vector>

#include "cranio/cranio.h"

namespace cranio_cli {

enum class OverlayMode { kFill, kWireframe, kUncertainty };  // uncertainty: filled, coloured by skull.sd_mm

// Skull vertices of a photo face projected into the image, float32 [V*3] (u, v, z): Face.skull_in_image(),
// computed in double as Pose.project does (p = scale * R(rotation) @ X + translation), then rounded to float32.
std::vector<float> SkullInImage(const cranio::Face& face);

// overlay.py skull_in_head_frame: the face's skull in the head frame (mm). Photos: face.skull; scans (skull in
// the scan's frame, p = scale * R @ X + translation): X = R^T (p - translation) / scale, per coordinate in double.
cranio::Mesh SkullInHeadFrame(const cranio::Face& face);

// overlay.py rasterize: index of the nearest triangle at each pixel centre, [height*width] (-1: none), or of
// the window {x0, y0, x1, y1} (inclusive) only. points: float32 [V*3] (u, v px, depth; smaller = nearer); a
// sequential z-buffer with a strict < test.
std::vector<int32_t> Rasterize(const std::vector<float>& points, const std::vector<uint32_t>& tri, int height,
                               int width, const int* window = nullptr);

// rgb: tightly packed [height, width, 3] RGB8. Returns a new image of the same size with the skulls drawn
// (fill: z-buffered, flat Lambert-shaded, part-tinted skull blended at `alpha`, with a dark silhouette line;
// wireframe: edges), landmark dots and detection boxes, as render_overlay(image, faces, mode, alpha,
// draw_landmarks, draw_boxes).
std::vector<uint8_t> RenderOverlay(const uint8_t* rgb, int width, int height, const std::vector<cranio::Face>& faces,
                                   OverlayMode mode, double alpha = 0.65, bool draw_landmarks = true,
                                   bool draw_boxes = true);

// overlay.py render_view: the skull alone, orthographic, view "front" or "side" (the subject's left), filling
// 90 % of a size x size RGB8 image (white background), shaded and outlined as the overlay, opaque.
std::vector<uint8_t> RenderView(const cranio::Mesh& mesh, const std::string& view, int size = 512);

}  // namespace cranio_cli
