// The few draws of numpy's default_rng(seed) that the scan fit makes (sdk/cranio/scan_fit.py), reproduced
// bit for bit so both runtimes pick the same subsample and the same anchor starts: SeedSequence(seed)
// -> PCG64 (128-bit LCG, XSL-RR output), Generator.integers(n) (Lemire's bounded draw on 32 bits) and
// Generator.choice(n, size, replace=False) (Floyd's hash-set sampling or a tail shuffle, numpy's
// heuristic). Written from the published algorithms (O'Neill's PCG and seed_seq mixing, Lemire 2019)
// and checked against numpy's output in tests (cpp_runtime/tests/test_scan_fit.cc).
#pragma once

#include <cstdint>
#include <stdexcept>
#include <vector>

namespace cranio {
namespace numpy_rng {

// 128-bit unsigned arithmetic without __int128 (32-bit Android/iOS targets lack it).
struct U128 {
  uint64_t hi = 0, lo = 0;
};
inline U128 Add(U128 a, U128 b) {
  U128 r;
  r.lo = a.lo + b.lo;
  r.hi = a.hi + b.hi + (r.lo < a.lo ? 1 : 0);
  return r;
}
inline uint64_t MulHi64(uint64_t a, uint64_t b) {
  const uint64_t a0 = a & 0xffffffffu, a1 = a >> 32, b0 = b & 0xffffffffu, b1 = b >> 32;
  const uint64_t p00 = a0 * b0, p01 = a0 * b1, p10 = a1 * b0, p11 = a1 * b1;
  const uint64_t mid = (p00 >> 32) + (p01 & 0xffffffffu) + (p10 & 0xffffffffu);
  return p11 + (p01 >> 32) + (p10 >> 32) + (mid >> 32);
}
inline U128 Mul(U128 a, U128 b) {  // mod 2^128
  U128 r;
  r.lo = a.lo * b.lo;
  r.hi = MulHi64(a.lo, b.lo) + a.lo * b.hi + a.hi * b.lo;
  return r;
}

// numpy.random.SeedSequence(entropy).generate_state(n_words, uint32) for a non-negative integer entropy
// (pool size 4, no spawn key).
inline std::vector<uint32_t> SeedSequenceState(uint64_t entropy, int n_words) {
  std::vector<uint32_t> ent;
  if (entropy == 0) ent.push_back(0);
  for (uint64_t e = entropy; e > 0; e >>= 32) ent.push_back(uint32_t(e & 0xffffffffu));
  uint32_t hash_a = 0x43b0d7e5u;
  auto hashmix = [&](uint32_t v) {
    v ^= hash_a;
    hash_a *= 0x931e8875u;
    v *= hash_a;
    v ^= v >> 16;
    return v;
  };
  auto mix = [](uint32_t x, uint32_t y) {
    uint32_t r = 0xca01f9ddu * x - 0x4973f715u * y;
    r ^= r >> 16;
    return r;
  };
  uint32_t pool[4];
  for (int i = 0; i < 4; ++i) pool[i] = hashmix(i < int(ent.size()) ? ent[std::size_t(i)] : 0u);
  for (int s = 0; s < 4; ++s)
    for (int d = 0; d < 4; ++d)
      if (s != d) pool[d] = mix(pool[d], hashmix(pool[s]));
  for (std::size_t s = 4; s < ent.size(); ++s)
    for (int d = 0; d < 4; ++d) pool[d] = mix(pool[d], hashmix(ent[s]));
  std::vector<uint32_t> out(static_cast<std::size_t>(n_words));
  uint32_t hash_b = 0x8b51f9ddu;
  for (int i = 0; i < n_words; ++i) {
    uint32_t v = pool[i % 4];
    v ^= hash_b;
    hash_b *= 0x58f38dedu;
    v *= hash_b;
    v ^= v >> 16;
    out[std::size_t(i)] = v;
  }
  return out;
}

// numpy.random.default_rng(seed): PCG64 seeded through SeedSequence.
class Generator {
 public:
  explicit Generator(uint64_t seed) {
    std::vector<uint32_t> w = SeedSequenceState(seed, 8);
    auto u64 = [&](int i) { return uint64_t(w[std::size_t(2 * i)]) | uint64_t(w[std::size_t(2 * i + 1)]) << 32; };
    const U128 init{u64(0), u64(1)}, seq{u64(2), u64(3)};
    inc_ = U128{(seq.hi << 1) | (seq.lo >> 63), (seq.lo << 1) | 1u};
    state_ = U128{};
    Step();
    state_ = Add(state_, init);
    Step();
  }

  uint64_t Next64() {
    Step();
    const uint64_t x = state_.hi ^ state_.lo;
    const unsigned rot = unsigned(state_.hi >> 58);
    return (x >> rot) | (x << ((64u - rot) & 63u));
  }
  // Two 32-bit halves per 64-bit draw, low half first (numpy's pcg64_next32).
  uint32_t Next32() {
    if (has32_) {
      has32_ = false;
      return half_;
    }
    const uint64_t n = Next64();
    has32_ = true;
    half_ = uint32_t(n >> 32);
    return uint32_t(n & 0xffffffffu);
  }

  // An integer in [0, rng] (numpy's random_bounded_uint64 without masking).
  uint64_t Bounded(uint64_t rng) {
    if (rng == 0) return 0;
    if (rng <= 0xffffffffu) {
      if (rng == 0xffffffffu) return Next32();
      const uint32_t excl = uint32_t(rng) + 1u;
      uint64_t m = uint64_t(Next32()) * excl;
      uint32_t left = uint32_t(m & 0xffffffffu);
      if (left < excl) {
        const uint32_t threshold = (0xffffffffu - uint32_t(rng)) % excl;
        while (left < threshold) {
          m = uint64_t(Next32()) * excl;
          left = uint32_t(m & 0xffffffffu);
        }
      }
      return m >> 32;
    }
    if (rng == ~uint64_t(0)) return Next64();
    const uint64_t excl = rng + 1;
    uint64_t x = Next64();
    uint64_t hi = MulHi64(x, excl), lo = x * excl;
    if (lo < excl) {
      const uint64_t threshold = (~uint64_t(0) - rng) % excl;
      while (lo < threshold) {
        x = Next64();
        hi = MulHi64(x, excl);
        lo = x * excl;
      }
    }
    return hi;
  }

  // Generator.integers(n): one draw in [0, n).
  int64_t Integers(int64_t n) {
    if (n <= 0) throw std::invalid_argument("integers: high <= 0");
    return int64_t(Bounded(uint64_t(n - 1)));
  }

  // Generator.choice(pop, size, replace=False) (shuffle=True) as a set: the indices, in numpy's order.
  std::vector<int64_t> ChoiceWithoutReplacement(int64_t pop, int64_t size) {
    if (size < 0 || size > pop) throw std::invalid_argument("choice: cannot take a larger sample than the population");
    std::vector<int64_t> out;
    if (pop > 10000 && size > pop / 50) {  // tail shuffle of the last `size` slots
      std::vector<int64_t> idx(static_cast<std::size_t>(pop));
      for (int64_t i = 0; i < pop; ++i) idx[std::size_t(i)] = i;
      const int64_t first = pop - size > 1 ? pop - size : 1;
      for (int64_t i = pop - 1; i >= first; --i) {
        const int64_t j = int64_t(Bounded(uint64_t(i)));
        std::swap(idx[std::size_t(i)], idx[std::size_t(j)]);
      }
      out.assign(idx.begin() + (pop - size), idx.end());
      return out;
    }
    // Floyd's algorithm with an open-addressing hash set of a power-of-two size > 1.2 * size
    out.resize(std::size_t(size));
    uint64_t set_size = uint64_t(1.2 * double(size));
    uint64_t mask = set_size;
    for (int s = 1; s < 64; s <<= 1) mask |= mask >> s;
    std::vector<uint64_t> set(static_cast<std::size_t>(mask + 1), ~uint64_t(0));
    for (int64_t j = pop - size; j < pop; ++j) {
      const uint64_t val = Bounded(uint64_t(j));
      uint64_t loc = val & mask;
      while (set[std::size_t(loc)] != ~uint64_t(0) && set[std::size_t(loc)] != val) loc = (loc + 1) & mask;
      if (set[std::size_t(loc)] == ~uint64_t(0)) {
        set[std::size_t(loc)] = val;
        out[std::size_t(j - pop + size)] = int64_t(val);
      } else {
        loc = uint64_t(j) & mask;
        while (set[std::size_t(loc)] != ~uint64_t(0)) loc = (loc + 1) & mask;
        set[std::size_t(loc)] = uint64_t(j);
        out[std::size_t(j - pop + size)] = j;
      }
    }
    // numpy then shuffles these in place; callers here sort them, so the shuffle is left out.
    return out;
  }

 private:
  void Step() {
    static const U128 kMult{0x2360ED051FC65DA4ull, 0x4385DF649FCCF645ull};
    state_ = Add(Mul(state_, kMult), inc_);
  }
  U128 state_, inc_;
  bool has32_ = false;
  uint32_t half_ = 0;
};

}  // namespace numpy_rng
}  // namespace cranio
