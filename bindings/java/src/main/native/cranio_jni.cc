// JNI shim for org.cranio.CranioNative: each method calls one C ABI function (cranio_c.h) and turns a
// failing status into org.cranio.CranioException(status, cranio_last_error()). Nothing here re-implements
// the pipeline; the only extra is image-file decoding (cranio_io, the CLI's PNG/JPEG decoder with EXIF
// orientation), so predictFile / predictEncoded give exactly the CLI's and the Python runtime's pixels.
#include <jni.h>

#include <cstdint>
#include <cstring>
#include <exception>
#include <new>
#include <string>
#include <vector>

#include "cranio/cranio_c.h"
#include "image_io.h"

namespace {

void ThrowCranio(JNIEnv* env, int status, const std::string& message) {
  if (env->ExceptionCheck()) return;  // keep the first pending exception
  jclass cls = env->FindClass("org/cranio/CranioException");
  if (!cls) return;  // NoClassDefFoundError is pending
  jmethodID ctor = env->GetMethodID(cls, "<init>", "(ILjava/lang/String;)V");
  if (!ctor) return;
  jstring msg = env->NewStringUTF(message.c_str());
  if (!msg) return;
  auto ex = static_cast<jthrowable>(env->NewObject(cls, ctor, jint(status), msg));
  if (ex) env->Throw(ex);
}

// true (and a pending exception) when the C ABI call failed.
bool Failed(JNIEnv* env, cranio_status s) {
  if (s == CRANIO_OK) return false;
  ThrowCranio(env, s, cranio_last_error());
  return true;
}

// A C ABI accessor returned NULL: an error only if it set one (a bad handle or index).
void ThrowLast(JNIEnv* env) { ThrowCranio(env, CRANIO_ERROR_INVALID_ARGUMENT, cranio_last_error()); }

// Java strings cross as modified UTF-8; bundle paths and units are plain paths / ASCII.
class Utf {
 public:
  Utf(JNIEnv* env, jstring s) : env_(env), s_(s), c_(s ? env->GetStringUTFChars(s, nullptr) : nullptr) {}
  ~Utf() { if (c_) env_->ReleaseStringUTFChars(s_, c_); }
  const char* get() const { return c_; }
  bool failed() const { return s_ && !c_; }  // OutOfMemoryError pending
 private:
  JNIEnv* env_;
  jstring s_;
  const char* c_;
};

template <typename T> T* P(jlong h) { return reinterpret_cast<T*>(static_cast<intptr_t>(h)); }
template <typename T> jlong H(T* p) { return static_cast<jlong>(reinterpret_cast<intptr_t>(p)); }

jfloatArray Floats(JNIEnv* env, const float* data, jsize n) {
  jfloatArray a = env->NewFloatArray(n);
  if (a && n) env->SetFloatArrayRegion(a, 0, n, data);
  return a;
}

jlong Predict(JNIEnv* env, jlong predictor, const cranio_image& image) {
  cranio_result* r = nullptr;
  if (Failed(env, cranio_predict(P<const cranio_predictor>(predictor), &image, &r))) return 0;
  return H(r);
}

jlong PredictDecoded(JNIEnv* env, jlong predictor, const cranio_io::DecodedImage& img) {
  cranio_pixel_format f = CRANIO_PIXEL_RGB8;
  switch (img.format) {
    case cranio::PixelFormat::kGray8: f = CRANIO_PIXEL_GRAY8; break;
    case cranio::PixelFormat::kGray16: f = CRANIO_PIXEL_GRAY16; break;
    case cranio::PixelFormat::kRGB16: f = CRANIO_PIXEL_RGB16; break;
    default: f = CRANIO_PIXEL_RGB8; break;  // the decoder yields gray/RGB only (alpha stripped)
  }
  cranio_image view{img.pixels.data(), img.width, img.height, 0, f};
  return Predict(env, predictor, view);
}

// Decoder failures are image errors naming the file ("photo.png: truncated PNG ..."), as cranio-cli's.
template <typename F>
jlong Decoding(JNIEnv* env, F&& decode) {
  try {
    return decode();
  } catch (const std::bad_alloc&) {
    ThrowCranio(env, CRANIO_ERROR_OUT_OF_MEMORY, "out of memory decoding the image");
  } catch (const std::exception& e) {
    ThrowCranio(env, CRANIO_ERROR_IMAGE, e.what());
  }
  return 0;
}

}  // namespace

#define JNI_FN(ret, name) extern "C" JNIEXPORT ret JNICALL Java_org_cranio_CranioNative_##name

JNI_FN(jstring, version)(JNIEnv* env, jclass) { return env->NewStringUTF(cranio_version()); }

// --- options ---------------------------------------------------------------------------------------
JNI_FN(jlong, optionsCreate)(JNIEnv* env, jclass) {
  cranio_options* o = cranio_options_create();
  if (!o) ThrowCranio(env, CRANIO_ERROR_OUT_OF_MEMORY, "out of memory");
  return H(o);
}
JNI_FN(void, optionsDestroy)(JNIEnv*, jclass, jlong o) { cranio_options_destroy(P<cranio_options>(o)); }
JNI_FN(void, optionsSetBundlePath)(JNIEnv* env, jclass, jlong o, jstring path) {
  Utf p(env, path);
  if (!p.failed()) Failed(env, cranio_options_set_bundle_path(P<cranio_options>(o), p.get()));
}
JNI_FN(void, optionsSetNumThreads)(JNIEnv* env, jclass, jlong o, jint v) {
  Failed(env, cranio_options_set_num_threads(P<cranio_options>(o), v));
}
JNI_FN(void, optionsSetScoreThreshold)(JNIEnv* env, jclass, jlong o, jfloat v) {
  Failed(env, cranio_options_set_score_threshold(P<cranio_options>(o), v));
}
JNI_FN(void, optionsSetPresenceThreshold)(JNIEnv* env, jclass, jlong o, jfloat v) {
  Failed(env, cranio_options_set_presence_threshold(P<cranio_options>(o), v));
}
JNI_FN(void, optionsSetMaxFaces)(JNIEnv* env, jclass, jlong o, jint v) {
  Failed(env, cranio_options_set_max_faces(P<cranio_options>(o), v));
}
JNI_FN(void, optionsSetFullRange)(JNIEnv* env, jclass, jlong o, jboolean v) {
  Failed(env, cranio_options_set_full_range(P<cranio_options>(o), v ? 1 : 0));
}
JNI_FN(void, optionsSetFallback)(JNIEnv* env, jclass, jlong o, jboolean v) {
  Failed(env, cranio_options_set_fallback(P<cranio_options>(o), v ? 1 : 0));
}
JNI_FN(void, optionsSetRecrop)(JNIEnv* env, jclass, jlong o, jboolean v) {
  Failed(env, cranio_options_set_recrop(P<cranio_options>(o), v ? 1 : 0));
}
JNI_FN(void, optionsSetRefineLandmarks)(JNIEnv* env, jclass, jlong o, jboolean v) {
  Failed(env, cranio_options_set_refine_landmarks(P<cranio_options>(o), v ? 1 : 0));
}
JNI_FN(void, optionsSetSex)(JNIEnv* env, jclass, jlong o, jint v) {
  Failed(env, cranio_options_set_sex(P<cranio_options>(o), v));
}
JNI_FN(void, optionsSetOutputFaceParams)(JNIEnv* env, jclass, jlong o, jboolean v) {
  Failed(env, cranio_options_set_output_face_params(P<cranio_options>(o), v ? 1 : 0));
}
JNI_FN(void, optionsSetOutputSkull)(JNIEnv* env, jclass, jlong o, jboolean v) {
  Failed(env, cranio_options_set_output_skull(P<cranio_options>(o), v ? 1 : 0));
}
JNI_FN(void, optionsSetSessionCacheDir)(JNIEnv* env, jclass, jlong o, jstring dir) {
  Utf d(env, dir);
  if (!d.failed()) Failed(env, cranio_options_set_session_cache_dir(P<cranio_options>(o), d.get()));
}

// --- predictor -------------------------------------------------------------------------------------
JNI_FN(jlong, predictorCreate)(JNIEnv* env, jclass, jlong o) {
  cranio_predictor* p = nullptr;
  if (Failed(env, cranio_predictor_create(P<const cranio_options>(o), &p))) return 0;
  return H(p);
}
JNI_FN(jlong, predictorCreateFromMemory)(JNIEnv* env, jclass, jlong o, jbyteArray zip) {
  jsize n = env->GetArrayLength(zip);
  jbyte* bytes = env->GetByteArrayElements(zip, nullptr);
  if (!bytes) return 0;  // OutOfMemoryError pending
  cranio_predictor* p = nullptr;
  cranio_status s = cranio_predictor_create_from_memory(P<const cranio_options>(o), bytes, size_t(n), &p);
  env->ReleaseByteArrayElements(zip, bytes, JNI_ABORT);
  if (Failed(env, s)) return 0;
  return H(p);
}
JNI_FN(jlong, predictorCreateFromBuffer)(JNIEnv* env, jclass, jlong o, jobject buffer, jlong size) {
  void* data = env->GetDirectBufferAddress(buffer);
  if (!data) {
    ThrowCranio(env, CRANIO_ERROR_INVALID_ARGUMENT, "createFromMemory: the ByteBuffer is not a direct buffer");
    return 0;
  }
  cranio_predictor* p = nullptr;
  if (Failed(env, cranio_predictor_create_from_memory(P<const cranio_options>(o), data, size_t(size), &p))) return 0;
  return H(p);
}
JNI_FN(void, predictorDestroy)(JNIEnv*, jclass, jlong p) { cranio_predictor_destroy(P<cranio_predictor>(p)); }
JNI_FN(jstring, predictorBundleName)(JNIEnv* env, jclass, jlong p) {
  const char* s = cranio_predictor_bundle_name(P<const cranio_predictor>(p));
  return s ? env->NewStringUTF(s) : nullptr;
}
JNI_FN(jstring, predictorBundleVersion)(JNIEnv* env, jclass, jlong p) {
  const char* s = cranio_predictor_bundle_version(P<const cranio_predictor>(p));
  return s ? env->NewStringUTF(s) : nullptr;
}

// --- predict ---------------------------------------------------------------------------------------
// Buffer sizes were checked by Predictor.checkPixels: the C ABI trusts height * stride bytes.
JNI_FN(jlong, predictPixels)(JNIEnv* env, jclass, jlong p, jbyteArray data, jint offset, jint w, jint h,
                             jlong stride, jint format) {
  // A copy (not GetPrimitiveArrayCritical): inference takes long and must not hold the GC.
  jbyte* bytes = env->GetByteArrayElements(data, nullptr);
  if (!bytes) return 0;
  cranio_image image{bytes + offset, w, h, size_t(stride), format};
  jlong r = Predict(env, p, image);
  env->ReleaseByteArrayElements(data, bytes, JNI_ABORT);
  return r;
}
JNI_FN(jlong, predictBuffer)(JNIEnv* env, jclass, jlong p, jobject buffer, jint w, jint h, jlong stride, jint format) {
  void* data = env->GetDirectBufferAddress(buffer);
  if (!data) {
    ThrowCranio(env, CRANIO_ERROR_INVALID_ARGUMENT, "predictPixels: the ByteBuffer is not a direct buffer");
    return 0;
  }
  cranio_image image{data, w, h, size_t(stride), format};
  return Predict(env, p, image);
}
JNI_FN(jlong, predictEncoded)(JNIEnv* env, jclass, jlong p, jbyteArray data, jstring name) {
  Utf label(env, name);
  if (label.failed()) return 0;
  std::vector<uint8_t> bytes(size_t(env->GetArrayLength(data)));
  if (!bytes.empty()) env->GetByteArrayRegion(data, 0, jsize(bytes.size()), reinterpret_cast<jbyte*>(bytes.data()));
  return Decoding(env, [&] {
    cranio_io::DecodedImage img = cranio_io::DecodeImage(bytes.data(), bytes.size(), label.get() ? label.get() : "image");
    return PredictDecoded(env, p, img);
  });
}
JNI_FN(jlong, predictFile)(JNIEnv* env, jclass, jlong p, jstring path) {
  Utf file(env, path);
  if (file.failed()) return 0;
  return Decoding(env, [&] {
    cranio_io::DecodedImage img = cranio_io::ReadImageFile(file.get());
    return PredictDecoded(env, p, img);
  });
}
JNI_FN(jlong, predictScan)(JNIEnv* env, jclass, jlong p, jfloatArray vertices, jintArray triangles, jstring units) {
  Utf u(env, units);
  if (u.failed()) return 0;
  std::vector<float> v(size_t(env->GetArrayLength(vertices)));
  if (!v.empty()) env->GetFloatArrayRegion(vertices, 0, jsize(v.size()), v.data());
  std::vector<int32_t> t(triangles ? size_t(env->GetArrayLength(triangles)) : 0);
  if (!t.empty()) env->GetIntArrayRegion(triangles, 0, jsize(t.size()), reinterpret_cast<jint*>(t.data()));
  cranio_mesh mesh{v.data(), v.size() / 3, CRANIO_VERTEX_FLOAT32, t.empty() ? nullptr : t.data(), t.size() / 3,
                   CRANIO_INDEX_INT32};
  cranio_result* r = nullptr;
  if (Failed(env, cranio_predict_scan(P<const cranio_predictor>(p), &mesh, u.get(), &r))) return 0;
  return H(r);
}

// --- result ----------------------------------------------------------------------------------------
#define RESULT(h) P<const cranio_result>(h)
JNI_FN(void, resultDestroy)(JNIEnv*, jclass, jlong r) { cranio_result_destroy(P<cranio_result>(r)); }
JNI_FN(jint, resultNumFaces)(JNIEnv*, jclass, jlong r) { return cranio_result_num_faces(RESULT(r)); }
JNI_FN(jint, resultImageWidth)(JNIEnv*, jclass, jlong r) { return cranio_result_image_width(RESULT(r)); }
JNI_FN(jint, resultImageHeight)(JNIEnv*, jclass, jlong r) { return cranio_result_image_height(RESULT(r)); }
JNI_FN(jboolean, resultIsScan)(JNIEnv*, jclass, jlong r) { return cranio_result_is_scan(RESULT(r)) ? JNI_TRUE : JNI_FALSE; }

// Fixed-size arrays (box 4, keypoints 12, rotation / translation 3).
#define FIXED_ARRAY(name, fn, n)                                       \
  JNI_FN(jfloatArray, name)(JNIEnv * env, jclass, jlong r, jint i) {   \
    const float* d = fn(RESULT(r), i);                                 \
    if (!d) { ThrowLast(env); return nullptr; }                        \
    return Floats(env, d, n);                                          \
  }
FIXED_ARRAY(resultBox, cranio_result_box, 4)
FIXED_ARRAY(resultKeypoints, cranio_result_keypoints, 12)
FIXED_ARRAY(resultFaceRotation, cranio_result_face_rotation, 3)
FIXED_ARRAY(resultFaceTranslation, cranio_result_face_translation, 3)

// Counted arrays (an empty one, e.g. no expression coefficients, may be NULL with count 0). Face indices
// come from Result, always in range.
#define COUNTED_ARRAY(name, fn, per)                                   \
  JNI_FN(jfloatArray, name)(JNIEnv * env, jclass, jlong r, jint i) {   \
    int32_t n = 0;                                                     \
    const float* d = fn(RESULT(r), i, &n);                             \
    return Floats(env, d, d ? jsize(n) * (per) : 0);                   \
  }
COUNTED_ARRAY(resultLandmarks, cranio_result_landmarks, 1)
COUNTED_ARRAY(resultFaceShape, cranio_result_face_shape, 1)
COUNTED_ARRAY(resultFaceExpression, cranio_result_face_expression, 1)
COUNTED_ARRAY(resultSkullCoeffs, cranio_result_skull_coeffs, 1)
COUNTED_ARRAY(resultSkullVertices, cranio_result_skull_vertices, 3)

JNI_FN(jboolean, resultHasFaceParams)(JNIEnv*, jclass, jlong r, jint i) {
  return cranio_result_has_face_params(RESULT(r), i) ? JNI_TRUE : JNI_FALSE;
}
JNI_FN(jboolean, resultHasSkull)(JNIEnv*, jclass, jlong r, jint i) {
  return cranio_result_has_skull(RESULT(r), i) ? JNI_TRUE : JNI_FALSE;
}

#define SCALAR(name, fn) \
  JNI_FN(jfloat, name)(JNIEnv*, jclass, jlong r, jint i) { return fn(RESULT(r), i); }
SCALAR(resultScore, cranio_result_score)
SCALAR(resultPresence, cranio_result_presence)
SCALAR(resultFaceJaw, cranio_result_face_jaw)
SCALAR(resultFaceScale, cranio_result_face_scale)

JNI_FN(jfloatArray, resultIris)(JNIEnv* env, jclass, jlong r, jint i) {
  float iris[6];
  return cranio_result_iris(RESULT(r), i, iris) ? Floats(env, iris, 6) : nullptr;
}

JNI_FN(jintArray, resultSkullFaces)(JNIEnv* env, jclass, jlong r) {
  int32_t n = 0;
  const uint32_t* d = cranio_result_skull_faces(RESULT(r), &n);
  jintArray a = env->NewIntArray(jsize(n) * 3);
  if (a && d && n) env->SetIntArrayRegion(a, 0, jsize(n) * 3, reinterpret_cast<const jint*>(d));
  return a;
}
JNI_FN(jbyteArray, resultSkullParts)(JNIEnv* env, jclass, jlong r) {
  int32_t n = 0;
  const uint8_t* d = cranio_result_skull_parts(RESULT(r), &n);
  jbyteArray a = env->NewByteArray(n);
  if (a && d && n) env->SetByteArrayRegion(a, 0, n, reinterpret_cast<const jbyte*>(d));
  return a;
}
JNI_FN(jfloatArray, resultSkullSd)(JNIEnv* env, jclass, jlong r, jint i, jdoubleArray rms) {
  int32_t n = 0;
  double rms_mm = -1;
  const float* d = cranio_result_skull_sd(RESULT(r), i, &n, &rms_mm);
  if (!d) return nullptr;  // no SD (not an error)
  jdouble v = rms_mm;
  env->SetDoubleArrayRegion(rms, 0, 1, &v);
  return Floats(env, d, n);
}
JNI_FN(jdoubleArray, resultScanFit)(JNIEnv* env, jclass, jlong r, jint i) {
  double fit[2] = {0, 0};
  if (Failed(env, cranio_result_scan_fit(RESULT(r), i, &fit[0], &fit[1]))) return nullptr;
  jdoubleArray a = env->NewDoubleArray(2);
  if (a) env->SetDoubleArrayRegion(a, 0, 2, fit);
  return a;
}
JNI_FN(void, resultSaveSkull)(JNIEnv* env, jclass, jlong r, jint i, jstring path) {
  Utf p(env, path);
  if (!p.failed()) Failed(env, cranio_result_save_skull(RESULT(r), i, p.get()));
}

// --- one person, several photos ---------------------------------------------------------------------
JNI_FN(jlong, predictPersonFiles)(JNIEnv* env, jclass, jlong p, jobjectArray paths, jboolean joint) {
  const jsize n = env->GetArrayLength(paths);
  std::vector<cranio_io::DecodedImage> decoded;
  for (jsize i = 0; i < n; ++i) {
    auto path = static_cast<jstring>(env->GetObjectArrayElement(paths, i));
    Utf file(env, path);
    if (file.failed()) return 0;
    jlong ok = Decoding(env, [&] {
      decoded.push_back(cranio_io::ReadImageFile(file.get()));
      return jlong(1);
    });
    env->DeleteLocalRef(path);
    if (!ok) return 0;
  }
  std::vector<cranio_image> views;
  for (const auto& img : decoded) {
    cranio_pixel_format f = img.format == cranio::PixelFormat::kGray8    ? CRANIO_PIXEL_GRAY8
                            : img.format == cranio::PixelFormat::kGray16 ? CRANIO_PIXEL_GRAY16
                            : img.format == cranio::PixelFormat::kRGB16  ? CRANIO_PIXEL_RGB16
                                                                         : CRANIO_PIXEL_RGB8;
    views.push_back(cranio_image{img.pixels.data(), img.width, img.height, 0, f});
  }
  cranio_person_result* r = nullptr;
  if (Failed(env, cranio_predict_person_joint(P<const cranio_predictor>(p), views.data(), int32_t(views.size()),
                                             joint ? 1 : 0, &r)))
    return 0;
  return H(r);
}
#define PERSON(h) P<const cranio_person_result>(h)
JNI_FN(void, personDestroy)(JNIEnv*, jclass, jlong r) { cranio_person_result_destroy(P<cranio_person_result>(r)); }
JNI_FN(jint, personNumViews)(JNIEnv*, jclass, jlong r) { return cranio_person_result_num_views(PERSON(r)); }
JNI_FN(jint, personCombination)(JNIEnv*, jclass, jlong r) { return cranio_person_result_combination(PERSON(r)); }
JNI_FN(jdouble, personJointMahalanobis2)(JNIEnv*, jclass, jlong r) {
  return cranio_person_result_joint_mahalanobis2(PERSON(r));
}
JNI_FN(jint, personNumUsed)(JNIEnv*, jclass, jlong r) { return cranio_person_result_num_used(PERSON(r)); }
JNI_FN(jint, personViewUsed)(JNIEnv*, jclass, jlong r, jint v) { return cranio_person_result_view_used(PERSON(r), v); }
JNI_FN(jdouble, personViewMahalanobis2)(JNIEnv*, jclass, jlong r, jint v) {
  return cranio_person_result_view_mahalanobis2(PERSON(r), v);
}
JNI_FN(jfloatArray, personShape)(JNIEnv* env, jclass, jlong r) {
  int32_t n = 0;
  const float* d = cranio_person_result_shape(PERSON(r), &n);
  return Floats(env, d, d ? n : 0);
}
JNI_FN(jfloatArray, personSkullVertices)(JNIEnv* env, jclass, jlong r) {
  int32_t n = 0;
  const float* d = cranio_person_result_skull_vertices(PERSON(r), &n);
  return Floats(env, d, d ? n * 3 : 0);
}
JNI_FN(jfloatArray, personSkullSd)(JNIEnv* env, jclass, jlong r, jdoubleArray rms) {
  int32_t n = 0;
  double rms_mm = -1;
  const float* d = cranio_person_result_skull_sd(PERSON(r), &n, &rms_mm);
  if (!d) return nullptr;
  jdouble v = rms_mm;
  env->SetDoubleArrayRegion(rms, 0, 1, &v);
  return Floats(env, d, n);
}
JNI_FN(jstring, personJson)(JNIEnv* env, jclass, jlong r, jstring skull_file) {
  Utf f(env, skull_file);
  if (f.failed()) return nullptr;
  const char* s = cranio_person_result_json(P<cranio_person_result>(r), f.get() ? f.get() : "");
  if (!s) { ThrowLast(env); return nullptr; }
  return env->NewStringUTF(s);
}
