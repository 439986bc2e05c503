// cranio-cli's decoders: PNG variants decode as OpenCV's ANYCOLOR|ANYDEPTH does; broken files fail clearly.
#include <gtest/gtest.h>
#include <png.h>

#include <cstring>

#include "image_io.h"

namespace {

void WriteFn(png_structp png, png_bytep data, png_size_t n) {
  auto* out = static_cast<std::vector<uint8_t>*>(png_get_io_ptr(png));
  out->insert(out->end(), data, data + n);
}
void FlushFn(png_structp) {}

// Encodes rows of raw samples (16-bit samples given big-endian, as PNG stores them).
std::vector<uint8_t> EncodePng(int w, int h, int color_type, int depth, const std::vector<uint8_t>& raw,
                               const std::vector<png_color>& palette = {}) {
  std::vector<uint8_t> out;
  png_structp png = png_create_write_struct(PNG_LIBPNG_VER_STRING, nullptr, nullptr, nullptr);
  png_infop info = png_create_info_struct(png);
  if (setjmp(png_jmpbuf(png))) {
    png_destroy_write_struct(&png, &info);
    return {};
  }
  png_set_write_fn(png, &out, WriteFn, FlushFn);
  png_set_IHDR(png, info, png_uint_32(w), png_uint_32(h), depth, color_type, PNG_INTERLACE_NONE,
               PNG_COMPRESSION_TYPE_DEFAULT, PNG_FILTER_TYPE_DEFAULT);
  if (!palette.empty()) png_set_PLTE(png, info, palette.data(), int(palette.size()));
  png_write_info(png, info);
  std::size_t row = raw.size() / std::size_t(h);
  for (int y = 0; y < h; ++y) png_write_row(png, raw.data() + row * y);
  png_write_end(png, info);
  png_destroy_write_struct(&png, &info);
  return out;
}

std::string DecodeError(const std::vector<uint8_t>& d) {
  try {
    cranio_io::DecodeImage(d.data(), d.size(), "img");
    return "";
  } catch (const cranio_io::ImageReadError& e) {
    return e.what();
  }
}

}  // namespace

TEST(ImageIo, PngVariants) {
  {
    std::vector<uint8_t> raw = {1, 2, 3, 4, 5, 6};
    auto d = EncodePng(2, 1, PNG_COLOR_TYPE_RGB, 8, raw);
    auto img = cranio_io::DecodeImage(d.data(), d.size(), "rgb");
    EXPECT_EQ(img.format, cranio::PixelFormat::kRGB8);
    EXPECT_EQ(img.pixels, raw);
  }
  {
    std::vector<uint8_t> raw = {1, 2, 3, 200, 5, 6, 7, 0};
    auto d = EncodePng(2, 1, PNG_COLOR_TYPE_RGBA, 8, raw);
    auto img = cranio_io::DecodeImage(d.data(), d.size(), "rgba");
    EXPECT_EQ(img.format, cranio::PixelFormat::kRGB8);  // alpha stripped, no blending
    EXPECT_EQ(img.pixels, (std::vector<uint8_t>{1, 2, 3, 5, 6, 7}));
  }
  {
    std::vector<uint8_t> raw = {0x12, 0x34, 0xAB, 0xCD};  // two 16-bit gray samples, big-endian
    auto d = EncodePng(2, 1, PNG_COLOR_TYPE_GRAY, 16, raw);
    auto img = cranio_io::DecodeImage(d.data(), d.size(), "g16");
    ASSERT_EQ(img.format, cranio::PixelFormat::kGray16);
    uint16_t s[2];
    std::memcpy(s, img.pixels.data(), 4);
    EXPECT_EQ(s[0], 0x1234);
    EXPECT_EQ(s[1], 0xABCD);
    auto prepared = cranio::PrepareImage(img.View());
    EXPECT_EQ(prepared.Bytes(), (std::vector<uint8_t>{0x12, 0x12, 0x12, 0xAB, 0xAB, 0xAB}));
  }
  {
    std::vector<uint8_t> raw = {0xA0};  // 1-bit gray: 1,0,1,0 -> 255,0,255,0
    auto d = EncodePng(4, 1, PNG_COLOR_TYPE_GRAY, 1, raw);
    auto img = cranio_io::DecodeImage(d.data(), d.size(), "g1");
    EXPECT_EQ(img.format, cranio::PixelFormat::kGray8);
    EXPECT_EQ(img.pixels, (std::vector<uint8_t>{255, 0, 255, 0}));
  }
  {
    std::vector<png_color> pal = {{10, 20, 30}, {40, 50, 60}};
    auto d = EncodePng(3, 1, PNG_COLOR_TYPE_PALETTE, 8, {1, 0, 1}, pal);
    auto img = cranio_io::DecodeImage(d.data(), d.size(), "pal");
    EXPECT_EQ(img.format, cranio::PixelFormat::kRGB8);
    EXPECT_EQ(img.pixels, (std::vector<uint8_t>{40, 50, 60, 10, 20, 30, 40, 50, 60}));
  }
}

TEST(ImageIo, BrokenFilesFailWithReasons) {
  EXPECT_NE(DecodeError({}).find("file is empty"), std::string::npos);
  EXPECT_NE(DecodeError({'h', 'e', 'l', 'l', 'o'}).find("not an image file"), std::string::npos);
  EXPECT_NE(DecodeError({'B', 'M', 0, 0}).find("PNG and JPEG only"), std::string::npos);
  std::vector<uint8_t> raw(64 * 64 * 3, 77);
  auto png = EncodePng(64, 64, PNG_COLOR_TYPE_RGB, 8, raw);
  auto cut = std::vector<uint8_t>(png.begin(), png.begin() + long(png.size() / 2));
  EXPECT_NE(DecodeError(cut).find("PNG"), std::string::npos);
  auto corrupt = png;
  for (std::size_t i = 40; i < corrupt.size() - 20; i += 7) corrupt[i] ^= 0x5A;
  EXPECT_NE(DecodeError(corrupt), "");
  std::vector<uint8_t> jpeg_head = {0xFF, 0xD8, 0xFF, 0xE0, 0, 16, 'J', 'F', 'I', 'F'};
  EXPECT_NE(DecodeError(jpeg_head).find("truncated JPEG"), std::string::npos);
}

TEST(ImageIo, ExifOrientationTag) {
  // Little-endian TIFF header, one IFD entry: Orientation (0x0112), SHORT, count 1, value 6.
  const uint8_t le[] = {'I', 'I', 42, 0, 8, 0, 0, 0, 1, 0, 0x12, 0x01, 3, 0, 1, 0, 0, 0, 6, 0, 0, 0};
  EXPECT_EQ(cranio_io::ExifOrientation(le, sizeof le), 6);
  const uint8_t be[] = {'M', 'M', 0, 42, 0, 0, 0, 8, 0, 1, 0x01, 0x12, 0, 3, 0, 0, 0, 1, 0, 3, 0, 0};
  EXPECT_EQ(cranio_io::ExifOrientation(be, sizeof be), 3);
  EXPECT_EQ(cranio_io::ExifOrientation(le, 10), 1);  // truncated: ignored
}

// fuzz_image_decode's timeout (benchmarks/results/fuzz.md): 171 bytes declaring a 39457x2304 gray JPEG
// whose entropy data stops after a few blocks. libjpeg would grey-fill 90 Mpx (seconds under ASan); the
// "premature end of data" warning is an error instead.
TEST(ImageIo, JpegWhoseDataEndsEarlyIsRefusedAtOnce) {
  const std::vector<uint8_t> jpeg = {
      0xff, 0xd8, 0xff, 0xe0, 0x00, 0x10, 0x4a, 0x46, 0x49, 0x46, 0x00, 0x01, 0x01, 0x00, 0x00, 0x01, 0x00,
      0x01, 0x00, 0x00, 0xff, 0xdb, 0x00, 0x43, 0x00, 0x02, 0x01, 0x01, 0x01, 0x01, 0x01, 0x02, 0x01, 0x01,
      0x01, 0x02, 0x02, 0x02, 0x02, 0x02, 0x04, 0x03, 0x02, 0x02, 0xff, 0xdb, 0x00, 0x43, 0x00, 0x02, 0x01,
      0x04, 0x03, 0x04, 0x06, 0x05, 0x06, 0x06, 0x06, 0x05, 0x06, 0x06, 0x06, 0x07, 0x09, 0x08, 0x06, 0x07,
      0x09, 0x07, 0x06, 0x06, 0x08, 0x0b, 0x08, 0x09, 0x0a, 0x0a, 0x0a, 0x0a, 0x0a, 0x06, 0x08, 0x0b, 0x0c,
      0x0b, 0x0a, 0x0c, 0x09, 0x0a, 0x0a, 0x0a, 0xff, 0xc0, 0x00, 0x0b, 0x08, 0x9a, 0x21, 0x09, 0x00, 0x01,
      0x01, 0x11, 0x00, 0xff, 0xc4, 0x00, 0x1f, 0x00, 0x00, 0x01, 0x05, 0x01, 0x01, 0x01, 0x01, 0x01, 0x00,
      0x00, 0x01, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x01, 0x02, 0x03, 0x04, 0x05, 0x06, 0x07, 0x08, 0x09,
      0x0a, 0x0b, 0xfa, 0xff, 0xda, 0x00, 0x08, 0x01, 0x01, 0x00, 0x00, 0x3f, 0x00, 0xd5, 0xd0, 0x7c, 0xff,
      0x00, 0xe3, 0x15, 0x7f, 0xc6, 0xff, 0x00, 0xb1, 0xf7, 0xc1, 0x41, 0x78, 0x49, 0x0f, 0x8b, 0x48, 0xff,
      0xd9};
  EXPECT_NE(DecodeError(jpeg).find("truncated JPEG (the compressed data ends before the image does)"), std::string::npos)
      << DecodeError(jpeg);
}
