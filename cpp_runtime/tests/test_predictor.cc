// Predictor on the fixture bundle: faces found, zero faces is an empty result, options honoured,
// huge images mapped back by k, and Predict is safe to call from several threads at once.
#include <gtest/gtest.h>

#include <random>
#include <thread>

#include "cranio/cranio.h"
#include "result_json.h"
#include "test_util.h"

using namespace cranio_test;

namespace {

std::vector<uint8_t> GreyImage(int w, int h, unsigned seed = 7) {
  std::mt19937 g(seed);
  std::vector<uint8_t> v(std::size_t(w) * h * 3);
  for (auto& x : v) x = uint8_t(100 + g() % 50);
  return v;
}

std::unique_ptr<cranio::Predictor> Make(int max_faces = 1, float score = -1) {
  cranio::PredictorOptions cfg;
  cfg.bundle_path = FixtureBundle();
  cfg.max_faces = max_faces;
  cfg.score_threshold = score;
  return cranio::Predictor::Create(cfg);
}

}  // namespace

TEST(PredictorOptions, ValidateNamesTheField) {
  cranio::PredictorOptions c;
  c.bundle_path = "x";
  EXPECT_NO_THROW(c.Validate());
  auto bad = [](cranio::PredictorOptions c, const char* field) {
    try {
      c.Validate();
      ADD_FAILURE() << "no error for " << field;
    } catch (const cranio::Error& e) {
      EXPECT_EQ(e.code(), cranio::ErrorCode::kInvalidArgument);
      EXPECT_NE(std::string(e.what()).find(field), std::string::npos) << e.what();
    }
  };
  cranio::PredictorOptions d = c;
  d.num_threads = 0; bad(d, "num_threads");
  d = c; d.num_threads = 1000000000; bad(d, "num_threads must be an integer in [1, 256]");  // not std::bad_alloc
  d = c; d.score_threshold = 1.5f; bad(d, "score_threshold");
  d = c; d.presence_threshold = NAN; bad(d, "presence_threshold");
  d = c; d.max_faces = -1; bad(d, "max_faces");
  d = c; d.sex = static_cast<cranio::Sex>(7); bad(d, "sex");
  d = c; d.output_face_params = false; bad(d, "output_skull needs output_face_params");
  d = c; d.bundle_path = ""; bad(d, "bundle_path");
  EXPECT_NE(c.ToString().find("num_threads=1"), std::string::npos);
}

TEST(Predictor, FindsFacesWithAllFields) {
  auto p = Make(0);
  EXPECT_FLOAT_EQ(p->options().score_threshold, 0.5f);  // from the manifest
  auto img = GreyImage(640, 480);
  auto faces = p->Predict(cranio::ImageView::RGB(img.data(), 640, 480));
  ASSERT_EQ(faces.size(), 3u);
  EXPECT_GE(faces[0].score, faces[1].score);
  const auto& f = faces[0];
  EXPECT_EQ(f.landmarks.size(), 468u * 3);
  EXPECT_EQ(f.skull_coeffs.size(), 50u);
  EXPECT_EQ(f.face_params.shape.size(), 10u);
  EXPECT_EQ(f.face_params.expression.size(), 4u);
  EXPECT_EQ(f.skull.num_vertices(), f.skull.parts->size());
  EXPECT_GT(f.skull.num_faces(), 0u);
  EXPECT_LT(f.box[0], f.box[2]);
  EXPECT_GT(f.presence, 0.5f);
  // max_faces keeps the first (best) detections.
  auto one = Make(1)->Predict(cranio::ImageView::RGB(img.data(), 640, 480));
  ASSERT_EQ(one.size(), 1u);
  EXPECT_EQ(one[0].box, f.box);
  // The threshold option reaches the graph.
  EXPECT_EQ(Make(0, 0.85f)->Predict(cranio::ImageView::RGB(img.data(), 640, 480)).size(), 1u);
}

TEST(Predictor, LoadsFromMemory) {
  std::map<std::string, std::vector<uint8_t>> files;
  for (const auto& e : fs::directory_iterator(FixtureBundle())) files[e.path().filename().string()] = ReadBytes(e.path());
  cranio::PredictorOptions cfg;
  cfg.bundle_path = "assets/bundle";
  auto mem = cranio::Predictor::CreateFromMemory(cfg, files);
  auto img = GreyImage(64, 48);
  auto a = mem->Predict(cranio::ImageView::RGB(img.data(), 64, 48));
  auto b = Make()->Predict(cranio::ImageView::RGB(img.data(), 64, 48));
  ASSERT_EQ(a.size(), 1u);
  EXPECT_EQ(a[0].skull.vertices, b[0].skull.vertices);
  files.erase("face_fit.onnx");
  try {
    cranio::Predictor::CreateFromMemory(cfg, files);
    FAIL();
  } catch (const cranio::Error& e) {
    EXPECT_NE(std::string(e.what()).find("face_fit.onnx: listed in the manifest but missing"), std::string::npos);
  }
}

TEST(Predictor, NoFaceIsAnEmptyResult) {
  auto p = Make();
  std::vector<uint8_t> black(64 * 48 * 3, 0);
  EXPECT_TRUE(p->Predict(cranio::ImageView::RGB(black.data(), 64, 48)).empty());
}

TEST(Predictor, HugeImageOutputsAreInOriginalPixels) {
  auto p = Make();
  const int W = 4096, H = 300;  // k = 2
  std::vector<uint8_t> img(std::size_t(W) * H * 3, 120);
  std::vector<uint8_t> half(std::size_t(W / 2) * (H / 2) * 3, 120);
  auto big = p->Predict(cranio::ImageView::RGB(img.data(), W, H));
  auto small = p->Predict(cranio::ImageView::RGB(half.data(), W / 2, H / 2));
  ASSERT_EQ(big.size(), 1u);
  ASSERT_EQ(small.size(), 1u);
  for (int c = 0; c < 4; ++c) EXPECT_EQ(big[0].box[c], small[0].box[c] * 2.0f);
  EXPECT_EQ(big[0].landmarks[5], small[0].landmarks[5] * 2.0f);
  EXPECT_EQ(big[0].face_params.scale, small[0].face_params.scale * 2.0f);
  EXPECT_EQ(big[0].skull_coeffs, small[0].skull_coeffs);
}

TEST(Predictor, PredictIsThreadSafe) {
  auto p = Make(0);
  auto img = GreyImage(320, 240);
  auto want = p->Predict(cranio::ImageView::RGB(img.data(), 320, 240));
  ASSERT_FALSE(want.empty());
  std::vector<std::thread> threads;
  std::atomic<int> mismatches{0};
  for (int t = 0; t < 4; ++t)
    threads.emplace_back([&] {
      for (int i = 0; i < 10; ++i) {
        auto got = p->Predict(cranio::ImageView::RGB(img.data(), 320, 240));
        bool same = got.size() == want.size();
        for (std::size_t j = 0; same && j < got.size(); ++j)
          same = got[j].landmarks == want[j].landmarks && got[j].skull_coeffs == want[j].skull_coeffs &&
                 got[j].skull.vertices == want[j].skull.vertices;
        if (!same) ++mismatches;
      }
    });
  for (auto& t : threads) t.join();
  EXPECT_EQ(mismatches.load(), 0);
}

TEST(Predictor, BadImagesThrowImageErrors) {
  auto p = Make();
  EXPECT_THROW(p->Predict(cranio::ImageView::RGB(nullptr, 10, 10)), cranio::Error);
  uint8_t px[3] = {};
  EXPECT_THROW(p->Predict(cranio::ImageView::RGB(px, 0, 0)), cranio::Error);
}

TEST(Predictor, FullRangeNeedsItsModel) {
  BundleCopy b;
  ojson m = b.Manifest();
  m["models"].erase("detector_full");
  b.SetManifest(m);
  cranio::PredictorOptions cfg = b.Options();
  cfg.full_range = true;
  try {
    cranio::Predictor::Create(cfg);
    FAIL();
  } catch (const cranio::Error& e) {
    EXPECT_NE(std::string(e.what()).find("detector_full"), std::string::npos);
  }
}

TEST(Predictor, ResultJsonHasTheSchema) {
  auto p = Make();
  auto img = GreyImage(64, 48);
  auto faces = p->Predict(cranio::ImageView::RGB(img.data(), 64, 48));
  ASSERT_EQ(faces.size(), 1u);
  cranio_tools::FaceOutputs o;
  o.skull = "x.skull.obj";
  std::string j = cranio_tools::ResultJson(cranio_tools::ResultInput{"x.png", "image", 64, 48, ""}, p->bundle_info(), faces, {o});
  auto d = nlohmann::ordered_json::parse(j);
  EXPECT_EQ(d["schema"], "cranio.result");
  EXPECT_EQ(d["image_size"], nlohmann::ordered_json::array({64, 48}));
  EXPECT_EQ(d["faces"][0]["landmarks"].size(), 468u);
  EXPECT_EQ(d["faces"][0]["outputs"]["skull"], "x.skull.obj");
  // Floats round-trip exactly through the text.
  EXPECT_EQ(float(d["faces"][0]["skull_coeffs"][3].get<double>()), faces[0].skull_coeffs[3]);
  EXPECT_EQ(float(d["faces"][0]["landmarks"][100][1].get<double>()), faces[0].landmarks[301]);
}
