// C ABI: status codes and error strings for every misuse; results reachable through accessors only.
#include <gtest/gtest.h>

#include <cstring>
#include <string>
#include <vector>

#include "cranio/cranio_c.h"
#include "test_util.h"

using namespace cranio_test;

TEST(CApi, NullArgumentsAreErrorsNotCrashes) {
  cranio_predictor* p = reinterpret_cast<cranio_predictor*>(0x1);
  EXPECT_EQ(cranio_predictor_create(nullptr, &p), CRANIO_ERROR_INVALID_ARGUMENT);
  EXPECT_EQ(p, nullptr);
  EXPECT_NE(std::string(cranio_last_error()).find("options is NULL"), std::string::npos);
  EXPECT_EQ(cranio_predictor_create(nullptr, nullptr), CRANIO_ERROR_INVALID_ARGUMENT);
  cranio_result* r = nullptr;
  EXPECT_EQ(cranio_predict(nullptr, nullptr, &r), CRANIO_ERROR_INVALID_ARGUMENT);
  EXPECT_EQ(cranio_options_set_num_threads(nullptr, 1), CRANIO_ERROR_INVALID_ARGUMENT);
  EXPECT_EQ(cranio_result_num_faces(nullptr), 0);
  EXPECT_EQ(cranio_result_landmarks(nullptr, 0, nullptr), nullptr);
  cranio_result_destroy(nullptr);
  cranio_predictor_destroy(nullptr);
  cranio_options_destroy(nullptr);
  EXPECT_STREQ(cranio_version(), "0.1.0");
}

TEST(CApi, OptionSettersValidate) {
  cranio_options* o = cranio_options_create();
  ASSERT_NE(o, nullptr);
  EXPECT_EQ(cranio_options_set_num_threads(o, 0), CRANIO_ERROR_INVALID_ARGUMENT);
  EXPECT_NE(std::string(cranio_last_error()).find("num_threads"), std::string::npos);
  EXPECT_EQ(cranio_options_set_score_threshold(o, 2.0f), CRANIO_ERROR_INVALID_ARGUMENT);
  EXPECT_EQ(cranio_options_set_presence_threshold(o, NAN), CRANIO_ERROR_INVALID_ARGUMENT);
  EXPECT_EQ(cranio_options_set_sex(o, -1), CRANIO_ERROR_INVALID_ARGUMENT);
  EXPECT_EQ(cranio_options_set_max_faces(o, -2), CRANIO_ERROR_INVALID_ARGUMENT);
  EXPECT_EQ(cranio_options_set_bundle_path(o, nullptr), CRANIO_ERROR_INVALID_ARGUMENT);
  EXPECT_EQ(cranio_options_set_max_faces(o, 2), CRANIO_OK);
  EXPECT_EQ(cranio_options_set_sex(o, 3), CRANIO_ERROR_INVALID_ARGUMENT);
  EXPECT_NE(std::string(cranio_last_error()).find("CRANIO_SEX_MALE"), std::string::npos);
  EXPECT_EQ(cranio_options_set_sex(o, CRANIO_SEX_MALE), CRANIO_OK);
  cranio_options_destroy(o);
}

TEST(CApi, BadBundleGivesBundleError) {
  cranio_options* o = cranio_options_create();
  cranio_options_set_bundle_path(o, "/nonexistent/bundle");
  cranio_predictor* p = nullptr;
  EXPECT_EQ(cranio_predictor_create(o, &p), CRANIO_ERROR_BUNDLE);
  EXPECT_EQ(p, nullptr);
  EXPECT_NE(std::string(cranio_last_error()).find("bundle not found"), std::string::npos);
  cranio_options_destroy(o);
}

TEST(CApi, CreateFromMemoryChecksTheZip) {
  cranio_options* o = cranio_options_create();
  cranio_predictor* p = reinterpret_cast<cranio_predictor*>(0x1);
  const char junk[] = "not a zip";
  EXPECT_EQ(cranio_predictor_create_from_memory(o, junk, sizeof junk, &p), CRANIO_ERROR_BUNDLE);
  EXPECT_EQ(p, nullptr);
  EXPECT_NE(std::string(cranio_last_error()).find("bundle.zip (in memory): not a readable zip archive"),
            std::string::npos) << cranio_last_error();
  EXPECT_EQ(cranio_predictor_create_from_memory(o, nullptr, 5, &p), CRANIO_ERROR_INVALID_ARGUMENT);
  EXPECT_EQ(cranio_predictor_create_from_memory(nullptr, junk, sizeof junk, &p), CRANIO_ERROR_INVALID_ARGUMENT);
  cranio_options_destroy(o);
}

TEST(CApi, PredictAndAccessors) {
  cranio_options* o = cranio_options_create();
  cranio_options_set_bundle_path(o, FixtureBundle().c_str());
  cranio_options_set_max_faces(o, 0);
  cranio_predictor* p = nullptr;
  ASSERT_EQ(cranio_predictor_create(o, &p), CRANIO_OK) << cranio_last_error();
  cranio_options_destroy(o);  // the predictor keeps its own copy
  EXPECT_STREQ(cranio_predictor_bundle_name(p), "test-fixture");

  // BGRA with padding, as an Android Bitmap hands it over.
  const int W = 96, H = 64;
  const size_t stride = W * 4 + 16;
  std::vector<uint8_t> px(stride * H, 130);
  cranio_image img{px.data(), W, H, stride, CRANIO_PIXEL_BGRA8};
  cranio_result* r = nullptr;
  ASSERT_EQ(cranio_predict(p, &img, &r), CRANIO_OK) << cranio_last_error();
  ASSERT_EQ(cranio_result_num_faces(r), 3);
  EXPECT_EQ(cranio_result_image_width(r), W);
  int32_t n = 0;
  ASSERT_NE(cranio_result_landmarks(r, 0, &n), nullptr);
  EXPECT_EQ(n, 468 * 3);
  ASSERT_NE(cranio_result_skull_coeffs(r, 2, &n), nullptr);
  EXPECT_EQ(n, 50);
  int32_t nv = 0, nt = 0, np = 0;
  EXPECT_NE(cranio_result_skull_vertices(r, 1, &nv), nullptr);
  EXPECT_NE(cranio_result_skull_faces(r, &nt), nullptr);
  EXPECT_NE(cranio_result_skull_parts(r, &np), nullptr);
  EXPECT_EQ(nv, np);
  EXPECT_GT(nt, 0);
  EXPECT_NE(cranio_result_box(r, 0), nullptr);
  EXPECT_GT(cranio_result_score(r, 0), 0.5f);
  EXPECT_NE(cranio_result_face_rotation(r, 0), nullptr);
  EXPECT_GT(cranio_result_face_scale(r, 0), 0.0f);
  // Out-of-range face index: NULL and a message, no crash.
  EXPECT_EQ(cranio_result_landmarks(r, 3, &n), nullptr);
  EXPECT_NE(std::string(cranio_last_error()).find("face index 3 out of range (3 faces)"), std::string::npos);
  EXPECT_EQ(cranio_result_box(r, -1), nullptr);
  EXPECT_EQ(cranio_result_save_skull(r, 0, "/nonexistent_dir/x.obj"), CRANIO_ERROR_RUNTIME);
  EXPECT_EQ(cranio_result_save_skull(r, 0, "x.unknown"), CRANIO_ERROR_INVALID_ARGUMENT);
  cranio_result_destroy(r);

  // Bad images: clear image errors.
  cranio_image bad{nullptr, W, H, 0, CRANIO_PIXEL_RGB8};
  EXPECT_EQ(cranio_predict(p, &bad, &r), CRANIO_ERROR_IMAGE);
  EXPECT_EQ(r, nullptr);
  EXPECT_NE(std::string(cranio_last_error()).find("null"), std::string::npos);
  cranio_image fmt{px.data(), W, H, 0, 99};
  EXPECT_EQ(cranio_predict(p, &fmt, &r), CRANIO_ERROR_IMAGE);
  cranio_image stride_bad{px.data(), W, H, 10, CRANIO_PIXEL_RGBA8};
  EXPECT_EQ(cranio_predict(p, &stride_bad, &r), CRANIO_ERROR_IMAGE);

  // No face: OK with zero faces.
  std::vector<uint8_t> black(W * H * 3, 0);
  cranio_image none{black.data(), W, H, 0, CRANIO_PIXEL_RGB8};
  ASSERT_EQ(cranio_predict(p, &none, &r), CRANIO_OK);
  EXPECT_EQ(cranio_result_num_faces(r), 0);
  EXPECT_EQ(cranio_result_skull_faces(r, &nt), nullptr);
  cranio_result_destroy(r);
  cranio_predictor_destroy(p);
}

// Issue #14: hostile bundles and options come back as a status and a message, never a signal.
TEST(CApi, HostileBundleAndOptionsReturnStatuses) {
  cranio_options* o = cranio_options_create();
  EXPECT_EQ(cranio_options_set_num_threads(o, 1000000000), CRANIO_ERROR_INVALID_ARGUMENT);
  EXPECT_NE(std::string(cranio_last_error()).find("num_threads must be an integer in [1, 256]"), std::string::npos);
  EXPECT_EQ(cranio_options_set_num_threads(o, 256), CRANIO_OK);
  BundleCopy nested;
  std::string deep = "{\"a\": " + std::string(200000, '[') + std::string(200000, ']') + "}";
  WriteBytes(nested.path() / "manifest.json", std::vector<uint8_t>(deep.begin(), deep.end()));
  cranio_options_set_bundle_path(o, nested.path().c_str());
  cranio_predictor* p = nullptr;
  EXPECT_EQ(cranio_predictor_create(o, &p), CRANIO_ERROR_BUNDLE);
  EXPECT_EQ(p, nullptr);
  EXPECT_NE(std::string(cranio_last_error()).find("nested more than 64 levels deep"), std::string::npos) << cranio_last_error();

  BundleCopy external;  // skull_decoder.onnx with an initializer in external data, checksum refreshed
  auto model = ReadBytes(external.path() / "skull_decoder.onnx");
  const std::vector<uint8_t> extra = {0x3a, 0x13, 0x2a, 0x11, 0x08, 0x01, 0x10, 0x01, 0x42, 0x01, 'w', 0x6a, 0x06,
                                      0x0a, 0x01, 'x', 0x12, 0x01, 'y', 0x70, 0x01};
  model.insert(model.end(), extra.begin(), extra.end());
  WriteBytes(external.path() / "skull_decoder.onnx", model);
  external.RefreshChecksum("skull_decoder.onnx");
  cranio_options_set_bundle_path(o, external.path().c_str());
  EXPECT_EQ(cranio_predictor_create(o, &p), CRANIO_ERROR_BUNDLE);
  EXPECT_NE(std::string(cranio_last_error()).find("model 'skull_decoder' keeps tensor 'w' in ONNX external data"),
            std::string::npos) << cranio_last_error();
  cranio_options_destroy(o);
}
