// Image file decoding (and PNG encoding for --overlay) for cranio-cli, the JNI binding and the examples
// (the library itself takes decoded buffers).
// Decoding is OpenCV's cv::imdecode with the Python runtime's flags (IMREAD_ANYCOLOR | IMREAD_ANYDEPTH:
// gray stays gray, 16-bit stays 16-bit, alpha is dropped without blending, palettes are expanded, EXIF
// orientation is applied), so both runtimes share one decoder library. What cranio adds, as
// sdk/cranio/image.py does: the size read from the file's header is checked against kMaxPixels before any
// pixel is decoded (a decompression bomb is refused; OpenCV's own limit, OPENCV_IO_MAX_IMAGE_PIXELS, is
// read once when libopencv_imgcodecs loads and cannot be lowered from here), a JPEG without an
// end-of-image marker after its last scan is refused as truncated, and errors name the file and problem.
#pragma once

#include <cstdint>
#include <optional>
#include <stdexcept>
#include <string>
#include <utility>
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

// `name` prefixes error messages ("photo.png: truncated or corrupt image data"). max_pixels: the
// header-time limit (the fuzz target lowers it to keep each run short).
DecodedImage DecodeImage(const uint8_t* data, std::size_t size, const std::string& name,
                         uint64_t max_pixels = kMaxPixels);
DecodedImage ReadImageFile(const std::string& path);

// (width, height) from the header of a PNG, JPEG, BMP, WebP, TIFF, PNM, GIF, Sun raster or JPEG 2000
// file without decoding (sdk/cranio/image.py header_size); nullopt when the format is not one of these or
// the header cannot be parsed. Values as the header states them (JPEG 2000 offsets can make them negative).
std::optional<std::pair<int64_t, int64_t>> HeaderSize(const uint8_t* data, std::size_t size);

// PNG file bytes (OpenCV's encoder, 8-bit RGB) of a tightly packed [height, width, 3] RGB8 image: the
// --overlay output. Throws std::runtime_error if encoding fails.
std::string EncodePngRGB8(const uint8_t* rgb, int width, int height);

}  // namespace cranio_io
