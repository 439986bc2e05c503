// Image preparation (docs/contract.md "Images", "Huge images"): every pixel format becomes uint8 RGB with
// exact integer rules (gray -> replicate, alpha dropped, 16-bit -> v >> 8), and images whose longer side
// exceeds 2048 are downscaled by the integer factor k with rounded block means, reading the caller's buffer
// once, so memory stays bounded by the output size.
#include <atomic>
#include <cstring>
#include <limits>

#include "cranio/cranio.h"
#include "image_internal.h"

// The k = 2 downscale of 8-bit 3/4-channel pixels has an SSSE3 kernel on x86 (GCC/Clang, picked at run time:
// the x86-64 baseline is SSE2); everything else, arm64 included, runs the portable loops below, which stay
// the reference (tests/test_image.cc holds both to the block rule).
#if (defined(__x86_64__) || defined(__i386__)) && (defined(__GNUC__) || defined(__clang__))
#define CRANIO_DOWNSCALE_SSSE3 1
#include <tmmintrin.h>
#endif

namespace cranio {

int BytesPerPixel(PixelFormat f) {
  switch (f) {
    case PixelFormat::kRGB8: case PixelFormat::kBGR8: return 3;
    case PixelFormat::kRGBA8: case PixelFormat::kBGRA8: return 4;
    case PixelFormat::kGray8: return 1;
    case PixelFormat::kGray16: return 2;
    case PixelFormat::kRGB16: return 6;
    case PixelFormat::kRGBA16: return 8;
  }
  return 0;
}

ImageView ImageView::RGB(const void* d, int w, int h, std::size_t s) { return {d, w, h, s, PixelFormat::kRGB8}; }
ImageView ImageView::RGBA(const void* d, int w, int h, std::size_t s) { return {d, w, h, s, PixelFormat::kRGBA8}; }
ImageView ImageView::BGRA(const void* d, int w, int h, std::size_t s) { return {d, w, h, s, PixelFormat::kBGRA8}; }

std::size_t ImageView::RowBytes() const {
  int bpp = BytesPerPixel(format);
  return stride_bytes ? stride_bytes : std::size_t(width > 0 ? width : 0) * std::size_t(bpp > 0 ? bpp : 0);
}

void ImageView::Validate() const {
  int bpp = BytesPerPixel(format);
  if (bpp == 0) throw Error(ErrorCode::kImage, "image: unknown pixel format " + std::to_string(int(format)));
  if (width <= 0 || height <= 0)
    throw Error(ErrorCode::kImage, "image: empty or negative size " + std::to_string(width) + "x" + std::to_string(height));
  if (!data) throw Error(ErrorCode::kImage, "image: data pointer is null");
  if (stride_bytes && stride_bytes < std::size_t(width) * std::size_t(bpp))
    throw Error(ErrorCode::kImage, "image: row stride " + std::to_string(stride_bytes) + " bytes is smaller than width x " +
                                       std::to_string(bpp) + " = " + std::to_string(std::size_t(width) * bpp));
  if (RowBytes() > std::numeric_limits<std::size_t>::max() / std::size_t(height))
    throw Error(ErrorCode::kImage, "image: size overflows the address space");
  bool is16 = format == PixelFormat::kGray16 || format == PixelFormat::kRGB16 || format == PixelFormat::kRGBA16;
  if (is16 && (reinterpret_cast<uintptr_t>(data) % 2 != 0 || RowBytes() % 2 != 0))
    throw Error(ErrorCode::kImage, "image: 16-bit pixel data and stride must be 2-byte aligned");
}

namespace {

// RGB of pixel x in a row, each channel reduced to 8 bits by the contract's rules.
inline void Pixel(const uint8_t* row, int x, PixelFormat f, uint32_t rgb[3]) {
  switch (f) {
    case PixelFormat::kRGB8: { const uint8_t* p = row + 3 * x; rgb[0] = p[0]; rgb[1] = p[1]; rgb[2] = p[2]; return; }
    case PixelFormat::kBGR8: { const uint8_t* p = row + 3 * x; rgb[0] = p[2]; rgb[1] = p[1]; rgb[2] = p[0]; return; }
    case PixelFormat::kRGBA8: { const uint8_t* p = row + 4 * x; rgb[0] = p[0]; rgb[1] = p[1]; rgb[2] = p[2]; return; }
    case PixelFormat::kBGRA8: { const uint8_t* p = row + 4 * x; rgb[0] = p[2]; rgb[1] = p[1]; rgb[2] = p[0]; return; }
    case PixelFormat::kGray8: rgb[0] = rgb[1] = rgb[2] = row[x]; return;
    case PixelFormat::kGray16: {
      uint16_t v; std::memcpy(&v, row + 2 * x, 2); rgb[0] = rgb[1] = rgb[2] = v >> 8; return;
    }
    case PixelFormat::kRGB16: case PixelFormat::kRGBA16: {
      uint16_t v[3]; std::memcpy(v, row + (f == PixelFormat::kRGB16 ? 6 : 8) * x, 6);
      rgb[0] = v[0] >> 8; rgb[1] = v[1] >> 8; rgb[2] = v[2] >> 8; return;
    }
  }
}

std::atomic<bool> g_simd{true};

#if CRANIO_DOWNSCALE_SSSE3
bool HaveSsse3() {
#ifdef __SSSE3__
  return true;
#else
  static const bool have = __builtin_cpu_supports("ssse3");
  return have;
#endif
}

// k = 2 of 8-bit pixels with bpp (3 or 4) bytes, channel order given by r/g/b (byte offsets in a pixel):
// out[3x + c] = (sum of the 2x2 block's channel c + 2) >> 2, the contract's rounded mean, for x < ow.
// Each step reads 4 input pixel pairs per row (16-byte loads at 2 * bpp-pixel units), gathers every
// channel's horizontal pair next to each other (pshufb), adds the pairs (pmaddubsw by 1), the two rows
// (16-bit), rounds (pmulhrsw by 2^13 = (s + 2) >> 2 exactly for s <= 1020), packs and stores 12 output bytes
// (a 16-byte store; the next step or the scalar tail overwrites the 4 extra bytes). The loads stay inside
// the 2 * ow pixels of each row and the stores inside the output row.
__attribute__((target("ssse3"))) void DownscaleBy2Ssse3(const uint8_t* base, std::size_t stride, int bpp, int r,
                                                         int g, int b, int ow, int oh, uint8_t* out) {
  const int u = 2 * bpp;  // input bytes of one output pixel
  const char U = char(u);
  const __m128i gather = _mm_setr_epi8(char(r), char(r + bpp), char(g), char(g + bpp), char(b), char(b + bpp),
                                       char(U + r), char(U + r + bpp), char(U + g), char(U + g + bpp),
                                       char(U + b), char(U + b + bpp), -1, -1, -1, -1);
  const __m128i ones = _mm_set1_epi8(1);
  const __m128i round = _mm_set1_epi16(1 << 13);
  const __m128i compact = _mm_setr_epi8(0, 1, 2, 3, 4, 5, 8, 9, 10, 11, 12, 13, -1, -1, -1, -1);
  const std::size_t n = std::size_t(ow) * 3;
  for (int oy = 0; oy < oh; ++oy) {
    const uint8_t* r0 = base + std::size_t(2 * oy) * stride;
    const uint8_t* r1 = r0 + stride;
    uint8_t* o = out + std::size_t(oy) * n;
    int x = 0;
    // Output pixels x..x+3 per step: loads end at input byte u * x + 2u + 16 <= u * ow and the store at
    // output byte 3x + 16 <= 3 ow, both true while x + 6 <= ow (bpp 3 or 4).
    for (; x + 6 <= ow; x += 4) {
      const uint8_t* a = r0 + std::size_t(u) * x;
      const uint8_t* c = r1 + std::size_t(u) * x;
// (a macro, not a lambda: a lambda would not inherit the function's target("ssse3"))
#define CRANIO_PAIRS(p) _mm_maddubs_epi16(_mm_shuffle_epi8(_mm_loadu_si128(reinterpret_cast<const __m128i*>(p)), gather), ones)
      __m128i s0 = _mm_add_epi16(CRANIO_PAIRS(a), CRANIO_PAIRS(c));
      __m128i s1 = _mm_add_epi16(CRANIO_PAIRS(a + 2 * u), CRANIO_PAIRS(c + 2 * u));
#undef CRANIO_PAIRS
      __m128i q = _mm_packus_epi16(_mm_mulhrs_epi16(s0, round), _mm_mulhrs_epi16(s1, round));
      _mm_storeu_si128(reinterpret_cast<__m128i*>(o + 3 * x), _mm_shuffle_epi8(q, compact));
    }
    for (; x < ow; ++x) {
      const uint8_t* a = r0 + std::size_t(u) * x;
      const uint8_t* c = r1 + std::size_t(u) * x;
      o[3 * x] = uint8_t((a[r] + a[r + bpp] + c[r] + c[r + bpp] + 2u) >> 2);
      o[3 * x + 1] = uint8_t((a[g] + a[g + bpp] + c[g] + c[g + bpp] + 2u) >> 2);
      o[3 * x + 2] = uint8_t((a[b] + a[b + bpp] + c[b] + c[b + bpp] + 2u) >> 2);
    }
  }
}
#endif

// The vector kernel for k = 2 where one applies (8-bit RGB/BGR/RGBA/BGRA on an SSSE3 CPU); false otherwise.
bool DownscaleBy2Simd(const uint8_t* base, std::size_t stride, PixelFormat f, int ow, int oh, uint8_t* out) {
#if CRANIO_DOWNSCALE_SSSE3
  if (!g_simd.load(std::memory_order_relaxed) || !HaveSsse3()) return false;
  switch (f) {
    case PixelFormat::kRGB8: DownscaleBy2Ssse3(base, stride, 3, 0, 1, 2, ow, oh, out); return true;
    case PixelFormat::kBGR8: DownscaleBy2Ssse3(base, stride, 3, 2, 1, 0, ow, oh, out); return true;
    case PixelFormat::kRGBA8: DownscaleBy2Ssse3(base, stride, 4, 0, 1, 2, ow, oh, out); return true;
    case PixelFormat::kBGRA8: DownscaleBy2Ssse3(base, stride, 4, 2, 1, 0, ow, oh, out); return true;
    default: return false;
  }
#else
  (void)base; (void)stride; (void)f; (void)ow; (void)oh; (void)out;
  return false;
#endif
}

}  // namespace

namespace detail {

const char* DownscaleKernel() {
#if CRANIO_DOWNSCALE_SSSE3
  if (HaveSsse3()) return "ssse3";
#endif
  return "scalar";
}

void SetDownscaleSimd(bool enabled) { g_simd.store(enabled, std::memory_order_relaxed); }

}  // namespace detail

PreparedImage PrepareImage(const ImageView& image, int max_side) {
  image.Validate();
  if (max_side < 1) throw Error(ErrorCode::kInvalidArgument, "PrepareImage: max_side must be >= 1");
  const int W = image.width, H = image.height;
  const int longest = W > H ? W : H;
  const int k = longest > max_side ? (longest + max_side - 1) / max_side : 1;
  PreparedImage out;
  out.k = k;
  out.width = W / k;
  out.height = H / k;
  if (out.width == 0 || out.height == 0)
    throw Error(ErrorCode::kImage, "image: " + std::to_string(W) + "x" + std::to_string(H) +
                                       " is too thin to downscale by " + std::to_string(k) + " (a side would be 0)");
  const uint8_t* base = static_cast<const uint8_t*>(image.data);
  const std::size_t stride = image.RowBytes();
  const PixelFormat f = image.format;
  if (k == 1 && f == PixelFormat::kRGB8 && stride == std::size_t(W) * 3) {
    out.data = base;  // already the graph's layout: use the caller's buffer as is
    return out;
  }
  out.storage.resize(std::size_t(out.width) * out.height * 3);
  if (k == 2 && DownscaleBy2Simd(base, stride, f, out.width, out.height, out.storage.data())) {
    out.data = out.storage.data();  // 12 Mpx phone photos: 4000x3000 RGB8 10 -> 4 ms (speed.md, session 10)
    return out;
  }
  if (k == 1) {
    for (int y = 0; y < H; ++y) {
      const uint8_t* row = base + std::size_t(y) * stride;
      uint8_t* o = &out.storage[std::size_t(y) * W * 3];
      if (f == PixelFormat::kRGB8) { std::memcpy(o, row, std::size_t(W) * 3); continue; }
      uint32_t rgb[3] = {0, 0, 0};
      for (int x = 0; x < W; ++x) {
        Pixel(row, x, f, rgb);
        o[3 * x] = uint8_t(rgb[0]); o[3 * x + 1] = uint8_t(rgb[1]); o[3 * x + 2] = uint8_t(rgb[2]);
      }
    }
    out.data = out.storage.data();
    return out;
  }
  if (f == PixelFormat::kRGB8 && k <= 4096) {
    // The common case (decoded photos are RGB8): the same block sums with 32-bit accumulators (255 * k^2
    // fits for k <= 4096) and no per-pixel format switch, k = 2 without accumulators; the same bytes as
    // the general loop below (tests/test_image.cc), several times faster at 4000x3000 (issue #13).
    const uint32_t kk = uint32_t(k) * uint32_t(k), half = kk / 2;
    const std::size_t n = std::size_t(out.width) * 3;
    if (k == 2) {  // 12 Mpx phone photos: each output byte straight from its 2x2 block
      std::vector<uint16_t> rows(2 * n);
      for (int oy = 0; oy < out.height; ++oy) {
        const uint8_t* r0 = base + std::size_t(2 * oy) * stride;
        const uint8_t* r1 = r0 + stride;
        for (std::size_t j = 0; j < 2 * n; ++j) rows[j] = uint16_t(r0[j] + r1[j]);  // vertical pairs
        uint8_t* o = &out.storage[std::size_t(oy) * n];
        const uint16_t* t = rows.data();
        for (int ox = 0; ox < out.width; ++ox, o += 3, t += 6) {
          o[0] = uint8_t((t[0] + t[3] + 2u) >> 2);
          o[1] = uint8_t((t[1] + t[4] + 2u) >> 2);
          o[2] = uint8_t((t[2] + t[5] + 2u) >> 2);
        }
      }
      out.data = out.storage.data();
      return out;
    }
    std::vector<uint32_t> acc(n);
    for (int oy = 0; oy < out.height; ++oy) {
      std::fill(acc.begin(), acc.end(), 0u);
      for (int dy = 0; dy < k; ++dy) {
        const uint8_t* p = base + std::size_t(oy * k + dy) * stride;
        uint32_t* a = acc.data();
        for (int ox = 0; ox < out.width; ++ox, a += 3) {
          for (int dx = 0; dx < k; ++dx, p += 3) {
            a[0] += p[0]; a[1] += p[1]; a[2] += p[2];
          }
        }
      }
      uint8_t* o = &out.storage[std::size_t(oy) * n];
      for (std::size_t i = 0; i < n; ++i) o[i] = uint8_t((acc[i] + half) / kk);
    }
    out.data = out.storage.data();
    return out;
  }
  const uint64_t kk = uint64_t(k) * k, half = kk / 2;
  std::vector<uint64_t> acc(std::size_t(out.width) * 3);
  for (int oy = 0; oy < out.height; ++oy) {
    std::fill(acc.begin(), acc.end(), 0);
    for (int dy = 0; dy < k; ++dy) {
      const uint8_t* row = base + std::size_t(oy * k + dy) * stride;
      uint32_t rgb[3] = {0, 0, 0};
      for (int ox = 0; ox < out.width; ++ox) {
        uint64_t* a = &acc[std::size_t(ox) * 3];
        for (int dx = 0; dx < k; ++dx) {
          Pixel(row, ox * k + dx, f, rgb);
          a[0] += rgb[0]; a[1] += rgb[1]; a[2] += rgb[2];
        }
      }
    }
    uint8_t* o = &out.storage[std::size_t(oy) * out.width * 3];
    for (std::size_t i = 0; i < acc.size(); ++i) o[i] = uint8_t((acc[i] + half) / kk);
  }
  out.data = out.storage.data();
  return out;
}

}  // namespace cranio
