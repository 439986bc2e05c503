// Image conversions (docs/contract.md "Images", "Huge images") against straightforward reference code.
#include <gtest/gtest.h>

#include <cstring>
#include <random>
#include <set>

#include "cranio/cranio.h"
#include "image_internal.h"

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

// The contract's rule written out plainly: each pixel's 8-bit RGB (gray replicated, alpha dropped, 16-bit
// v >> 8), then the k x k block sums rounded half up, remainder rows and columns dropped.
std::vector<uint8_t> BlockRule(const uint8_t* data, int W, int H, std::size_t stride, PixelFormat f, int k) {
  auto rgb = [&](int x, int y, int c) -> unsigned {
    const uint8_t* row = data + std::size_t(y) * stride;
    auto u16 = [&](std::size_t i) { uint16_t v; std::memcpy(&v, row + 2 * i, 2); return unsigned(v >> 8); };
    switch (f) {
      case PixelFormat::kRGB8: return row[3 * x + c];
      case PixelFormat::kBGR8: return row[3 * x + 2 - c];
      case PixelFormat::kRGBA8: return row[4 * x + c];
      case PixelFormat::kBGRA8: return row[4 * x + 2 - c];
      case PixelFormat::kGray8: return row[x];
      case PixelFormat::kGray16: return u16(x);
      case PixelFormat::kRGB16: return u16(3 * std::size_t(x) + c);
      case PixelFormat::kRGBA16: return u16(4 * std::size_t(x) + c);
    }
    return 0;
  };
  const int ow = W / k, oh = H / k;
  std::vector<uint8_t> out(std::size_t(ow) * oh * 3);
  const uint64_t kk = uint64_t(k) * k;
  for (int oy = 0; oy < oh; ++oy)
    for (int ox = 0; ox < ow; ++ox)
      for (int c = 0; c < 3; ++c) {
        uint64_t sum = 0;
        for (int dy = 0; dy < k; ++dy)
          for (int dx = 0; dx < k; ++dx) sum += rgb(ox * k + dx, oy * k + dy, c);
        out[(std::size_t(oy) * ow + ox) * 3 + c] = uint8_t((sum + kk / 2) / kk);
      }
  return out;
}

}  // namespace

TEST(Image, DownscaleKernelsMatchTheBlockRuleBitForBit) {
  // Every pixel format, every k from 2 to 12 (max_side picks k) and k = 2..4 at the default 2048, widths
  // around the vector loop's bounds (whole steps of 4 output pixels plus 0..5 left for the scalar tail),
  // odd sizes (remainder rows/columns), padded strides, on noise, 0/255 noise, all 255 and .5 ties; with
  // the vector kernel (SSSE3 where the CPU has it) and with the portable loops forced. The buffers end
  // exactly at the last pixel of the last row, so an over-read shows up under ASan.
  const PixelFormat formats[] = {PixelFormat::kRGB8, PixelFormat::kBGR8, PixelFormat::kRGBA8, PixelFormat::kBGRA8,
                                 PixelFormat::kGray8, PixelFormat::kGray16, PixelFormat::kRGB16, PixelFormat::kRGBA16};
#if defined(__x86_64__) && (defined(__GNUC__) || defined(__clang__))
  EXPECT_STREQ(cranio::detail::DownscaleKernel(), "ssse3");  // Intel since Core 2 (2006), AMD since 2011
#endif
  std::mt19937 rng(20261217);
  struct Case { int W, H, max_side; };
  std::vector<Case> cases;
  for (int k = 2; k <= 12; ++k)
    for (int rep = 0; rep < 6; ++rep) {
      const int ow = rep < 3 ? 1 + rep * 7 : int(rng() % 40) + 1, oh = int(rng() % 4) + 1;
      const int W = ow * k + int(rng() % k), H = oh * k + int(rng() % k);
      // max_side with ceil(max(W, H) / max_side) == k: the largest side L over k, rounded up
      const int L = std::max(W, H), m = (L + k - 1) / k;
      if ((L + m - 1) / m == k) cases.push_back({W, H, m});
    }
  for (int ow = 1; ow <= 14; ++ow) cases.push_back({2 * ow + int(ow % 2), 2 * 3 + 1, std::max(ow + ow % 2, 4)});
  cases.push_back({4000, 6, 2048});  // k = 2, a 4000-wide strip of a phone photo
  cases.push_back({4097, 5, 2048});  // k = 3
  cases.push_back({6145, 9, 2048});  // k = 4
  int kernel_runs = 0;
  std::set<int> ks;
  for (const Case& cs : cases)
    for (PixelFormat f : formats)
      for (int pattern = 0; pattern < 4; ++pattern) {
        const int bpp = cranio::BytesPerPixel(f);
        const std::size_t row = std::size_t(cs.W) * bpp;
        const std::size_t stride = (pattern % 2) ? row : row + 2 * (rng() % 9);
        std::vector<uint8_t> buf(stride * (cs.H - 1) + row);
        for (std::size_t i = 0; i < buf.size(); ++i) {
          const uint8_t v = uint8_t(rng());
          buf[i] = pattern == 0 ? v : pattern == 1 ? uint8_t(v & 1 ? 255 : 0) : pattern == 2 ? 255 : uint8_t(i % 4 == 0 ? 2 : 0);
        }
        std::vector<uint16_t> aligned;  // 16-bit formats need 2-byte alignment
        const uint8_t* data = buf.data();
        if (f == PixelFormat::kGray16 || f == PixelFormat::kRGB16 || f == PixelFormat::kRGBA16) {
          aligned.resize(buf.size() / 2);
          std::memcpy(aligned.data(), buf.data(), aligned.size() * 2);
          data = reinterpret_cast<const uint8_t*>(aligned.data());
        }
        std::vector<uint8_t> want;
        for (bool simd : {true, false}) {
          cranio::detail::SetDownscaleSimd(simd);
          auto p = PrepareImage({data, cs.W, cs.H, stride, f}, cs.max_side);
          cranio::detail::SetDownscaleSimd(true);
          ASSERT_GE(p.k, 2) << cs.W << "x" << cs.H << " max_side " << cs.max_side;
          ASSERT_EQ(p.width, cs.W / p.k);
          ASSERT_EQ(p.height, cs.H / p.k);
          if (want.empty()) want = BlockRule(data, cs.W, cs.H, stride, f, p.k);
          ASSERT_EQ(p.Bytes(), want) << "format " << int(f) << " " << cs.W << "x" << cs.H << " k=" << p.k << " stride "
                                     << stride << " pattern " << pattern << (simd ? " vector kernel" : " portable loops");
          kernel_runs += simd && p.k == 2 && bpp >= 3 && bpp <= 4;
          ks.insert(p.k);
        }
      }
  EXPECT_GT(kernel_runs, 100);
  for (int k = 2; k <= 12; ++k) EXPECT_EQ(ks.count(k), 1u) << "no case with k = " << k;
}

TEST(Image, RoundedMeanByMultiplyIsTheDivisionForEverySum) {
  // Every block sum 0..255 k^2 for k = 1..64, and the ends of the range up to k = 256.
  for (uint32_t k = 1; k <= 256; ++k) {
    const uint32_t d = k * k;
    const cranio::detail::RoundedMean mean(d);
    const uint32_t top = 255 * d;
    for (uint32_t s = 0; s <= top; s += (k <= 64 || s < 4096 || top - s < 4096) ? 1 : 997)
      ASSERT_EQ(mean(s), (s + d / 2) / d) << "k=" << k << " sum=" << s;
    ASSERT_EQ(mean(top), 255u) << k;
  }
}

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
  EXPECT_EQ(q.storage, nullptr);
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
  // The RGB8 paths (SSSE3 for k = 2, 16-bit column sums otherwise) for k = 2..5 and 8, with a row stride
  // and remainders, on noise and on blocks whose mean ends in exactly .5 (round half up).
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
