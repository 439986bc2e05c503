// cranio-cli --overlay: the photo with each predicted skull projected through its fitted weak-perspective
// pose, drawn with OpenCV (core + imgproc) exactly as sdk/cranio/overlay.py render_overlay does.
// CLI-side only: libcranio does not link OpenCV.
#pragma once

#include <cstdint>
#include <string>
#include <vector>

#include "cranio/cranio.h"

namespace cranio_cli {

enum class OverlayMode { kFill, kWireframe };

// Skull vertices of a photo face projected into the image, float32 [V*3] (u, v, z): Face.skull_in_image(),
// computed in double as Pose.project does (p = scale * R(rotation) @ X + translation), then rounded to float32.
std::vector<float> SkullInImage(const cranio::Face& face);

// rgb: tightly packed [height, width, 3] RGB8. Returns a new image of the same size with the skulls drawn
// (fill: painter's-order shaded triangles blended at `alpha` plus a dark silhouette line; wireframe: edges),
// landmark dots and detection boxes, as render_overlay(image, faces, mode, alpha, draw_landmarks, draw_boxes).
std::vector<uint8_t> RenderOverlay(const uint8_t* rgb, int width, int height, const std::vector<cranio::Face>& faces,
                                   OverlayMode mode, double alpha = 0.65, bool draw_landmarks = true,
                                   bool draw_boxes = true);

}  // namespace cranio_cli
