#include "image_io.h"
#include "input_file.h"

#include <png.h>
#include <setjmp.h>

#include <cerrno>
#include <cstdio>
#include <cstring>

// jpeglib.h needs FILE and size_t declared first.
#include <jpeglib.h>
#include <jerror.h>

namespace cranio_io {
namespace {

[[noreturn]] void Fail(const std::string& name, const std::string& why) { throw ImageReadError(name + ": " + why); }

// --- EXIF orientation (as OpenCV's ApplyExifOrientation) -------------------------------------------
void Orient(DecodedImage& img, int orientation) {
  if (orientation < 2 || orientation > 8) return;
  const int bpp = cranio::BytesPerPixel(img.format);
  const int W = img.width, H = img.height;
  const bool transpose = orientation >= 5;
  const int OW = transpose ? H : W, OH = transpose ? W : H;
  // After the optional transpose: flip horizontal (2, 6), both (3, 7), vertical (4, 8).
  const bool fx = orientation == 2 || orientation == 3 || orientation == 6 || orientation == 7;
  const bool fy = orientation == 3 || orientation == 4 || orientation == 7 || orientation == 8;
  std::vector<uint8_t> out(img.pixels.size());
  for (int oy = 0; oy < OH; ++oy)
    for (int ox = 0; ox < OW; ++ox) {
      int tx = fx ? OW - 1 - ox : ox, ty = fy ? OH - 1 - oy : oy;  // position in the transposed image
      int sx = transpose ? ty : tx, sy = transpose ? tx : ty;
      std::memcpy(&out[(std::size_t(oy) * OW + ox) * bpp], &img.pixels[(std::size_t(sy) * W + sx) * bpp], std::size_t(bpp));
    }
  img.pixels.swap(out);
  img.width = OW;
  img.height = OH;
}

// --- PNG ------------------------------------------------------------------------------------------
struct PngReader {
  const uint8_t* data;
  std::size_t size, pos;
  std::string error;
};

void PngRead(png_structp png, png_bytep out, png_size_t n) {
  auto* r = static_cast<PngReader*>(png_get_io_ptr(png));
  if (n > r->size - r->pos) {
    r->error = "truncated PNG (data ends early)";
    png_error(png, "truncated");
  }
  std::memcpy(out, r->data + r->pos, n);
  r->pos += n;
}

void PngError(png_structp png, png_const_charp msg) {
  auto* r = static_cast<PngReader*>(png_get_io_ptr(png));
  if (r && r->error.empty()) r->error = std::string("corrupt PNG (") + msg + ")";
  png_longjmp(png, 1);
}
void PngWarning(png_structp, png_const_charp) {}

DecodedImage DecodePng(const uint8_t* data, std::size_t size, const std::string& name) {
  PngReader reader{data, size, 0, {}};
  png_structp png = png_create_read_struct(PNG_LIBPNG_VER_STRING, &reader, PngError, PngWarning);
  if (!png) Fail(name, "out of memory");
  png_infop info = png_create_info_struct(png);
  if (!info) { png_destroy_read_struct(&png, nullptr, nullptr); Fail(name, "out of memory"); }
  DecodedImage img;
  std::vector<png_bytep> rows;
  // Nothing with a non-trivial destructor may be created between setjmp and a longjmp back to it.
  if (setjmp(png_jmpbuf(png))) {
    png_destroy_read_struct(&png, &info, nullptr);
    Fail(name, reader.error.empty() ? "corrupt PNG" : reader.error);
  }
  png_set_read_fn(png, &reader, PngRead);
  png_set_user_limits(png, 0x7fffffff, 0x7fffffff);
  png_set_chunk_malloc_max(png, 64u << 20);
  png_read_info(png, info);
  png_uint_32 w = 0, h = 0;
  int depth = 0, color = 0;
  png_get_IHDR(png, info, &w, &h, &depth, &color, nullptr, nullptr, nullptr);
  if (w == 0 || h == 0 || uint64_t(w) * h > kMaxPixels) {
    reader.error = w == 0 || h == 0 ? "image has no pixels" : std::to_string(w) + "x" + std::to_string(h) +
                                                                  " is more than " + std::to_string(kMaxPixels) + " pixels";
    png_error(png, "size");
  }
  if (color == PNG_COLOR_TYPE_PALETTE) png_set_palette_to_rgb(png);
  if (color == PNG_COLOR_TYPE_GRAY && depth < 8) png_set_expand_gray_1_2_4_to_8(png);
  if (color & PNG_COLOR_MASK_ALPHA) png_set_strip_alpha(png);  // no blending, as OpenCV
  if (depth == 16) png_set_swap(png);                          // host (little) endian samples
  png_set_interlace_handling(png);
  png_read_update_info(png, info);
  const int channels = png_get_channels(png, info);
  const int out_depth = png_get_bit_depth(png, info);
  if (channels == 1) img.format = out_depth == 16 ? cranio::PixelFormat::kGray16 : cranio::PixelFormat::kGray8;
  else img.format = out_depth == 16 ? cranio::PixelFormat::kRGB16 : cranio::PixelFormat::kRGB8;
  img.width = int(w);
  img.height = int(h);
  const std::size_t row_bytes = png_get_rowbytes(png, info);
  if (row_bytes != std::size_t(w) * std::size_t(cranio::BytesPerPixel(img.format))) {
    reader.error = "unsupported PNG layout";
    png_error(png, "layout");
  }
  img.pixels.resize(row_bytes * h);
  rows.resize(h);
  for (png_uint_32 y = 0; y < h; ++y) rows[y] = img.pixels.data() + row_bytes * y;
  png_read_image(png, rows.data());
  int orientation = 1;
#ifdef PNG_eXIf_SUPPORTED
  png_uint_32 exif_len = 0;
  png_bytep exif = nullptr;
  if (png_get_eXIf_1(png, info, &exif_len, &exif) && exif) orientation = ExifOrientation(exif, exif_len);
#endif
  png_destroy_read_struct(&png, &info, nullptr);
  Orient(img, orientation);
  return img;
}

// --- JPEG -----------------------------------------------------------------------------------------
struct JpegError {
  jpeg_error_mgr mgr;
  jmp_buf jump;
  char message[JMSG_LENGTH_MAX];
  bool truncated = false;
};

void JpegErrorExit(j_common_ptr cinfo) {
  auto* e = reinterpret_cast<JpegError*>(cinfo->err);
  (*cinfo->err->format_message)(cinfo, e->message);
  longjmp(e->jump, 1);
}
void JpegOutput(j_common_ptr) {}

// Warnings that the compressed data ran out (or hit a marker) mid-image are errors here: libjpeg would
// fill the rest with grey, so a 200-byte file declaring 39457x2304 decodes 90 Mpx of nothing (found by
// fuzz_image_decode; benchmarks/results/fuzz.md). Other warnings stay silent, as in OpenCV.
void JpegEmit(j_common_ptr cinfo, int level) {
  if (level == -1 && (cinfo->err->msg_code == JWRN_JPEG_EOF || cinfo->err->msg_code == JWRN_HIT_MARKER)) {
    auto* e = reinterpret_cast<JpegError*>(cinfo->err);
    std::snprintf(e->message, sizeof e->message, "truncated JPEG (the compressed data ends before the image does)");
    e->truncated = true;
    longjmp(e->jump, 1);
  }
}

// A complete JPEG has an EOI marker after its last start-of-scan (sdk/cranio/image.py _jpeg_truncated).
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

int JpegOrientation(j_decompress_ptr cinfo) {
  for (jpeg_saved_marker_ptr m = cinfo->marker_list; m; m = m->next)
    if (m->marker == JPEG_APP0 + 1 && m->data_length > 6 && std::memcmp(m->data, "Exif\0\0", 6) == 0)
      return ExifOrientation(m->data + 6, m->data_length - 6);
  return 1;
}

DecodedImage DecodeJpeg(const uint8_t* data, std::size_t size, const std::string& name) {
  if (JpegTruncated(data, size)) Fail(name, "truncated JPEG (no end-of-image marker after the last scan)");
  jpeg_decompress_struct cinfo;
  JpegError err;
  cinfo.err = jpeg_std_error(&err.mgr);
  err.mgr.error_exit = JpegErrorExit;
  err.mgr.output_message = JpegOutput;
  err.mgr.emit_message = JpegEmit;
  err.message[0] = 0;
  DecodedImage img;
  std::vector<uint8_t> cmyk;
  if (setjmp(err.jump)) {
    jpeg_destroy_decompress(&cinfo);
    Fail(name, err.truncated ? std::string(err.message) : std::string("corrupt JPEG (") + err.message + ")");
  }
  jpeg_create_decompress(&cinfo);
  jpeg_mem_src(&cinfo, data, static_cast<unsigned long>(size));
  jpeg_save_markers(&cinfo, JPEG_APP0 + 1, 0xFFFF);
  jpeg_read_header(&cinfo, TRUE);
  if (cinfo.image_width == 0 || cinfo.image_height == 0 || uint64_t(cinfo.image_width) * cinfo.image_height > kMaxPixels) {
    std::snprintf(err.message, sizeof err.message, "%ux%u is more than %llu pixels or empty", cinfo.image_width,
                  cinfo.image_height, (unsigned long long)kMaxPixels);
    jpeg_destroy_decompress(&cinfo);
    Fail(name, err.message);
  }
  const bool gray = cinfo.jpeg_color_space == JCS_GRAYSCALE;
  const bool is_cmyk = cinfo.jpeg_color_space == JCS_CMYK || cinfo.jpeg_color_space == JCS_YCCK;
  cinfo.out_color_space = gray ? JCS_GRAYSCALE : is_cmyk ? JCS_CMYK : JCS_RGB;
  jpeg_start_decompress(&cinfo);
  img.width = int(cinfo.output_width);
  img.height = int(cinfo.output_height);
  img.format = gray ? cranio::PixelFormat::kGray8 : cranio::PixelFormat::kRGB8;
  const std::size_t out_row = std::size_t(img.width) * (gray ? 1 : 3);
  img.pixels.resize(out_row * img.height);
  if (is_cmyk) cmyk.resize(std::size_t(img.width) * 4);
  while (cinfo.output_scanline < cinfo.output_height) {
    uint8_t* dst = &img.pixels[out_row * cinfo.output_scanline];
    JSAMPROW row = is_cmyk ? cmyk.data() : dst;
    jpeg_read_scanlines(&cinfo, &row, 1);
    if (is_cmyk)  // OpenCV's icvCvt_CMYK2BGR_8u_C4C3R (Adobe inverted CMYK)
      for (int x = 0; x < img.width; ++x) {
        int c = cmyk[4 * x], m = cmyk[4 * x + 1], y = cmyk[4 * x + 2], k = cmyk[4 * x + 3];
        dst[3 * x] = uint8_t(k - ((255 - c) * k >> 8));
        dst[3 * x + 1] = uint8_t(k - ((255 - m) * k >> 8));
        dst[3 * x + 2] = uint8_t(k - ((255 - y) * k >> 8));
      }
  }
  int orientation = JpegOrientation(&cinfo);
  jpeg_finish_decompress(&cinfo);
  jpeg_destroy_decompress(&cinfo);
  Orient(img, orientation);
  return img;
}

}  // namespace

int ExifOrientation(const uint8_t* t, std::size_t n) {
  if (n < 8) return 1;
  bool le;
  if (t[0] == 'I' && t[1] == 'I') le = true;
  else if (t[0] == 'M' && t[1] == 'M') le = false;
  else return 1;
  auto u16 = [&](std::size_t o) -> uint32_t { return le ? t[o] | t[o + 1] << 8 : t[o] << 8 | t[o + 1]; };
  auto u32 = [&](std::size_t o) -> uint32_t {
    return le ? uint32_t(t[o]) | uint32_t(t[o + 1]) << 8 | uint32_t(t[o + 2]) << 16 | uint32_t(t[o + 3]) << 24
              : uint32_t(t[o]) << 24 | uint32_t(t[o + 1]) << 16 | uint32_t(t[o + 2]) << 8 | uint32_t(t[o + 3]);
  };
  if (u16(2) != 42) return 1;
  std::size_t ifd = u32(4);
  if (ifd > n || n - ifd < 2) return 1;
  uint32_t count = u16(ifd);
  for (uint32_t i = 0; i < count; ++i) {
    std::size_t e = ifd + 2 + std::size_t(i) * 12;
    if (e > n || n - e < 12) return 1;
    if (u16(e) == 0x0112) {  // Orientation, SHORT
      uint32_t v = u16(e + 8);
      return v >= 1 && v <= 8 ? int(v) : 1;
    }
  }
  return 1;
}

DecodedImage DecodeImage(const uint8_t* data, std::size_t size, const std::string& name) {
  if (size == 0) Fail(name, "file is empty (0 bytes)");
  if (size >= 8 && std::memcmp(data, "\x89PNG\r\n\x1a\n", 8) == 0) return DecodePng(data, size, name);
  if (size >= 3 && data[0] == 0xFF && data[1] == 0xD8 && data[2] == 0xFF) return DecodeJpeg(data, size, name);
  bool known = (size >= 4 && (std::memcmp(data, "RIFF", 4) == 0 || std::memcmp(data, "II*\0", 4) == 0 ||
                              std::memcmp(data, "MM\0*", 4) == 0)) || (size >= 2 && std::memcmp(data, "BM", 2) == 0);
  if (size >= 4 && std::memcmp(data, "\x89PNG", 4) == 0) Fail(name, "truncated or corrupt image data");
  Fail(name, known ? "image format not supported by cranio-cli (PNG and JPEG only)"
                   : "not an image file (format not recognised)");
}

namespace {
void PngWrite(png_structp png, png_bytep data, png_size_t n) {
  static_cast<std::string*>(png_get_io_ptr(png))->append(reinterpret_cast<const char*>(data), n);
}
void PngFlush(png_structp) {}
void PngWriteError(png_structp png, png_const_charp) { png_longjmp(png, 1); }
}  // namespace

std::string EncodePngRGB8(const uint8_t* rgb, int width, int height) {
  if (width <= 0 || height <= 0) throw std::runtime_error("PNG encoding: image has no pixels");
  std::string out;
  png_structp png = png_create_write_struct(PNG_LIBPNG_VER_STRING, nullptr, PngWriteError, PngWarning);
  if (!png) throw std::runtime_error("PNG encoding failed (out of memory)");
  png_infop info = png_create_info_struct(png);
  if (!info) {
    png_destroy_write_struct(&png, nullptr);
    throw std::runtime_error("PNG encoding failed (out of memory)");
  }
  std::vector<png_bytep> rows(static_cast<std::size_t>(height));
  if (setjmp(png_jmpbuf(png))) {
    png_destroy_write_struct(&png, &info);
    throw std::runtime_error("PNG encoding failed");
  }
  png_set_write_fn(png, &out, PngWrite, PngFlush);
  png_set_IHDR(png, info, png_uint_32(width), png_uint_32(height), 8, PNG_COLOR_TYPE_RGB, PNG_INTERLACE_NONE,
               PNG_COMPRESSION_TYPE_DEFAULT, PNG_FILTER_TYPE_DEFAULT);
  for (int y = 0; y < height; ++y) rows[std::size_t(y)] = const_cast<png_bytep>(rgb + std::size_t(y) * std::size_t(width) * 3);
  png_set_rows(png, info, rows.data());
  png_write_png(png, info, PNG_TRANSFORM_IDENTITY, nullptr);
  png_destroy_write_struct(&png, &info);
  return out;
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
