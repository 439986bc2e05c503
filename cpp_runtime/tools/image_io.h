// Image file decoding (and PNG encoding for --overlay) for cranio-cli and the examples (the library itself
// takes decoded buffers).
// PNG (libpng) and JPEG (libjpeg-turbo), decoded the way the Python runtime's OpenCV call
// (IMREAD_ANYCOLOR | IMREAD_ANYDEPTH) does: gray stays gray, 16-bit stays 16-bit, alpha is stripped
// without blending, palettes are expanded, EXIF orientation is applied. Bounded memory: the header's
// size is checked against kMaxPixels before any pixel is decoded.
#pragma once

#include <cstdint>
#include <stdexcept>
#include <string>
#include <vector>

#include "cranio/cranio.h"

namespace cranio_io {

constexpr uint64_t kMaxPixels = uint64_t(1) << 28;  // as sdk/cranio/image.py MAX_PIXELS

struct DecodedImage {
  int width = 0, height = 0;
  cranio::PixelFormat format = cranio::PixelFormat::kRGB8;  // kGray8, kGray16, kRGB8 or kRGB16
  std::vector<uint8_t> pixels;                              // tightly packed rows (16-bit: host-endian)
  cranio::ImageView View() const { return {pixels.data(), width, height, 0, format}; }
};

class ImageReadError : public std::runtime_error {
 public:
  using std::runtime_error::runtime_error;
};

// `name` prefixes error messages ("photo.png: truncated PNG ...").
DecodedImage DecodeImage(const uint8_t* data, std::size_t size, const std::string& name);
DecodedImage ReadImageFile(const std::string& path);

// PNG file bytes (8-bit RGB, libpng defaults) of a tightly packed [height, width, 3] RGB8 image: the
// --overlay output. Throws std::runtime_error if libpng fails.
std::string EncodePngRGB8(const uint8_t* rgb, int width, int height);

// EXIF orientation tag (1..8) from a TIFF-structured EXIF block ("II*\0..." / "MM\0*..."); 1 if absent.
int ExifOrientation(const uint8_t* tiff, std::size_t size);

}  // namespace cranio_io
