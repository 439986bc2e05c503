// C ABI over the C++ API: every entry point catches everything, so no exception crosses the boundary;
// failures return a status and leave a message in a thread-local buffer (cranio_last_error).
#include "cranio/cranio_c.h"

#include <new>
#include <string>

#include "cranio/cranio.h"

struct cranio_options { cranio::PredictorOptions options; };
struct cranio_predictor {
  std::unique_ptr<cranio::Predictor> impl;
};
struct cranio_person_result {
  cranio::PersonResult person;
  cranio::BundleInfo bundle;  // name and version, for the JSON
  std::string json;           // the last cranio_person_result_json
};
struct cranio_result {
  std::vector<cranio::Face> faces;
  int32_t width = 0, height = 0;
  bool scan = false;
};

namespace {
thread_local std::string g_error;

cranio_status SetError(cranio_status s, const std::string& m) {
  g_error = m;
  return s;
}

// cranio::ErrorCode and cranio_status are one table (cranio.h): the code is the status.
static_assert(int(cranio::ErrorCode::kInvalidArgument) == CRANIO_ERROR_INVALID_ARGUMENT &&
                  int(cranio::ErrorCode::kBundle) == CRANIO_ERROR_BUNDLE &&
                  int(cranio::ErrorCode::kImage) == CRANIO_ERROR_IMAGE &&
                  int(cranio::ErrorCode::kRuntime) == CRANIO_ERROR_RUNTIME &&
                  int(cranio::ErrorCode::kOutOfMemory) == CRANIO_ERROR_OUT_OF_MEMORY &&
                  int(cranio::ErrorCode::kScan) == CRANIO_ERROR_SCAN && int(cranio::ErrorCode::kNoFace) == CRANIO_ERROR_NO_FACE,
              "cranio::ErrorCode values must equal the C ABI's cranio_status codes");
cranio_status FromError(const cranio::Error& e) { return SetError(static_cast<cranio_status>(e.code()), e.what()); }

template <typename F>
cranio_status Guard(F&& f) {
  try {
    return f();
  } catch (const cranio::Error& e) {
    return FromError(e);
  } catch (const std::bad_alloc&) {
    return SetError(CRANIO_ERROR_OUT_OF_MEMORY, "out of memory");
  } catch (const std::exception& e) {
    return SetError(CRANIO_ERROR_RUNTIME, e.what());
  } catch (...) {
    return SetError(CRANIO_ERROR_RUNTIME, "unknown error");
  }
}

const cranio::Face* FaceAt(const cranio_result* r, int32_t i, const char* fn) {
  if (!r) { SetError(CRANIO_ERROR_INVALID_ARGUMENT, std::string(fn) + ": result is NULL"); return nullptr; }
  if (i < 0 || std::size_t(i) >= r->faces.size()) {
    SetError(CRANIO_ERROR_INVALID_ARGUMENT, std::string(fn) + ": face index " + std::to_string(i) + " out of range (" +
                                                std::to_string(r->faces.size()) + " faces)");
    return nullptr;
  }
  return &r->faces[std::size_t(i)];
}

// Photo-only fields (box, keypoints, landmarks) do not exist for a scan face.
const cranio::Face* PhotoFaceAt(const cranio_result* r, int32_t i, const char* fn) {
  const cranio::Face* f = FaceAt(r, i, fn);
  if (f && f->from_scan) {
    SetError(CRANIO_ERROR_INVALID_ARGUMENT, std::string(fn) + ": face " + std::to_string(i) +
                                                " comes from a scan and has no image detection");
    return nullptr;
  }
  return f;
}

// Faces of a predictor that skipped the face fit / the skull (output_face_params / output_skull 0).
const cranio::Face* FitFaceAt(const cranio_result* r, int32_t i, const char* fn) {
  const cranio::Face* f = FaceAt(r, i, fn);
  if (f && !f->has_face_params) {
    SetError(CRANIO_ERROR_INVALID_ARGUMENT, std::string(fn) + ": face " + std::to_string(i) +
                                                " has no face fit (the predictor was created with output_face_params 0)");
    return nullptr;
  }
  return f;
}
const cranio::Face* SkullFaceAt(const cranio_result* r, int32_t i, const char* fn) {
  const cranio::Face* f = FaceAt(r, i, fn);
  if (f && !f->has_skull) {
    SetError(CRANIO_ERROR_INVALID_ARGUMENT, std::string(fn) + ": face " + std::to_string(i) +
                                                " has no skull (the predictor was created with output_skull 0)");
    return nullptr;
  }
  return f;
}

const float* Arr(const std::vector<float>& v, int32_t* count) {
  if (count) *count = int32_t(v.size());
  return v.data();
}

cranio_status NeedOptions(cranio_options* o, const char* fn) {
  return o ? CRANIO_OK : SetError(CRANIO_ERROR_INVALID_ARGUMENT, std::string(fn) + ": options is NULL");
}
}  // namespace

extern "C" {

const char* cranio_version(void) { return cranio::Version(); }
const char* cranio_last_error(void) { return g_error.c_str(); }

cranio_options* cranio_options_create(void) { return new (std::nothrow) cranio_options(); }
void cranio_options_destroy(cranio_options* o) { delete o; }

cranio_status cranio_options_set_bundle_path(cranio_options* o, const char* path) {
  if (NeedOptions(o, __func__)) return CRANIO_ERROR_INVALID_ARGUMENT;
  if (!path) return SetError(CRANIO_ERROR_INVALID_ARGUMENT, "cranio_options_set_bundle_path: path is NULL");
  return Guard([&] { o->options.bundle_path = path; return CRANIO_OK; });
}

cranio_status cranio_options_set_session_cache_dir(cranio_options* o, const char* dir) {
  if (NeedOptions(o, __func__)) return CRANIO_ERROR_INVALID_ARGUMENT;
  return Guard([&] { o->options.session_cache_dir = dir ? dir : ""; return CRANIO_OK; });
}

#define CRANIO_SETTER(fn, type, field, check, what)                                              \
  cranio_status fn(cranio_options* o, type v) {                                                  \
    if (NeedOptions(o, #fn)) return CRANIO_ERROR_INVALID_ARGUMENT;                               \
    if (!(check)) return SetError(CRANIO_ERROR_INVALID_ARGUMENT, std::string(#fn ": ") + what);   \
    o->options.field = v;                                                                         \
    return CRANIO_OK;                                                                            \
  }
CRANIO_SETTER(cranio_options_set_num_threads, int32_t, num_threads, v >= 1 && v <= 256,
              "num_threads must be an integer in [1, 256], got " + std::to_string(v))
CRANIO_SETTER(cranio_options_set_score_threshold, float, score_threshold, v < 0 || (v >= 0 && v <= 1),
              "threshold must be in [0, 1] (or < 0 for the bundle's default)")
CRANIO_SETTER(cranio_options_set_presence_threshold, float, presence_threshold, v < 0 || (v >= 0 && v <= 1),
              "threshold must be in [0, 1] (or < 0 for the bundle's default)")
CRANIO_SETTER(cranio_options_set_max_faces, int32_t, max_faces, v >= 0,
              "max_faces must be >= 1, or 0 for all faces, got " + std::to_string(v))
#undef CRANIO_SETTER

cranio_status cranio_options_set_sex(cranio_options* o, int32_t sex) {
  if (NeedOptions(o, __func__)) return CRANIO_ERROR_INVALID_ARGUMENT;
  if (sex != CRANIO_SEX_UNKNOWN && sex != CRANIO_SEX_FEMALE && sex != CRANIO_SEX_MALE)
    return SetError(CRANIO_ERROR_INVALID_ARGUMENT, "cranio_options_set_sex: sex must be CRANIO_SEX_UNKNOWN (0), "
                                                   "CRANIO_SEX_FEMALE (1) or CRANIO_SEX_MALE (2), got " + std::to_string(sex));
  static_assert(int(cranio::Sex::kUnknown) == CRANIO_SEX_UNKNOWN && int(cranio::Sex::kFemale) == CRANIO_SEX_FEMALE &&
                    int(cranio::Sex::kMale) == CRANIO_SEX_MALE, "cranio::Sex values must equal CRANIO_SEX_*");
  o->options.sex = static_cast<cranio::Sex>(sex);
  return CRANIO_OK;
}

// The on/off options: nonzero is true, as C's int flags.
#define CRANIO_BOOL_OPTION(field)                                              \
  cranio_status cranio_options_set_##field(cranio_options* o, int32_t value) {  \
    if (NeedOptions(o, __func__)) return CRANIO_ERROR_INVALID_ARGUMENT;           \
    o->options.field = value != 0;                                               \
    return CRANIO_OK;                                                            \
  }
CRANIO_BOOL_OPTION(output_face_params)
CRANIO_BOOL_OPTION(output_skull)
CRANIO_BOOL_OPTION(full_range)
CRANIO_BOOL_OPTION(fallback)
CRANIO_BOOL_OPTION(recrop)
CRANIO_BOOL_OPTION(refine_landmarks)
#undef CRANIO_BOOL_OPTION

cranio_status cranio_predictor_create(const cranio_options* o, cranio_predictor** out) {
  if (!out) return SetError(CRANIO_ERROR_INVALID_ARGUMENT, "cranio_predictor_create: out is NULL");
  *out = nullptr;
  if (!o) return SetError(CRANIO_ERROR_INVALID_ARGUMENT, "cranio_predictor_create: options is NULL");
  return Guard([&] {
    auto p = std::make_unique<cranio_predictor>();
    p->impl = cranio::Predictor::Create(o->options);
    *out = p.release();
    return CRANIO_OK;
  });
}

cranio_status cranio_predictor_create_from_memory(const cranio_options* o, const void* zip_data, size_t zip_size,
                                                  cranio_predictor** out) {
  if (!out) return SetError(CRANIO_ERROR_INVALID_ARGUMENT, "cranio_predictor_create_from_memory: out is NULL");
  *out = nullptr;
  if (!o) return SetError(CRANIO_ERROR_INVALID_ARGUMENT, "cranio_predictor_create_from_memory: options is NULL");
  if (!zip_data && zip_size)
    return SetError(CRANIO_ERROR_INVALID_ARGUMENT, "cranio_predictor_create_from_memory: zip_data is NULL");
  return Guard([&] {
    cranio::PredictorOptions options = o->options;
    if (options.bundle_path.empty()) options.bundle_path = "bundle.zip (in memory)";
    const auto* bytes = static_cast<const uint8_t*>(zip_data);
    auto p = std::make_unique<cranio_predictor>();
    p->impl = cranio::Predictor::CreateFromZip(options, std::vector<uint8_t>(bytes, bytes + zip_size));
    *out = p.release();
    return CRANIO_OK;
  });
}

void cranio_predictor_destroy(cranio_predictor* p) { delete p; }

const char* cranio_predictor_bundle_name(const cranio_predictor* p) {
  return p ? p->impl->bundle_info().name.c_str() : nullptr;
}
const char* cranio_predictor_bundle_version(const cranio_predictor* p) {
  return p ? p->impl->bundle_info().version.c_str() : nullptr;
}

cranio_status cranio_predict(const cranio_predictor* p, const cranio_image* image, cranio_result** out) {
  if (!out) return SetError(CRANIO_ERROR_INVALID_ARGUMENT, "cranio_predict: out is NULL");
  *out = nullptr;
  if (!p) return SetError(CRANIO_ERROR_INVALID_ARGUMENT, "cranio_predict: predictor is NULL");
  if (!image) return SetError(CRANIO_ERROR_INVALID_ARGUMENT, "cranio_predict: image is NULL");
  if (image->format < CRANIO_PIXEL_RGB8 || image->format > CRANIO_PIXEL_RGBA16)
    return SetError(CRANIO_ERROR_IMAGE, "cranio_predict: unknown pixel format " + std::to_string(image->format));
  return Guard([&] {
    cranio::ImageView v{image->data, image->width, image->height, image->stride_bytes,
                        static_cast<cranio::PixelFormat>(image->format)};
    auto r = std::make_unique<cranio_result>();
    r->faces = p->impl->Predict(v);
    r->width = image->width;
    r->height = image->height;
    *out = r.release();
    return CRANIO_OK;
  });
}

cranio_status cranio_predict_scan(const cranio_predictor* p, const cranio_mesh* mesh, const char* units,
                                  cranio_result** out) {
  if (!out) return SetError(CRANIO_ERROR_INVALID_ARGUMENT, "cranio_predict_scan: out is NULL");
  *out = nullptr;
  if (!p) return SetError(CRANIO_ERROR_INVALID_ARGUMENT, "cranio_predict_scan: predictor is NULL");
  if (!mesh) return SetError(CRANIO_ERROR_INVALID_ARGUMENT, "cranio_predict_scan: mesh is NULL");
  if (mesh->vertex_type != CRANIO_VERTEX_FLOAT32 && mesh->vertex_type != CRANIO_VERTEX_FLOAT64)
    return SetError(CRANIO_ERROR_SCAN, "cranio_predict_scan: unknown vertex type " + std::to_string(mesh->vertex_type));
  if (mesh->index_type != CRANIO_INDEX_UINT32 && mesh->index_type != CRANIO_INDEX_INT32)
    return SetError(CRANIO_ERROR_SCAN, "cranio_predict_scan: unknown index type " + std::to_string(mesh->index_type));
  return Guard([&] {
    cranio::MeshView v;
    v.vertices = mesh->vertices;
    v.num_vertices = mesh->num_vertices;
    v.vertex_type = mesh->vertex_type == CRANIO_VERTEX_FLOAT64 ? cranio::MeshView::VertexType::kFloat64
                                                               : cranio::MeshView::VertexType::kFloat32;
    v.faces = mesh->faces;
    v.num_faces = mesh->num_faces;
    v.index_type = mesh->index_type == CRANIO_INDEX_INT32 ? cranio::MeshView::IndexType::kInt32
                                                          : cranio::MeshView::IndexType::kUInt32;
    auto r = std::make_unique<cranio_result>();
    r->faces = p->impl->PredictScan(v, cranio::ScanUnits::Parse(units ? units : "mm"));
    r->scan = true;
    *out = r.release();
    return CRANIO_OK;
  });
}

void cranio_result_destroy(cranio_result* r) { delete r; }

int32_t cranio_result_is_scan(const cranio_result* r) { return r && r->scan ? 1 : 0; }
int32_t cranio_result_has_face_params(const cranio_result* r, int32_t i) {
  const cranio::Face* f = FaceAt(r, i, __func__);
  return f && f->has_face_params ? 1 : 0;
}
int32_t cranio_result_has_skull(const cranio_result* r, int32_t i) {
  const cranio::Face* f = FaceAt(r, i, __func__);
  return f && f->has_skull ? 1 : 0;
}

cranio_status cranio_result_scan_fit(const cranio_result* r, int32_t i, double* residual_mm, double* inlier_fraction) {
  const cranio::Face* f = FaceAt(r, i, __func__);
  if (!f) return CRANIO_ERROR_INVALID_ARGUMENT;
  if (!f->from_scan)
    return SetError(CRANIO_ERROR_INVALID_ARGUMENT, "cranio_result_scan_fit: face " + std::to_string(i) + " comes from a photo");
  if (residual_mm) *residual_mm = f->scan_fit.residual_mm;
  if (inlier_fraction) *inlier_fraction = f->scan_fit.inlier_fraction;
  return CRANIO_OK;
}

cranio_status cranio_result_scan_plausibility(const cranio_result* r, int32_t i, int32_t* plausible, double* mahalanobis,
                                              double* mahalanobis_limit) {
  const cranio::Face* f = FaceAt(r, i, __func__);
  if (!f) return CRANIO_ERROR_INVALID_ARGUMENT;
  if (!f->from_scan)
    return SetError(CRANIO_ERROR_INVALID_ARGUMENT,
                    "cranio_result_scan_plausibility: face " + std::to_string(i) + " comes from a photo");
  if (plausible) *plausible = f->scan_fit.plausible ? 1 : 0;
  if (mahalanobis) *mahalanobis = f->scan_fit.mahalanobis;
  if (mahalanobis_limit) *mahalanobis_limit = f->scan_fit.mahalanobis_limit;
  return CRANIO_OK;
}

int32_t cranio_result_num_faces(const cranio_result* r) { return r ? int32_t(r->faces.size()) : 0; }
int32_t cranio_result_image_width(const cranio_result* r) { return r ? r->width : 0; }
int32_t cranio_result_image_height(const cranio_result* r) { return r ? r->height : 0; }

const float* cranio_result_box(const cranio_result* r, int32_t i) {
  const cranio::Face* f = PhotoFaceAt(r, i, __func__);
  return f ? f->box.data() : nullptr;
}
float cranio_result_score(const cranio_result* r, int32_t i) {
  const cranio::Face* f = FaceAt(r, i, __func__);
  return f ? f->score : 0.0f;
}
const float* cranio_result_keypoints(const cranio_result* r, int32_t i) {
  const cranio::Face* f = PhotoFaceAt(r, i, __func__);
  return f ? f->keypoints.data() : nullptr;
}
const float* cranio_result_landmarks(const cranio_result* r, int32_t i, int32_t* count) {
  if (count) *count = 0;
  const cranio::Face* f = PhotoFaceAt(r, i, __func__);
  return f ? Arr(f->landmarks, count) : nullptr;
}
float cranio_result_presence(const cranio_result* r, int32_t i) {
  const cranio::Face* f = FaceAt(r, i, __func__);
  return f ? f->presence : 0.0f;
}
const float* cranio_result_face_shape(const cranio_result* r, int32_t i, int32_t* count) {
  const cranio::Face* f = FitFaceAt(r, i, __func__);
  return f ? Arr(f->face_params.shape, count) : nullptr;
}
const float* cranio_result_face_expression(const cranio_result* r, int32_t i, int32_t* count) {
  const cranio::Face* f = FitFaceAt(r, i, __func__);
  return f ? Arr(f->face_params.expression, count) : nullptr;
}
float cranio_result_face_jaw(const cranio_result* r, int32_t i) {
  const cranio::Face* f = FitFaceAt(r, i, __func__);
  return f ? f->face_params.jaw : 0.0f;
}
const float* cranio_result_face_rotation(const cranio_result* r, int32_t i) {
  const cranio::Face* f = FitFaceAt(r, i, __func__);
  return f ? f->face_params.rotation.data() : nullptr;
}
const float* cranio_result_face_translation(const cranio_result* r, int32_t i) {
  const cranio::Face* f = FitFaceAt(r, i, __func__);
  return f ? f->face_params.translation.data() : nullptr;
}
float cranio_result_face_scale(const cranio_result* r, int32_t i) {
  const cranio::Face* f = FitFaceAt(r, i, __func__);
  return f ? f->face_params.scale : 0.0f;
}
const float* cranio_result_skull_coeffs(const cranio_result* r, int32_t i, int32_t* count) {
  const cranio::Face* f = SkullFaceAt(r, i, __func__);
  return f ? Arr(f->skull_coeffs, count) : nullptr;
}
const float* cranio_result_skull_vertices(const cranio_result* r, int32_t i, int32_t* num_vertices) {
  const cranio::Face* f = SkullFaceAt(r, i, __func__);
  if (!f) return nullptr;
  if (num_vertices) *num_vertices = int32_t(f->skull.num_vertices());
  return f->skull.vertices.data();
}
const uint32_t* cranio_result_skull_faces(const cranio_result* r, int32_t* num_triangles) {
  const cranio::Face* f = SkullFaceAt(r, 0, __func__);
  if (!f || !f->skull.faces) return nullptr;
  if (num_triangles) *num_triangles = int32_t(f->skull.num_faces());
  return f->skull.faces->data();
}
const uint8_t* cranio_result_skull_parts(const cranio_result* r, int32_t* num_vertices) {
  const cranio::Face* f = SkullFaceAt(r, 0, __func__);
  if (!f || !f->skull.parts) return nullptr;
  if (num_vertices) *num_vertices = int32_t(f->skull.parts->size());
  return f->skull.parts->data();
}
int32_t cranio_result_iris(const cranio_result* r, int32_t i, float out[6]) {
  const cranio::Face* f = FaceAt(r, i, __func__);
  if (!f || !f->has_iris) return 0;
  if (!out) {
    SetError(CRANIO_ERROR_INVALID_ARGUMENT, "cranio_result_iris: out is NULL");
    return 0;
  }
  std::copy(f->iris.begin(), f->iris.end(), out);
  return 1;
}
const float* cranio_result_skull_sd(const cranio_result* r, int32_t i, int32_t* num_vertices, double* rms_mm) {
  if (num_vertices) *num_vertices = 0;
  if (rms_mm) *rms_mm = -1;
  const cranio::Face* f = FaceAt(r, i, __func__);
  if (!f || !f->has_skull_sd()) return nullptr;
  if (num_vertices) *num_vertices = int32_t(f->skull.sd_mm->size());
  if (rms_mm) *rms_mm = f->skull_sd_mm;
  return f->skull.sd_mm->data();
}
cranio_status cranio_result_save_skull(const cranio_result* r, int32_t i, const char* path) {
  const cranio::Face* f = SkullFaceAt(r, i, __func__);
  if (!f) return CRANIO_ERROR_INVALID_ARGUMENT;
  if (!path) return SetError(CRANIO_ERROR_INVALID_ARGUMENT, "cranio_result_save_skull: path is NULL");
  return Guard([&] { f->skull.Save(path); return CRANIO_OK; });
}

// cranio_predict_person and cranio_predict_person_joint
static cranio_status PersonCall(const char* fn, const cranio_predictor* p, const cranio_image* images,
                                int32_t num_images, int32_t joint_fit, cranio_person_result** out) {
  const std::string f = fn;
  if (!out) return SetError(CRANIO_ERROR_INVALID_ARGUMENT, f + ": out is NULL");
  *out = nullptr;
  if (!p) return SetError(CRANIO_ERROR_INVALID_ARGUMENT, f + ": predictor is NULL");
  if (!images || num_images < 1) return SetError(CRANIO_ERROR_INVALID_ARGUMENT, f + ": needs images and num_images >= 1");
  std::vector<cranio::ImageView> views;
  for (int32_t i = 0; i < num_images; ++i) {
    const cranio_image& im = images[i];
    if (im.format < CRANIO_PIXEL_RGB8 || im.format > CRANIO_PIXEL_RGBA16)
      return SetError(CRANIO_ERROR_IMAGE, f + ": image " + std::to_string(i) + ": unknown pixel format " +
                                              std::to_string(im.format));
    views.push_back({im.data, im.width, im.height, im.stride_bytes, static_cast<cranio::PixelFormat>(im.format)});
  }
  cranio::PersonOptions options;
  options.joint_fit = joint_fit != 0;  // as the C ABI's boolean options
  return Guard([&] {
    auto r = std::make_unique<cranio_person_result>();
    r->person = p->impl->PredictPerson(views, options);  // no face in any image: kNoFace = CRANIO_ERROR_NO_FACE
    r->bundle.name = p->impl->bundle_info().name;
    r->bundle.version = p->impl->bundle_info().version;
    *out = r.release();
    return CRANIO_OK;
  });
}

cranio_status cranio_predict_person(const cranio_predictor* p, const cranio_image* images, int32_t num_images,
                                    cranio_person_result** out) {
  return PersonCall(__func__, p, images, num_images, 0, out);
}

cranio_status cranio_predict_person_joint(const cranio_predictor* p, const cranio_image* images, int32_t num_images,
                                          int32_t joint_fit, cranio_person_result** out) {
  return PersonCall(__func__, p, images, num_images, joint_fit, out);
}

int32_t cranio_person_result_combination(const cranio_person_result* r) {
  if (!r) return -1;
  return r->person.combination == "joint" ? 1 : 0;
}

double cranio_person_result_joint_mahalanobis2(const cranio_person_result* r) {
  return r ? r->person.joint_mahalanobis2 : -1;
}

void cranio_person_result_destroy(cranio_person_result* r) { delete r; }
int32_t cranio_person_result_num_views(const cranio_person_result* r) { return r ? int32_t(r->person.views.size()) : 0; }
int32_t cranio_person_result_num_used(const cranio_person_result* r) { return r ? r->person.num_used() : 0; }

int32_t cranio_person_result_view_used(const cranio_person_result* r, int32_t i) {
  if (!r || i < 0 || std::size_t(i) >= r->person.views.size()) return -1;
  return r->person.views[std::size_t(i)].used ? 1 : 0;
}

double cranio_person_result_view_mahalanobis2(const cranio_person_result* r, int32_t i) {
  if (!r || i < 0 || std::size_t(i) >= r->person.views.size()) return -1;
  return r->person.views[std::size_t(i)].mahalanobis2;
}

const float* cranio_person_result_shape(const cranio_person_result* r, int32_t* count) {
  if (!r) return nullptr;
  return Arr(r->person.shape, count);
}

const float* cranio_person_result_skull_vertices(const cranio_person_result* r, int32_t* num_vertices) {
  if (!r) return nullptr;
  if (num_vertices) *num_vertices = int32_t(r->person.skull.num_vertices());
  return r->person.skull.vertices.data();
}

const float* cranio_person_result_skull_sd(const cranio_person_result* r, int32_t* num_vertices, double* rms_mm) {
  if (num_vertices) *num_vertices = 0;
  if (rms_mm) *rms_mm = -1;
  if (!r || !r->person.skull.sd_mm) return nullptr;
  if (num_vertices) *num_vertices = int32_t(r->person.skull.sd_mm->size());
  if (rms_mm) *rms_mm = r->person.skull_sd_mm;
  return r->person.skull.sd_mm->data();
}

const char* cranio_person_result_json(cranio_person_result* r, const char* skull_file) {
  if (!r) { SetError(CRANIO_ERROR_INVALID_ARGUMENT, "cranio_person_result_json: result is NULL"); return nullptr; }
  cranio_status s = Guard([&] {
    r->json = cranio::PersonJson({}, r->bundle, r->person, skull_file ? skull_file : "", -1);
    return CRANIO_OK;
  });
  return s == CRANIO_OK ? r->json.c_str() : nullptr;
}

}  // extern "C"
