// SHA-256 (FIPS 180-4) for bundle verification. A small embedded implementation is always built (and
// tested against the NIST vectors): it is what Android and iOS builds use, where OpenSSL is not part of the
// public NDK/SDK. Where CMake finds OpenSSL (desktop/server), Sha256Hex uses its libcrypto instead,
// whose SHA-NI / ARMv8 code is ~8x faster (it dominates bundle load time).
#pragma once
#include <array>
#include <cstddef>
#include <cstdint>
#include <string>

namespace cranio {

class Sha256 {
 public:
  Sha256();
  void Update(const void* data, std::size_t size);
  std::array<uint8_t, 32> Final();

 private:
  void Block(const uint8_t* p);
  uint32_t h_[8];
  uint8_t buf_[64];
  std::size_t buf_len_ = 0;
  uint64_t total_ = 0;
};

std::string Sha256Hex(const void* data, std::size_t size);          // OpenSSL if built with it, else embedded
std::string Sha256HexEmbedded(const void* data, std::size_t size);  // always the embedded implementation
const char* Sha256Backend();                                         // "openssl" or "embedded"

}  // namespace cranio
