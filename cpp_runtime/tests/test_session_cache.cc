// The session cache (src/session_cache.h): the key text and CPU signature as Python's cranio.session writes
// them (tests/test_session_cache.py checks the same strings), and miss / hit / bad entry / unwritable
// directory on the fixture bundle, each giving the uncached predictor's numbers.
#include <gtest/gtest.h>

#include <sys/utsname.h>

#include <random>

#include "session_cache.h"
#include "test_util.h"

using namespace cranio_test;

namespace {

std::string Machine() {
  struct utsname u;
  uname(&u);
  return u.machine;
}

fs::path TempDir() {
  char tmpl[] = "/tmp/cranio_cache_test_XXXXXX";
  return fs::path(mkdtemp(tmpl));
}

std::vector<float> PredictOnce(const cranio::PredictorOptions& o, const std::vector<uint8_t>& rgb, int w, int h,
                       std::map<std::string, std::string>* events) {
  auto p = cranio::Predictor::Create(o);
  auto faces = p->Predict(cranio::ImageView::RGB(rgb.data(), w, h));
  std::vector<float> out;
  for (const auto& f : faces) {
    out.insert(out.end(), f.landmarks.begin(), f.landmarks.end());
    out.insert(out.end(), f.skull_coeffs.begin(), f.skull_coeffs.end());
    out.insert(out.end(), f.skull.vertices.begin(), f.skull.vertices.end());
  }
  *events = p->session_cache_events();
  return out;
}

std::vector<uint8_t> Image(int w, int h) {  // as test_predictor.cc's GreyImage: the fixture finds 3 faces
  std::mt19937 g(7);
  std::vector<uint8_t> v(std::size_t(w) * h * 3);
  for (auto& x : v) x = uint8_t(100 + g() % 50);
  return v;
}

}  // namespace

TEST(SessionCache, KeyTextAndCpuSignatureAsPython) {
  EXPECT_EQ(cranio::CacheKeyText("ab", "1.29.0", 2, "x86_64:avx"),
            "cranio-session-cache 1\nmodel_sha256 ab\nonnxruntime 1.29.0\ngraph_optimization_level all\n"
            "intra_op_num_threads 2\ncpu x86_64:avx\n");
  fs::path d = TempDir();
  const std::string x86 = "processor\t: 0\nflags\t\t: fpu sse2 avx2 avx fma hypervisor avx512f\n\nprocessor\t: 1\nflags\t: fpu\n";
  WriteBytes(d / "x86", std::vector<uint8_t>(x86.begin(), x86.end()));
  EXPECT_EQ(cranio::CpuSignature((d / "x86").string()), Machine() + ":avx,avx2,avx512f,fma");
  const std::string arm = "processor\t: 0\nFeatures\t: fp asimd evtstrm aes asimddp sve\n";
  WriteBytes(d / "arm", std::vector<uint8_t>(arm.begin(), arm.end()));
  EXPECT_EQ(cranio::CpuSignature((d / "arm").string()), Machine() + ":asimd,asimddp,fp,sve");
  EXPECT_EQ(cranio::CpuSignature((d / "missing").string()), "");
  const std::string none = "processor : 0\n";
  WriteBytes(d / "none", std::vector<uint8_t>(none.begin(), none.end()));
  EXPECT_EQ(cranio::CpuSignature((d / "none").string()), "");
  EXPECT_TRUE(cranio::IsOrtFormat({0, 0, 0, 0, 'O', 'R', 'T', 'M'}));
  EXPECT_FALSE(cranio::IsOrtFormat({0x08, 0x07, 0x12}));
  fs::remove_all(d);
}

TEST(SessionCache, MissHitBadEntryAndUnwritableDirectory) {
  if (cranio::CpuSignature().empty()) GTEST_SKIP() << "no /proc/cpuinfo flags: the cache is off here";
  BundleCopy b;
  const int w = 640, h = 480;
  const std::vector<uint8_t> rgb = Image(w, h);
  cranio::PredictorOptions o = b.Options();
  o.max_faces = 0;
  std::map<std::string, std::string> ev;
  const std::vector<float> ref = PredictOnce(o, rgb, w, h, &ev);
  ASSERT_GT(ref.size(), 3u * 468 * 3);
  EXPECT_TRUE(ev.empty());

  fs::path d = TempDir();
  o.session_cache_dir = (d / "c").string();
  EXPECT_EQ(PredictOnce(o, rgb, w, h, &ev), ref);
  ASSERT_FALSE(ev.empty());
  for (const auto& kv : ev) EXPECT_EQ(kv.second, "miss") << kv.first;
  EXPECT_EQ(PredictOnce(o, rgb, w, h, &ev), ref);
  for (const auto& kv : ev) EXPECT_EQ(kv.second, "hit") << kv.first;

  // one flipped byte in every cached graph: all detected, rewritten, the same numbers, then hits again
  for (const auto& e : fs::directory_iterator(d / "c"))
    if (e.path().extension() == ".onnx") {
      std::vector<uint8_t> bytes = ReadBytes(e.path());
      bytes[bytes.size() / 2] ^= 0x20;
      WriteBytes(e.path(), bytes);
    }
  EXPECT_EQ(PredictOnce(o, rgb, w, h, &ev), ref);
  for (const auto& kv : ev) EXPECT_EQ(kv.second, "rewritten") << kv.first;
  EXPECT_EQ(PredictOnce(o, rgb, w, h, &ev), ref);
  for (const auto& kv : ev) EXPECT_EQ(kv.second, "hit") << kv.first;

  // a regular file where the directory should be: off, the same numbers
  WriteBytes(d / "file", {1});
  o.session_cache_dir = (d / "file" / "c").string();
  testing::internal::CaptureStderr();
  EXPECT_EQ(PredictOnce(o, rgb, w, h, &ev), ref);
  const std::string err = testing::internal::GetCapturedStderr();
  EXPECT_NE(err.find("cranio: warning: session_cache_dir"), std::string::npos) << err;
  EXPECT_EQ(err.find("warning", err.find("warning") + 1), std::string::npos) << "one warning: " << err;
  for (const auto& kv : ev) EXPECT_EQ(kv.second, "off") << kv.first;
  fs::remove_all(d);
}
