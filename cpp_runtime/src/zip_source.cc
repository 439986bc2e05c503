// A bundle inside a .zip (docs/contract.md: "a bundle is a directory or a .zip of one"), as
// sdk/cranio/bundle.py's _ZipSource: manifest.json at the top level or in a single top-level folder;
// stored or deflated entries (zlib), CRC-32 checked; sizes bounded before inflating (no zip bombs).
#include <zlib.h>

#include <cerrno>
#include <cstdio>
#include <cstring>
#include <map>

#include "bundle.h"

namespace cranio {
namespace {

[[noreturn]] void Fail(const std::string& where, const std::string& problem) {
  throw Error(ErrorCode::kBundle, where + ": " + problem);
}

uint32_t U16(const uint8_t* p) { return uint32_t(p[0]) | uint32_t(p[1]) << 8; }
uint32_t U32(const uint8_t* p) { return U16(p) | U16(p + 2) << 16; }

struct Entry {
  uint64_t local_offset = 0, compressed = 0, size = 0;
  uint32_t method = 0, crc = 0, flags = 0;
};

class ZipSource : public BundleSource {
 public:
  ZipSource(std::string label, std::vector<uint8_t> data) : label_(std::move(label)), zip_(std::move(data)) {
    const std::size_t n = zip_.size();
    // End of central directory: the last "PK\5\6" within the final 64 KiB + 22 bytes.
    std::size_t eocd = std::string::npos;
    for (std::size_t i = n >= 22 ? n - 22 : 0; n >= 22; --i) {
      if (U32(&zip_[i]) == 0x06054b50) { eocd = i; break; }
      if (i == 0 || n - i > 65557) break;
    }
    if (eocd == std::string::npos) Fail(label_, "not a readable zip archive (no end of central directory)");
    const uint32_t count = U16(&zip_[eocd + 10]);
    const uint64_t cd_size = U32(&zip_[eocd + 12]), cd_off = U32(&zip_[eocd + 16]);
    if (count == 0xFFFF || cd_off == 0xFFFFFFFFu) Fail(label_, "not a readable zip archive (ZIP64 is not supported)");
    if (cd_off + cd_size > eocd) Fail(label_, "not a readable zip archive (central directory out of range)");
    std::size_t p = std::size_t(cd_off);
    for (uint32_t k = 0; k < count; ++k) {
      if (p + 46 > eocd || U32(&zip_[p]) != 0x02014b50) Fail(label_, "not a readable zip archive (bad central directory)");
      Entry e;
      e.flags = U16(&zip_[p + 8]);
      e.method = U16(&zip_[p + 10]);
      e.crc = U32(&zip_[p + 16]);
      e.compressed = U32(&zip_[p + 20]);
      e.size = U32(&zip_[p + 24]);
      const std::size_t name_len = U16(&zip_[p + 28]), extra = U16(&zip_[p + 30]), comment = U16(&zip_[p + 32]);
      e.local_offset = U32(&zip_[p + 42]);
      if (p + 46 + name_len + extra + comment > eocd) Fail(label_, "not a readable zip archive (bad central directory)");
      std::string name(reinterpret_cast<const char*>(&zip_[p + 46]), name_len);
      p += 46 + name_len + extra + comment;
      if (!name.empty() && name.back() != '/') entries_[name] = e;
    }
    // The entries' declared sizes bound what can ever be inflated (Read checks each stream against its
    // size), so their sum is checked once, before anything is inflated.
    uint64_t total = 0;
    for (const auto& kv : entries_) total += kv.second.size;
    if (total > kMaxBundleTotalBytes)
      Fail(label_, "zip entries add up to " + std::to_string(total) + " bytes uncompressed, more than the total limit of " +
                       std::to_string(kMaxBundleTotalBytes) + " bytes");
    if (entries_.count("manifest.json")) return;
    std::string found;
    int candidates = 0;
    for (const auto& kv : entries_) {
      const std::string& nm = kv.first;
      std::size_t slash = nm.find('/');
      if (slash != std::string::npos && nm.find('/', slash + 1) == std::string::npos &&
          nm.compare(slash, std::string::npos, "/manifest.json") == 0) {
        ++candidates;
        found = nm.substr(0, slash + 1);
      }
    }
    if (candidates != 1) Fail(label_, "no manifest.json at the top level or in a single top-level folder");
    prefix_ = found;
  }

  std::string Label() const override { return label_; }

  bool Read(const std::string& rel, uint64_t limit, std::vector<uint8_t>* out) const override {
    auto it = entries_.find(prefix_ + rel);
    if (it == entries_.end()) return false;
    const Entry& e = it->second;
    if (e.size > limit)
      Fail(rel, "is " + std::to_string(e.size) + " bytes in the zip, more than expected (" + std::to_string(limit) + ")");
    if (e.flags & 1) Fail(rel, "is encrypted in the zip");
    const std::size_t lo = std::size_t(e.local_offset);
    if (lo + 30 > zip_.size() || U32(&zip_[lo]) != 0x04034b50) Fail(rel, "bad local header in the zip");
    const std::size_t data = lo + 30 + U16(&zip_[lo + 26]) + U16(&zip_[lo + 28]);
    if (data > zip_.size() || e.compressed > zip_.size() - data) Fail(rel, "compressed data runs past the end of the zip");
    const uint8_t* src = &zip_[data];
    out->assign(std::size_t(e.size), 0);
    if (e.method == 0) {
      if (e.compressed != e.size) Fail(rel, "stored entry sizes disagree in the zip");
      if (e.size) std::memcpy(out->data(), src, std::size_t(e.size));
    } else if (e.method == 8) {
      z_stream zs{};
      if (inflateInit2(&zs, -MAX_WBITS) != Z_OK) Fail(rel, "zlib initialisation failed");
      zs.next_in = const_cast<Bytef*>(src);
      zs.avail_in = uInt(e.compressed);
      uint8_t extra_byte;
      zs.next_out = out->empty() ? &extra_byte : out->data();
      zs.avail_out = out->empty() ? 1 : uInt(out->size());
      int rc = inflate(&zs, Z_FINISH);
      uint64_t produced = zs.total_out;
      if (rc == Z_OK || rc == Z_BUF_ERROR) {
        // Output space ran out before the stream ended: it decompresses to more than the header says.
        uint8_t probe;
        zs.next_out = &probe;
        zs.avail_out = 1;
        int rc2 = inflate(&zs, Z_FINISH);
        inflateEnd(&zs);
        if (zs.total_out > produced || rc2 != Z_STREAM_END)
          Fail(rel, (zs.total_out > produced ? "decompresses to more than " + std::to_string(e.size) + " bytes"
                                             : std::string("truncated or corrupt deflate data in the zip")));
      } else {
        inflateEnd(&zs);
        if (rc != Z_STREAM_END) Fail(rel, std::string("corrupt deflate data in the zip (") + (zs.msg ? zs.msg : "zlib error") + ")");
      }
      if (produced != e.size) Fail(rel, "decompressed size disagrees with the zip header");
    } else {
      Fail(rel, "uses zip compression method " + std::to_string(e.method) + " (only stored and deflate are supported)");
    }
    uLong crc = crc32(0L, Z_NULL, 0);
    crc = crc32(crc, out->empty() ? reinterpret_cast<const Bytef*>("") : out->data(), uInt(out->size()));
    if (uint32_t(crc) != e.crc) Fail(rel, "CRC-32 mismatch in the zip (corrupt archive)");
    return true;
  }

 private:
  std::string label_, prefix_;
  std::vector<uint8_t> zip_;
  std::map<std::string, Entry> entries_;
};

}  // namespace

std::unique_ptr<BundleSource> ZipFileSource(const std::string& path) {
  FILE* f = std::fopen(path.c_str(), "rb");
  if (!f) Fail(path, std::string("not a readable zip archive (") + std::strerror(errno) + ")");
  std::vector<uint8_t> data;
  uint8_t buf[1 << 16];
  std::size_t n;
  while ((n = std::fread(buf, 1, sizeof buf, f)) > 0) {
    data.insert(data.end(), buf, buf + n);
    if (data.size() > (uint64_t(4) << 30)) {
      std::fclose(f);
      Fail(path, "zip archive larger than 4 GiB (ZIP64 is not supported)");
    }
  }
  std::fclose(f);
  return std::make_unique<ZipSource>(path, std::move(data));
}

std::unique_ptr<BundleSource> ZipMemorySource(std::string label, std::vector<uint8_t> zip) {
  return std::make_unique<ZipSource>(std::move(label), std::move(zip));
}

}  // namespace cranio
