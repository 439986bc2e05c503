#include "image_io.h"
#include "input_file.h"

#include <cstring>
#include <mutex>

#include <opencv2/core.hpp>
#include <opencv2/core/utils/logger.hpp>
#include <opencv2/imgproc.hpp>
#include <opencv2/imgcodecs.hpp>

namespace cranio_io {
namespace {

[[noreturn]] void Fail(const std::string& name, const std::string& why) { throw ImageReadError(name + ": " + why); }

uint32_t Be32(const uint8_t* p) { return uint32_t(p[0]) << 24 | uint32_t(p[1]) << 16 | uint32_t(p[2]) << 8 | p[3]; }
uint32_t Le32(const uint8_t* p) { return uint32_t(p[3]) << 24 | uint32_t(p[2]) << 16 | uint32_t(p[1]) << 8 | p[0]; }
uint32_t Be16(const uint8_t* p) { return uint32_t(p[0]) << 8 | p[1]; }
uint32_t Le16(const uint8_t* p) { return uint32_t(p[1]) << 8 | p[0]; }
uint32_t Le24(const uint8_t* p) { return uint32_t(p[2]) << 16 | uint32_t(p[1]) << 8 | p[0]; }

using Size = std::optional<std::pair<int64_t, int64_t>>;

Size JpegSize(const uint8_t* d, std::size_t n) {
  std::size_t i = 2;
  while (i + 4 <= n) {
    if (d[i] != 0xFF) return std::nullopt;
    const uint8_t m = d[i + 1];
    if (m == 0xFF) { ++i; continue; }  // fill byte
    if (m == 0x01 || m == 0xD8 || (m >= 0xD0 && m <= 0xD7)) { i += 2; continue; }
    const uint32_t seg = Be16(d + i + 2);
    if (m >= 0xC0 && m <= 0xCF && m != 0xC4 && m != 0xC8 && m != 0xCC) {  // start of frame
      if (i + 9 > n) return std::nullopt;
      return std::make_pair(int64_t(Be16(d + i + 7)), int64_t(Be16(d + i + 5)));
    }
    if (m == 0xDA || seg < 2) return std::nullopt;
    i += 2 + seg;
  }
  return std::nullopt;
}

Size TiffSize(const uint8_t* d, std::size_t n) {
  const bool le = d[0] == 'I';
  auto u16 = [&](std::size_t o) { return le ? Le16(d + o) : Be16(d + o); };
  auto u32 = [&](std::size_t o) { return le ? Le32(d + o) : Be32(d + o); };
  if (n < 8) return std::nullopt;
  const std::size_t off = u32(4);
  if (off > n || n - off < 2) return std::nullopt;
  const uint32_t count = std::min<uint32_t>(u16(off), 4096);
  int64_t dims[2] = {-1, -1};
  for (uint32_t k = 0; k < count; ++k) {
    const std::size_t e = off + 2 + 12 * std::size_t(k);
    if (e > n || n - e < 12) return std::nullopt;
    const uint32_t tag = u16(e), typ = u16(e + 2);
    if (tag == 256 || tag == 257) dims[tag - 256] = typ == 3 ? u16(e + 8) : u32(e + 8);
  }
  if (dims[0] < 0 || dims[1] < 0) return std::nullopt;
  return std::make_pair(dims[0], dims[1]);
}

Size PnmSize(const uint8_t* d, std::size_t n) {
  const std::size_t head = std::min<std::size_t>(n, 1024);
  int64_t tokens[2];
  int found = 0;
  std::size_t i = 2;
  auto space = [](uint8_t c) { return c == ' ' || (c >= '\t' && c <= '\r'); };
  while (found < 2 && i < head) {
    if (d[i] == '#') {
      const void* nl = std::memchr(d + i, '\n', head - i);
      i = nl ? std::size_t(static_cast<const uint8_t*>(nl) - d) + 1 : head;
    } else if (space(d[i])) {
      ++i;
    } else {
      std::size_t j = i;
      int64_t v = 0;
      while (j < head && d[j] >= '0' && d[j] <= '9') {
        v = v > (int64_t(1) << 40) ? v : v * 10 + (d[j] - '0');  // saturates far above any limit
        ++j;
      }
      if (j == i) return std::nullopt;
      tokens[found++] = v;
      i = j;
    }
  }
  if (found < 2) return std::nullopt;
  return std::make_pair(tokens[0], tokens[1]);
}

// A complete JPEG has an EOI marker after its last start-of-scan (sdk/cranio/image.py _jpeg_truncated):
// some libjpeg builds return a grey-filled partial image for a cut-off JPEG with only a warning.
bool JpegTruncated(const uint8_t* d, std::size_t n) {
  if (n < 4) return true;
  std::size_t sos = n;  // last FF DA
  for (std::size_t i = n - 1; i-- > 0;)
    if (d[i] == 0xFF && d[i + 1] == 0xDA) { sos = i; break; }
  if (sos == n) return true;
  for (std::size_t i = sos + 2; i + 1 < n; ++i)
    if (d[i] == 0xFF && d[i + 1] == 0xD9) return false;
  return true;
}

// OpenCV logs header and decoder failures to stderr beside cranio's own message; keep its log quiet.
void QuietOpenCv() {
  static std::once_flag once;
  std::call_once(once, [] { cv::utils::logging::setLogLevel(cv::utils::logging::LOG_LEVEL_SILENT); });
}

}  // namespace

std::optional<std::pair<int64_t, int64_t>> HeaderSize(const uint8_t* d, std::size_t n) {
  if (n >= 24 && std::memcmp(d, "\x89PNG\r\n\x1a\n", 8) == 0 && std::memcmp(d + 12, "IHDR", 4) == 0)
    return std::make_pair(int64_t(Be32(d + 16)), int64_t(Be32(d + 20)));
  if (n >= 2 && d[0] == 0xFF && d[1] == 0xD8) return JpegSize(d, n);
  if (n >= 26 && d[0] == 'B' && d[1] == 'M') {
    if (Le32(d + 14) >= 40) {
      const int64_t w = int32_t(Le32(d + 18)), h = int32_t(Le32(d + 22));
      return std::make_pair(w < 0 ? -w : w, h < 0 ? -h : h);
    }
    return std::make_pair(int64_t(Le16(d + 18)), int64_t(Le16(d + 20)));
  }
  if (n >= 16 && std::memcmp(d, "RIFF", 4) == 0 && std::memcmp(d + 8, "WEBP", 4) == 0) {
    if (std::memcmp(d + 12, "VP8X", 4) == 0 && n >= 30)
      return std::make_pair(1 + int64_t(Le24(d + 24)), 1 + int64_t(Le24(d + 27)));
    if (std::memcmp(d + 12, "VP8L", 4) == 0 && n >= 25) {
      const uint32_t b = Le32(d + 21);
      return std::make_pair(1 + int64_t(b & 0x3FFF), 1 + int64_t((b >> 14) & 0x3FFF));
    }
    if (std::memcmp(d + 12, "VP8 ", 4) == 0 && n >= 30)
      return std::make_pair(int64_t(Le16(d + 26) & 0x3FFF), int64_t(Le16(d + 28) & 0x3FFF));
    return std::nullopt;
  }
  if (n >= 4 && (std::memcmp(d, "II*\0", 4) == 0 || std::memcmp(d, "MM\0*", 4) == 0)) return TiffSize(d, n);
  if (n > 2 && d[0] == 'P' && d[1] >= '1' && d[1] <= '6') return PnmSize(d, n);
  if (n >= 10 && (std::memcmp(d, "GIF87a", 6) == 0 || std::memcmp(d, "GIF89a", 6) == 0))
    return std::make_pair(int64_t(Le16(d + 6)), int64_t(Le16(d + 8)));
  if (n >= 12 && std::memcmp(d, "\x59\xa6\x6a\x95", 4) == 0)
    return std::make_pair(int64_t(Be32(d + 4)), int64_t(Be32(d + 8)));
  const bool codestream = n >= 4 && std::memcmp(d, "\xff\x4f\xff\x51", 4) == 0;
  if ((n >= 8 && std::memcmp(d + 4, "jP  ", 4) == 0) || codestream) {
    for (std::size_t i = 0; i + 4 <= n; ++i)
      if (std::memcmp(d + i, "ihdr", 4) == 0) {
        if (i + 12 > n) return std::nullopt;
        return std::make_pair(int64_t(Be32(d + i + 8)), int64_t(Be32(d + i + 4)));
      }
    if (codestream && n >= 24)  // raw codestream: SIZ marker segment
      return std::make_pair(int64_t(Be32(d + 8)) - Be32(d + 16), int64_t(Be32(d + 12)) - Be32(d + 20));
  }
  return std::nullopt;
}

DecodedImage DecodeImage(const uint8_t* data, std::size_t size, const std::string& name, uint64_t max_pixels) {
  if (size == 0) Fail(name, "file is empty (0 bytes)");
  const bool is_jpeg = size >= 3 && data[0] == 0xFF && data[1] == 0xD8 && data[2] == 0xFF;
  if (is_jpeg && JpegTruncated(data, size)) Fail(name, "truncated JPEG (no end-of-image marker after the last scan)");
  const bool known = (size >= 4 && (std::memcmp(data, "\x89PNG", 4) == 0 || std::memcmp(data, "RIFF", 4) == 0 ||
                                    std::memcmp(data, "II*\0", 4) == 0 || std::memcmp(data, "MM\0*", 4) == 0)) ||
                     is_jpeg || (size >= 2 && std::memcmp(data, "BM", 2) == 0);
  const auto dims = HeaderSize(data, size);
  // Refused before a single pixel is decoded. Python leaves formats without a header parser to OpenCV's
  // own limit; here that limit is OpenCV's default (2^30 pixels), so those formats are not decoded at all.
  if (!dims) {
    const bool other = (size >= 2 && (std::memcmp(data, "#?", 2) == 0 || std::memcmp(data, "P7", 2) == 0 ||
                                      std::memcmp(data, "Pf", 2) == 0 || std::memcmp(data, "PF", 2) == 0)) ||
                       (size >= 4 && std::memcmp(data, "\x76\x2f\x31\x01", 4) == 0);  // HDR, PAM, PFM, EXR
    Fail(name, other ? "image format not supported by cranio-cli (its size cannot be checked before decoding; use "
                       "PNG, JPEG, BMP, WebP, TIFF, PNM, Sun raster or JPEG 2000)"
               : known ? "truncated or corrupt image data" : "not an image file (format not recognised)");
  }
  // cv::imdecode hands a buffer to the first decoder whose signature matches, and Debian's OpenCV lists its
  // DICOM reader (GDCM, which a hostile length field drives out of memory) before JPEG 2000 and GIF: such a
  // file that also carries DICOM's "DICM" at byte 128 would not reach the decoder its header names.
  const bool late_decoder = std::memcmp(data, "GIF8", std::min<std::size_t>(size, 4)) == 0 ||
                            (size >= 4 && std::memcmp(data, "\xff\x4f\xff\x51", 4) == 0) ||
                            (size >= 8 && std::memcmp(data + 4, "jP  ", 4) == 0);
  if (late_decoder && size >= 132 && std::memcmp(data + 128, "DICM", 4) == 0)
    Fail(name, "not decoded: the file also carries a DICOM signature (\"DICM\" at byte 128), which OpenCV "
               "would hand to its DICOM reader instead of the decoder its header names");
  if (__int128(dims->first) * dims->second > __int128(max_pixels))
    Fail(name, std::to_string(dims->first) + "x" + std::to_string(dims->second) + " is more than " +
                   std::to_string(max_pixels) + " pixels");
  QuietOpenCv();
  cv::Mat img;
  try {
    const cv::Mat buf(1, int(size), CV_8U, const_cast<uint8_t*>(data));
    img = cv::imdecode(buf, cv::IMREAD_ANYCOLOR | cv::IMREAD_ANYDEPTH);
  } catch (const cv::Exception& e) {
    std::string msg = e.what();
    while (!msg.empty() && (msg.back() == '\n' || msg.back() == ' ')) msg.pop_back();
    const std::size_t nl = msg.rfind('\n');
    Fail(name, "cannot decode image (" + (nl == std::string::npos ? msg : msg.substr(nl + 1)) + ")");
  }
  if (img.empty()) Fail(name, known ? "truncated or corrupt image data" : "not an image file (format not recognised)");
  if (uint64_t(img.cols) * uint64_t(img.rows) > max_pixels)
    Fail(name, std::to_string(img.cols) + "x" + std::to_string(img.rows) + " is more than " +
                   std::to_string(max_pixels) + " pixels");
  const int depth = img.depth(), cn = img.channels();
  if (depth != CV_8U && depth != CV_16U)
    Fail(name, "decoded sample type " + std::string(depth == CV_32F ? "float32" : depth == CV_64F ? "float64" : "other") +
                   " not supported (8- or 16-bit images only)");
  if (cn != 1 && cn != 3 && cn != 4) Fail(name, std::to_string(cn) + " channels not supported");
  DecodedImage out;
  out.width = img.cols;
  out.height = img.rows;
  const bool wide = depth == CV_16U;
  out.format = cn == 1 ? (wide ? cranio::PixelFormat::kGray16 : cranio::PixelFormat::kGray8)
                       : (wide ? cranio::PixelFormat::kRGB16 : cranio::PixelFormat::kRGB8);
  // OpenCV hands out BGR(A); the contract's rules are applied to RGB samples (alpha dropped, no blending).
  cv::Mat packed(img.rows, img.cols, CV_MAKETYPE(depth, cn == 1 ? 1 : 3));
  if (cn == 1) img.copyTo(packed);
  else cv::cvtColor(img, packed, cn == 4 ? cv::COLOR_BGRA2RGB : cv::COLOR_BGR2RGB);
  out.pixels.assign(packed.datastart, packed.dataend);
  return out;
}

std::string EncodePngRGB8(const uint8_t* rgb, int width, int height) {
  if (width <= 0 || height <= 0) throw std::runtime_error("PNG encoding: image has no pixels");
  QuietOpenCv();
  cv::Mat bgr;
  cv::cvtColor(cv::Mat(height, width, CV_8UC3, const_cast<uint8_t*>(rgb)), bgr, cv::COLOR_RGB2BGR);
  std::vector<uint8_t> out;
  try {
    if (!cv::imencode(".png", bgr, out)) throw std::runtime_error("PNG encoding failed");
  } catch (const cv::Exception& e) {
    throw std::runtime_error(std::string("PNG encoding failed (") + e.what() + ")");
  }
  return std::string(out.begin(), out.end());
}

DecodedImage ReadImageFile(const std::string& path) {
  std::vector<uint8_t> data;
  try {
    data = ReadInputFile(path);
  } catch (const InputFileError& e) {
    throw ImageReadError(e.what());
  }
  return DecodeImage(data.data(), data.size(), path);
}

}  // namespace cranio_io
