// Image conversions (docs/contract.md "Images", "Huge images") against straightforward reference code.
#include <gtest/gtest.h>

#include <cstring>
#include <random>

#include "cranio/cranio.h"

using cranio::ImageView;
using cranio::PixelFormat;
using cranio::PrepareImage;

namespace {

std::vector<uint8_t> Random(std::size_t n, unsigned seed) {
  std::mt19937 g(seed);
  std::vector<uint8_t> v(n);
  for (auto& x : v) x = uint8_t(g());
  return v;
}

}  // namespace

TEST(Image, RgbWithStrideIsCopiedRowByRow) {
  const int W = 5, H = 3;
  const std::size_t stride = W * 3 + 7;
  auto buf = Random(stride * H, 1);
  auto p = PrepareImage(ImageView::RGB(buf.data(), W, H, stride));
  ASSERT_EQ(p.k, 1);
  ASSERT_EQ(p.size(), std::size_t(W * H * 3));
  for (int y = 0; y < H; ++y) EXPECT_EQ(0, std::memcmp(&p.data[y * W * 3], &buf[y * stride], W * 3));
  EXPECT_NE(p.data, buf.data());
  // Tightly packed RGB is already the graph's layout: used in place, no copy.
  auto q = PrepareImage(ImageView::RGB(buf.data(), W, H));
  EXPECT_EQ(q.data, buf.data());
  EXPECT_TRUE(q.storage.empty());
}

TEST(Image, AlphaIsDroppedWithoutBlendingAndBgraSwapped) {
  const uint8_t rgba[8] = {10, 20, 30, 0, 40, 50, 60, 128};
  auto a = PrepareImage(ImageView::RGBA(rgba, 2, 1));
  EXPECT_EQ(a.Bytes(), (std::vector<uint8_t>{10, 20, 30, 40, 50, 60}));
  auto b = PrepareImage(ImageView::BGRA(rgba, 2, 1));
  EXPECT_EQ(b.Bytes(), (std::vector<uint8_t>{30, 20, 10, 60, 50, 40}));
  const uint8_t bgr[3] = {1, 2, 3};
  EXPECT_EQ(PrepareImage({bgr, 1, 1, 0, PixelFormat::kBGR8}).Bytes(), (std::vector<uint8_t>{3, 2, 1}));
}

TEST(Image, GrayIsReplicatedAnd16BitShifted) {
  const uint8_t g[2] = {7, 250};
  EXPECT_EQ(PrepareImage({g, 2, 1, 0, PixelFormat::kGray8}).Bytes(), (std::vector<uint8_t>{7, 7, 7, 250, 250, 250}));
  const uint16_t g16[2] = {0x01FF, 0xFF00};
  EXPECT_EQ(PrepareImage({g16, 2, 1, 0, PixelFormat::kGray16}).Bytes(), (std::vector<uint8_t>{1, 1, 1, 255, 255, 255}));
  const uint16_t rgb16[3] = {0x1234, 0xABCD, 0x00FF};
  EXPECT_EQ(PrepareImage({rgb16, 1, 1, 0, PixelFormat::kRGB16}).Bytes(), (std::vector<uint8_t>{0x12, 0xAB, 0x00}));
  const uint16_t rgba16[4] = {0x1234, 0xABCD, 0x00FF, 0xFFFF};
  EXPECT_EQ(PrepareImage({rgba16, 1, 1, 0, PixelFormat::kRGBA16}).Bytes(), (std::vector<uint8_t>{0x12, 0xAB, 0x00}));
}

TEST(Image, HugeImagesAreBlockDownscaledWithRounding) {
  // 4100 x 9 RGBA: k = ceil(4100 / 2048) = 3 -> 1366 x 3, remainder columns/rows dropped.
  const int W = 4100, H = 9, k = 3;
  auto buf = Random(std::size_t(W) * H * 4, 2);
  auto p = PrepareImage(ImageView::RGBA(buf.data(), W, H));
  ASSERT_EQ(p.k, k);
  ASSERT_EQ(p.width, W / k);
  ASSERT_EQ(p.height, H / k);
  for (int oy = 0; oy < p.height; ++oy)
    for (int ox = 0; ox < p.width; ++ox)
      for (int c = 0; c < 3; ++c) {
        unsigned sum = 0;
        for (int dy = 0; dy < k; ++dy)
          for (int dx = 0; dx < k; ++dx) sum += buf[(std::size_t(oy * k + dy) * W + ox * k + dx) * 4 + c];
        ASSERT_EQ(p.data[(std::size_t(oy) * p.width + ox) * 3 + c], uint8_t((sum + k * k / 2) / (k * k)))
            << ox << "," << oy << "," << c;
      }
  // Exactly 2048 is not downscaled; 2049 is (k = 2).
  std::vector<uint8_t> row(2049 * 2 * 3, 9);  // two rows of the wider image
  EXPECT_EQ(PrepareImage(ImageView::RGB(row.data(), 2048, 1)).k, 1);
  EXPECT_EQ(PrepareImage(ImageView::RGB(row.data(), 2049, 2)).k, 2);
}

TEST(Image, Rgb8DownscaleFastPathMatchesTheBlockRule) {
  // The RGB8 path (32-bit sums, k = 2 by shift) for k = 2..5 and 8, with a row stride and remainders,
  // on noise and on blocks whose mean ends in exactly .5 (round half up).
  for (int k : {2, 3, 4, 5, 8}) {
    const int W = 2048 * (k - 1) + 2 * k + 1, H = 2 * k + 1;
    const std::size_t stride = std::size_t(W) * 3 + 5;
    for (int tie = 0; tie < 2; ++tie) {
      auto buf = Random(stride * H, 10 + k);
      if (tie)
        for (std::size_t i = 0; i < buf.size(); ++i) buf[i] = (i / 3) % (std::size_t(k) * k) == 0 ? uint8_t(k * k / 2 % 256) : 0;
      auto p = PrepareImage(ImageView::RGB(buf.data(), W, H, stride));
      ASSERT_EQ(p.k, k);
      for (int oy = 0; oy < p.height; ++oy)
        for (int ox = 0; ox < p.width; ++ox)
          for (int c = 0; c < 3; ++c) {
            unsigned sum = 0;
            for (int dy = 0; dy < k; ++dy)
              for (int dx = 0; dx < k; ++dx) sum += buf[std::size_t(oy * k + dy) * stride + (ox * k + dx) * 3 + c];
            ASSERT_EQ(p.data[(std::size_t(oy) * p.width + ox) * 3 + c], uint8_t((sum + k * k / 2) / (k * k)))
                << "k=" << k << " " << ox << "," << oy << "," << c;
          }
    }
  }
}

TEST(Image, BadViewsAreRefusedWithReasons) {
  uint8_t px[16] = {};
  auto msg = [](const ImageView& v) {
    try {
      PrepareImage(v);
      return std::string();
    } catch (const cranio::Error& e) {
      EXPECT_EQ(e.code(), cranio::ErrorCode::kImage);
      return std::string(e.what());
    }
  };
  EXPECT_NE(msg(ImageView::RGB(nullptr, 1, 1)).find("data pointer is null"), std::string::npos);
  EXPECT_NE(msg(ImageView::RGB(px, 0, 1)).find("empty or negative size 0x1"), std::string::npos);
  EXPECT_NE(msg(ImageView::RGB(px, -3, 1)).find("empty or negative size"), std::string::npos);
  EXPECT_NE(msg(ImageView::RGBA(px, 2, 1, 7)).find("row stride 7 bytes is smaller than width x 4 = 8"), std::string::npos);
  EXPECT_NE(msg({px + 1, 1, 1, 0, PixelFormat::kGray16}).find("2-byte aligned"), std::string::npos);
  EXPECT_NE(msg({px, 1, 1, 0, static_cast<PixelFormat>(42)}).find("unknown pixel format 42"), std::string::npos);
  // 1 x 5000: k = 3 makes the width 0.
  std::vector<uint8_t> tall(5000 * 3);
  EXPECT_NE(msg(ImageView::RGB(tall.data(), 1, 5000)).find("too thin to downscale by 3"), std::string::npos);
}
