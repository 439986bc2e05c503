#include <gtest/gtest.h>

#include <cstdio>
#include <string>

#include "sha256.h"

using cranio::Sha256;
using cranio::Sha256Hex;

TEST(Sha256, NistVectors) {
  for (auto* f : {&cranio::Sha256HexEmbedded, &cranio::Sha256Hex}) {
    auto Sha256Hex = *f;
  EXPECT_EQ(Sha256Hex("", 0), "e3b0c44298fc1c149afbf4c8996fb92427ae41e4649b934ca495991b7852b855");
  EXPECT_EQ(Sha256Hex("abc", 3), "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad");
  std::string m = "abcdbcdecdefdefgefghfghighijhijkijkljklmklmnlmnomnopnopq";
  EXPECT_EQ(Sha256Hex(m.data(), m.size()), "248d6a61d20638b8e5c026930c3e6039a33ce45964ff2167f6ecedd419db06c1");
  std::string million(1000000, 'a');
  EXPECT_EQ(Sha256Hex(million.data(), million.size()),
            "cdc76e5c9914fb9281a1c7e284d73e67f1809a48a497200e046d39ccc7112cd0");
  }
  std::printf("Sha256Hex backend: %s\n", cranio::Sha256Backend());
}

TEST(Sha256, IncrementalUpdatesMatchOneShot) {
  std::string data;
  for (int i = 0; i < 1000; ++i) data.push_back(char(i * 131 + 7));
  const std::string want = Sha256Hex(data.data(), data.size());
  for (std::size_t step : {1u, 3u, 55u, 56u, 63u, 64u, 65u, 127u, 999u}) {
    Sha256 h;
    for (std::size_t i = 0; i < data.size(); i += step) h.Update(data.data() + i, std::min(step, data.size() - i));
    auto d = h.Final();
    static const char* hex = "0123456789abcdef";
    std::string got;
    for (uint8_t b : d) { got += hex[b >> 4]; got += hex[b & 15]; }
    EXPECT_EQ(got, want) << "step " << step;
  }
  // Padding boundaries: 55, 56 and 64 bytes (one vs two final blocks); values from Python's hashlib.
  EXPECT_EQ(Sha256Hex(std::string(55, 'x').data(), 55), "d5e285683cd4efc02d021a5c62014694958901005d6f71e89e0989fac77e4072");
  EXPECT_EQ(Sha256Hex(std::string(56, 'x').data(), 56), "04c26261370ee7541549d16dee320c723e3fd14671e66a099afe0a377c16888e");
  EXPECT_EQ(Sha256Hex(std::string(64, 'x').data(), 64), "7ce100971f64e7001e8fe5a51973ecdfe1ced42befe7ee8d5fd6219506b5393c");
}
