// SHA-256 (FIPS 180-4). Embedded rather than OpenSSL so the runtime links the same way on Android and
// iOS, where the system crypto libraries are not part of the public NDK/SDK; tested against NIST vectors.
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

std::string Sha256Hex(const void* data, std::size_t size);

}  // namespace cranio
