// cranio-cli's decoder (cv::imdecode with the Python runtime's flags): PNG variants decode as OpenCV's
// ANYCOLOR|ANYDEPTH does, EXIF orientation is applied, bombs are refused from the header, broken files
// fail clearly. Test PNGs are assembled chunk by chunk (zlib) so any colour type and depth can be made.
#include <gtest/gtest.h>
#include <zlib.h>

#include <cstring>
#include <filesystem>
#include <fstream>
#include <iterator>
#include <opencv2/imgcodecs.hpp>

#include "image_io.h"

namespace {

void Put32(std::vector<uint8_t>& o, uint32_t v) {
  for (int s = 24; s >= 0; s -= 8) o.push_back(uint8_t(v >> s));
}

void Chunk(std::vector<uint8_t>& png, const char* type, const std::vector<uint8_t>& data) {
  Put32(png, uint32_t(data.size()));
  const std::size_t start = png.size();
  png.insert(png.end(), type, type + 4);
  png.insert(png.end(), data.begin(), data.end());
  Put32(png, uint32_t(crc32(0, png.data() + start, uInt(png.size() - start))));
}

// A PNG of raw rows (filter byte 0 added here; 16-bit samples given big-endian, as PNG stores them).
std::vector<uint8_t> MakePng(uint32_t w, uint32_t h, int color_type, int depth, const std::vector<uint8_t>& raw,
                             const std::vector<uint8_t>& palette = {}, const std::vector<uint8_t>& exif = {}) {
  std::vector<uint8_t> png = {0x89, 'P', 'N', 'G', '\r', '\n', 0x1a, '\n'};
  std::vector<uint8_t> ihdr;
  Put32(ihdr, w);
  Put32(ihdr, h);
  ihdr.insert(ihdr.end(), {uint8_t(depth), uint8_t(color_type), 0, 0, 0});
  Chunk(png, "IHDR", ihdr);
  if (!palette.empty()) Chunk(png, "PLTE", palette);
  if (!exif.empty()) Chunk(png, "eXIf", exif);
  std::vector<uint8_t> filtered;
  const std::size_t row = h ? raw.size() / h : 0;
  for (uint32_t y = 0; y < h; ++y) {
    filtered.push_back(0);
    filtered.insert(filtered.end(), raw.begin() + long(row * y), raw.begin() + long(row * (y + 1)));
  }
  uLongf n = compressBound(uLong(filtered.size()));
  std::vector<uint8_t> z(n);
  compress(z.data(), &n, filtered.data(), uLong(filtered.size()));
  z.resize(n);
  Chunk(png, "IDAT", z);
  Chunk(png, "IEND", {});
  return png;
}

std::string DecodeError(const std::vector<uint8_t>& d, uint64_t max_pixels = cranio_io::kMaxPixels) {
  try {
    cranio_io::DecodeImage(d.data(), d.size(), "img", max_pixels);
    return "";
  } catch (const cranio_io::ImageReadError& e) {
    return e.what();
  }
}

// TIFF-structured EXIF block with one IFD entry: Orientation (0x0112), SHORT, count 1.
std::vector<uint8_t> ExifOrientation(uint8_t orientation) {
  return {'I', 'I', 42, 0, 8, 0, 0, 0, 1, 0, 0x12, 0x01, 3, 0, 1, 0, 0, 0, orientation, 0, 0, 0, 0, 0, 0, 0};
}

}  // namespace

TEST(ImageIo, PngVariants) {
  {
    std::vector<uint8_t> raw = {1, 2, 3, 4, 5, 6};
    auto d = MakePng(2, 1, 2, 8, raw);
    auto img = cranio_io::DecodeImage(d.data(), d.size(), "rgb");
    EXPECT_EQ(img.format, cranio::PixelFormat::kRGB8);
    EXPECT_EQ(img.pixels, raw);
  }
  {
    std::vector<uint8_t> raw = {1, 2, 3, 200, 5, 6, 7, 0};
    auto d = MakePng(2, 1, 6, 8, raw);
    auto img = cranio_io::DecodeImage(d.data(), d.size(), "rgba");
    EXPECT_EQ(img.format, cranio::PixelFormat::kRGB8);  // alpha stripped, no blending
    EXPECT_EQ(img.pixels, (std::vector<uint8_t>{1, 2, 3, 5, 6, 7}));
  }
  {
    std::vector<uint8_t> raw = {0x12, 0x34, 0xAB, 0xCD};  // two 16-bit gray samples, big-endian
    auto d = MakePng(2, 1, 0, 16, raw);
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
    std::vector<uint8_t> raw = {0x12, 0x34, 0, 1, 0xFF, 0xFE};  // one 16-bit RGB pixel
    auto d = MakePng(1, 1, 2, 16, raw);
    auto img = cranio_io::DecodeImage(d.data(), d.size(), "rgb16");
    ASSERT_EQ(img.format, cranio::PixelFormat::kRGB16);
    uint16_t s[3];
    std::memcpy(s, img.pixels.data(), 6);
    EXPECT_EQ(s[0], 0x1234);
    EXPECT_EQ(s[1], 0x0001);
    EXPECT_EQ(s[2], 0xFFFE);
  }
  {
    std::vector<uint8_t> raw = {0xA0};  // 1-bit gray: 1,0,1,0 -> 255,0,255,0
    auto d = MakePng(4, 1, 0, 1, raw);
    auto img = cranio_io::DecodeImage(d.data(), d.size(), "g1");
    EXPECT_EQ(img.format, cranio::PixelFormat::kGray8);
    EXPECT_EQ(img.pixels, (std::vector<uint8_t>{255, 0, 255, 0}));
  }
  {
    auto d = MakePng(3, 1, 3, 8, {1, 0, 1}, {10, 20, 30, 40, 50, 60});
    auto img = cranio_io::DecodeImage(d.data(), d.size(), "pal");
    EXPECT_EQ(img.format, cranio::PixelFormat::kRGB8);
    EXPECT_EQ(img.pixels, (std::vector<uint8_t>{40, 50, 60, 10, 20, 30, 40, 50, 60}));
  }
}

TEST(ImageIo, ExifOrientationIsApplied) {
  // 16x8 gray JPEG, left half black, right half white, tagged orientation 6 (rotate 90 degrees clockwise):
  // decoded 8x16, the original left half on top.
  cv::Mat g(8, 16, CV_8UC1, cv::Scalar(0));
  g.colRange(8, 16).setTo(255);
  std::vector<uint8_t> jpg;
  ASSERT_TRUE(cv::imencode(".jpg", g, jpg, {cv::IMWRITE_JPEG_QUALITY, 100}));
  std::vector<uint8_t> app1 = {0xFF, 0xE1, 0, 0, 'E', 'x', 'i', 'f', 0, 0};
  auto tiff = ExifOrientation(6);
  app1.insert(app1.end(), tiff.begin(), tiff.end());
  app1[2] = uint8_t((app1.size() - 2) >> 8);
  app1[3] = uint8_t(app1.size() - 2);
  jpg.insert(jpg.begin() + 2, app1.begin(), app1.end());
  auto img = cranio_io::DecodeImage(jpg.data(), jpg.size(), "exif.jpg");
  ASSERT_EQ(img.format, cranio::PixelFormat::kGray8);
  ASSERT_EQ(img.width, 8);
  ASSERT_EQ(img.height, 16);
  EXPECT_LT(img.pixels[2 * 8 + 4], 30);
  EXPECT_GT(img.pixels[13 * 8 + 4], 225);
}

TEST(ImageIo, BrokenFilesFailWithReasons) {
  EXPECT_NE(DecodeError({}).find("file is empty"), std::string::npos);
  EXPECT_NE(DecodeError({'h', 'e', 'l', 'l', 'o'}).find("not an image file"), std::string::npos);
  EXPECT_NE(DecodeError({'B', 'M', 0, 0}).find("truncated or corrupt"), std::string::npos);
  const std::string hdr = "#?RADIANCE\nFORMAT=32-bit_rle_rgbe\n\n-Y 4 +X 4\n";
  EXPECT_NE(DecodeError(std::vector<uint8_t>(hdr.begin(), hdr.end())).find("not supported by cranio-cli"), std::string::npos);
  std::vector<uint8_t> raw(64 * 64 * 3, 77);
  auto png = MakePng(64, 64, 2, 8, raw);
  ASSERT_EQ(DecodeError(png), "");
  auto cut = std::vector<uint8_t>(png.begin(), png.begin() + long(png.size() / 2));
  EXPECT_NE(DecodeError(cut).find("img: truncated or corrupt image data"), std::string::npos) << DecodeError(cut);
  auto corrupt = png;
  for (std::size_t i = 40; i < corrupt.size() - 20; i += 7) corrupt[i] ^= 0x5A;
  EXPECT_NE(DecodeError(corrupt), "");
  std::vector<uint8_t> jpeg_head = {0xFF, 0xD8, 0xFF, 0xE0, 0, 16, 'J', 'F', 'I', 'F'};
  EXPECT_NE(DecodeError(jpeg_head).find("truncated JPEG"), std::string::npos);
}

// A complete PNG declaring 30000x30000 (data for one row only): refused from the header, nothing decoded.
TEST(ImageIo, HugeHeaderRefusedBeforeDecoding) {
  auto d = MakePng(30000, 1, 2, 8, std::vector<uint8_t>(90000, 1));
  d[20] = 0, d[21] = 0, d[22] = 0x75, d[23] = 0x30;  // height 30000 (IHDR CRC now wrong: never read)
  EXPECT_NE(DecodeError(d).find("img: 30000x30000 is more than 268435456 pixels"), std::string::npos) << DecodeError(d);
  auto ok = MakePng(4, 4, 0, 8, std::vector<uint8_t>(16, 9));
  EXPECT_EQ(DecodeError(ok, 16), "");
  EXPECT_NE(DecodeError(ok, 15).find("4x4 is more than 15 pixels"), std::string::npos);
}

// fuzz_image_decode's old timeout (benchmarks/results/fuzz.md): 171 bytes declaring a 39457x2304 gray JPEG
// whose entropy data stops after a few blocks (libjpeg grey-fills 90 Mpx). Its marker segments overlap, so
// the header walk finds no frame size: refused before decoding, as every file whose size cannot be read.
TEST(ImageIo, JpegWithUnreadableHeaderIsRefusedBeforeDecoding) {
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
  EXPECT_FALSE(cranio_io::HeaderSize(jpeg.data(), jpeg.size()));
  EXPECT_EQ(DecodeError(jpeg), "img: truncated or corrupt image data");
  auto fixed = jpeg;  // the quantisation tables' lengths made consistent: the frame size is read
  fixed[23] = 0x16;
  fixed[47] = 0x2e;
  ASSERT_TRUE(cranio_io::HeaderSize(fixed.data(), fixed.size()));
  EXPECT_EQ(*cranio_io::HeaderSize(fixed.data(), fixed.size()), std::make_pair(int64_t(2304), int64_t(39457)));
  EXPECT_EQ(DecodeError(fixed, uint64_t(1) << 22), "img: 2304x39457 is more than 4194304 pixels");
}

// Inputs fuzz runs found (fuzz/regressions/image, also replayed as seeds by every fuzz run). The first: a JPEG
// 2000 codestream header with DICOM's "DICM" at byte 128, which Debian's OpenCV handed to GDCM, whose length
// field then asked for gigabytes (libFuzzer out-of-memory, fresh-clone CI of ea01fe0).
TEST(ImageIo, FuzzFindingsFailCleanly) {
  int seen = 0;
  for (const auto& entry : std::filesystem::directory_iterator(CRANIO_FUZZ_REGRESSIONS "/image")) {
    std::ifstream f(entry.path(), std::ios::binary);
    const std::vector<uint8_t> d((std::istreambuf_iterator<char>(f)), std::istreambuf_iterator<char>());
    ASSERT_FALSE(d.empty()) << entry.path();
    (void)DecodeError(d);  // a clear error or an image; never a crash
    ++seen;
  }
  EXPECT_GE(seen, 1);
  std::ifstream f(CRANIO_FUZZ_REGRESSIONS "/image/j2k_dicom_oom.bin", std::ios::binary);
  const std::vector<uint8_t> d((std::istreambuf_iterator<char>(f)), std::istreambuf_iterator<char>());
  EXPECT_NE(DecodeError(d).find("DICOM signature"), std::string::npos) << DecodeError(d);
}
