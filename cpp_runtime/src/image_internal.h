// Internals of PrepareImage (image.cc) that the unit tests reach: the name of the vector kernel in use and
// a switch to force the portable loops, so tests/test_image.cc can hold both against the block rule.
#pragma once

#include <cstdint>

namespace cranio::detail {

// The contract's rounded block mean (sum + d / 2) / d for block sums sum <= 255 d (d = k * k, k <= 256) by
// a multiply and a shift instead of a division (a division per output byte was most of the k >= 3 time):
// with x = sum + d / 2 < 2^b, d <= 2^c, s = b + c and m = ceil(2^s / d), floor(x m / 2^s) == floor(x / d)
// because x (m d - 2^s) < x d < 2^s; x m < 2^48 fits 64 bits. tests/test_image.cc checks every sum for k <= 64.
class RoundedMean {
 public:
  explicit RoundedMean(uint32_t d) : half_(d / 2) {
    int b = 0, c = 0;
    while ((uint64_t(1) << b) <= uint64_t(255) * d + half_) ++b;
    while ((uint64_t(1) << c) < d) ++c;
    s_ = b + c;
    m_ = ((uint64_t(1) << s_) + d - 1) / d;
  }
  uint32_t operator()(uint32_t sum) const { return uint32_t(((uint64_t(sum) + half_) * m_) >> s_); }

 private:
  uint64_t m_ = 0;
  uint32_t half_;
  int s_ = 0;
};

// "ssse3" where PrepareImage's k = 2 downscale of 8-bit RGB/BGR/RGBA/BGRA runs the SSSE3 kernel (x86 with
// GCC/Clang and a CPU that has it), else "scalar" (every other build, arm64 included).
const char* DownscaleKernel();
// Tests only: false makes PrepareImage use the portable loops even where the vector kernel exists.
void SetDownscaleSimd(bool enabled);

}  // namespace cranio::detail
