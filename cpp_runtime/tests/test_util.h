// Helpers shared by the gtest units: a private copy of the fixture bundle per test, manifest edits.
#pragma once

#include <gtest/gtest.h>

#include <cstdio>
#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <string>
#include <vector>

#include <nlohmann/json.hpp>

#include "cranio/cranio.h"
#include "sha256.h"

namespace cranio_test {

namespace fs = std::filesystem;
using ojson = nlohmann::ordered_json;

inline std::string FixtureBundle() {
  const char* p = std::getenv("CRANIO_FIXTURE_BUNDLE");
  return p ? p : "";
}

inline std::vector<uint8_t> ReadBytes(const fs::path& p) {
  std::ifstream f(p, std::ios::binary);
  return std::vector<uint8_t>((std::istreambuf_iterator<char>(f)), std::istreambuf_iterator<char>());
}

inline void WriteBytes(const fs::path& p, const std::vector<uint8_t>& b) {
  std::ofstream f(p, std::ios::binary | std::ios::trunc);
  f.write(reinterpret_cast<const char*>(b.data()), std::streamsize(b.size()));
}

// A fresh copy of the fixture bundle in a temp dir, removed on destruction.
class BundleCopy {
 public:
  BundleCopy() {
    std::string src = FixtureBundle();
    if (src.empty()) throw std::runtime_error("CRANIO_FIXTURE_BUNDLE is not set (run through ctest)");
    char tmpl[] = "/tmp/cranio_test_XXXXXX";
    dir_ = mkdtemp(tmpl);
    fs::copy(src, dir_ / "b", fs::copy_options::recursive);
  }
  ~BundleCopy() { std::error_code ec; fs::remove_all(dir_, ec); }
  fs::path path() const { return dir_ / "b"; }
  // A predictor config that loads this copy (defaults otherwise).
  cranio::PredictorOptions Options() const {
    cranio::PredictorOptions c;
    c.bundle_path = path().string();
    return c;
  }
  ojson Manifest() const {
    std::ifstream f(path() / "manifest.json");
    return ojson::parse(f);
  }
  void SetManifest(const ojson& m) const {
    std::ofstream f(path() / "manifest.json", std::ios::trunc);
    f << m.dump(1);
  }
  // Recompute one file's sha256/bytes in the manifest (to get past the checksum to later checks).
  void RefreshChecksum(const std::string& rel) const {
    auto b = ReadBytes(path() / rel);
    ojson m = Manifest();
    for (auto& f : m["files"])
      if (f["path"] == rel) {
        f["sha256"] = cranio::Sha256Hex(b.data(), b.size());
        f["bytes"] = b.size();
      }
    SetManifest(m);
  }

 private:
  fs::path dir_;
};

}  // namespace cranio_test
