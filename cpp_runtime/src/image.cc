// Image preparation (docs/contract.md "Images", "Huge images"): every pixel format becomes uint8 RGB with
// exact integer rules (gray -> replicate, alpha dropped, 16-bit -> v >> 8), and images whose longer side
// exceeds 2048 are downscaled by the integer factor k with rounded block means, reading the caller's buffer
// once, so memory stays bounded by the output size.
#include <atomic>
#include <cstring>
#include <limits>
#include <tuple>
#include <type_traits>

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
    // The next row pair, prefetched as this one is read: 4000x3000 4.6 -> 3.9 ms on the EPYC VM (bandwidth
    // bound: one pass reading the 36 MB alone takes 4.7 ms). The last pair prefetches itself.
    const std::size_t ahead = oy + 1 < oh ? 2 * stride : 0;
    uint8_t* o = out + std::size_t(oy) * n;
    int x = 0;
    // Output pixels x..x+3 per step: loads end at input byte u * x + 2u + 16 <= u * ow and the store at
    // output byte 3x + 16 <= 3 ow, both true while x + 6 <= ow (bpp 3 or 4).
    for (; x + 6 <= ow; x += 4) {
      const uint8_t* a = r0 + std::size_t(u) * x;
      const uint8_t* c = r1 + std::size_t(u) * x;
      _mm_prefetch(reinterpret_cast<const char*>(a + ahead), _MM_HINT_T0);
      _mm_prefetch(reinterpret_cast<const char*>(c + ahead), _MM_HINT_T0);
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

// k x k block means for 2 <= k <= 256, portable: per output row the k input rows are added into 16-bit
// column sums of their bytes (255 k fits; plain contiguous loops that compilers vectorise), then each output
// channel adds its k column sums and takes the rounded mean (a shift for k = 2, 4, else multiply and shift).
// The pixel layout is compile time: BPP bytes, the byte offsets R, G, B of the 8-bit values (for 16-bit
// samples the high byte, v >> 8, so the low bytes are summed but never read). K > 0 fixes k too (K = 0: k
// read at run time). With run-time channel offsets the k = 2 loop took 15.5 ms at 4000x3000, 10.4 without.
template <int K, int BPP, int R, int G, int B>
[[gnu::noinline]] void DownscaleBlocks(const uint8_t* base, std::size_t stride, int k_runtime, int ow, int oh, uint8_t* out) {
  const int k = K > 0 ? K : k_runtime;
  constexpr int bpp = BPP, r = R, g = G, b = B;
  const std::size_t used = std::size_t(ow) * k * bpp;  // bytes of a row inside whole blocks
  std::vector<uint16_t> cols(used);
  const detail::RoundedMean mean(uint32_t(k) * uint32_t(k));
  for (int oy = 0; oy < oh; ++oy) {
    const uint8_t* row = base + std::size_t(oy) * k * stride;
    uint16_t* __restrict c = cols.data();
    const uint8_t* __restrict q1 = row + stride;
    for (std::size_t j = 0; j < used; ++j) c[j] = uint16_t(row[j] + q1[j]);
    for (int dy = 2; dy < k; ++dy) {
      const uint8_t* __restrict q = row + std::size_t(dy) * stride;
      for (std::size_t j = 0; j < used; ++j) c[j] = uint16_t(c[j] + q[j]);
    }
    uint8_t* o = out + std::size_t(oy) * ow * 3;
    const uint16_t* p = cols.data();
    if constexpr (K == 2) {  // 12 Mpx photos where the SSSE3 kernel is not: each byte from its pair sums
      for (int ox = 0; ox < ow; ++ox, o += 3, p += 2 * bpp) {
        o[0] = uint8_t((p[r] + p[r + bpp] + 2u) >> 2);
        o[1] = uint8_t((p[g] + p[g + bpp] + 2u) >> 2);
        o[2] = uint8_t((p[b] + p[b + bpp] + 2u) >> 2);
      }
      continue;
    }
    for (int ox = 0; ox < ow; ++ox, o += 3) {
      uint32_t sr = 0, sg = 0, sb = 0;
      for (int dx = 0; dx < k; ++dx, p += bpp) {
        sr += p[r]; sg += p[g]; sb += p[b];
      }
      if constexpr (K == 4) {  // k * k a power of two: the rounded mean is a shift
        o[0] = uint8_t((sr + 8u) >> 4); o[1] = uint8_t((sg + 8u) >> 4); o[2] = uint8_t((sb + 8u) >> 4);
      } else {
        o[0] = uint8_t(mean(sr)); o[1] = uint8_t(mean(sg)); o[2] = uint8_t(mean(sb));
      }
    }
  }
}

template <int P, int R, int G, int B>
using Layout = std::tuple<std::integral_constant<int, P>, std::integral_constant<int, R>, std::integral_constant<int, G>,
                          std::integral_constant<int, B>>;

// The portable path where it applies (every pixel format, 2 <= k <= 256); false otherwise.
bool DownscaleBlocks(const uint8_t* base, std::size_t stride, PixelFormat f, int k, int ow, int oh, uint8_t* out) {
  if (k < 2 || k > 256) return false;
#if defined(__BYTE_ORDER__) && __BYTE_ORDER__ == __ORDER_BIG_ENDIAN__
  constexpr int hi = 0;  // the byte of a 16-bit sample that is v >> 8
#else
  constexpr int hi = 1;
#endif
  // 8-bit formats: k = 2, 3, 4 unrolled; 16-bit ones (rare at this size): k = 2 and any k
  auto run = [&](auto layout) {
    using L = decltype(layout);
    constexpr int P = std::tuple_element_t<0, L>::value, R = std::tuple_element_t<1, L>::value,
                  G = std::tuple_element_t<2, L>::value, B = std::tuple_element_t<3, L>::value;
    if (k == 2) {
      DownscaleBlocks<2, P, R, G, B>(base, stride, k, ow, oh, out);
    } else if constexpr (P == 1 || P == 3 || P == 4) {
      if (k == 3) DownscaleBlocks<3, P, R, G, B>(base, stride, k, ow, oh, out);
      else if (k == 4) DownscaleBlocks<4, P, R, G, B>(base, stride, k, ow, oh, out);
      else DownscaleBlocks<0, P, R, G, B>(base, stride, k, ow, oh, out);
    } else {
      DownscaleBlocks<0, P, R, G, B>(base, stride, k, ow, oh, out);
    }
  };
  switch (f) {
    case PixelFormat::kRGB8: run(Layout<3, 0, 1, 2>()); return true;
    case PixelFormat::kBGR8: run(Layout<3, 2, 1, 0>()); return true;
    case PixelFormat::kRGBA8: run(Layout<4, 0, 1, 2>()); return true;
    case PixelFormat::kBGRA8: run(Layout<4, 2, 1, 0>()); return true;
    case PixelFormat::kGray8: run(Layout<1, 0, 0, 0>()); return true;
    case PixelFormat::kGray16: run(Layout<2, hi, hi, hi>()); return true;
    case PixelFormat::kRGB16: run(Layout<6, hi, 2 + hi, 4 + hi>()); return true;
    case PixelFormat::kRGBA16: run(Layout<8, hi, 2 + hi, 4 + hi>()); return true;
  }
  return false;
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
  out.storage.reset(new uint8_t[std::size_t(out.width) * out.height * 3]);  // every byte written below
  if (k == 2 && DownscaleBy2Simd(base, stride, f, out.width, out.height, out.storage.get())) {
    out.data = out.storage.get();  // 12 Mpx phone photos: 4000x3000 RGB8 13.4 -> 5.8 ms (speed.md, session 10)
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
    out.data = out.storage.get();
    return out;
  }
  if (DownscaleBlocks(base, stride, f, k, out.width, out.height, out.storage.get())) {
    out.data = out.storage.get();
    return out;
  }
  // The reference loop for k > 256 (64-bit sums, each pixel through the format's rule).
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
  out.data = out.storage.get();
  return out;
}

}  // namespace cranio
