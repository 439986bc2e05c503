/* cranio C ABI: what JNI, Swift and other bindings wrap.
 *
 * Everything is an opaque handle or a plain C type; no C++ type or exception crosses this boundary.
 * Functions that can fail return a cranio_status; on failure cranio_last_error() returns a message
 * naming the problem (thread-local, valid until the next failing call on the same thread).
 * Accessors given a bad handle or index return NULL / 0 and set the error message.
 * A cranio_predictor may be shared by several threads for cranio_predict.
 */
#ifndef CRANIO_C_H_
#define CRANIO_C_H_

#include <stddef.h>
#include <stdint.h>

#if defined(_WIN32)
#define CRANIO_API __declspec(dllexport)
#else
#define CRANIO_API __attribute__((visibility("default")))
#endif

#ifdef __cplusplus
extern "C" {
#endif

/* The same numbers as cranio::ErrorCode (cranio.h): one table. */
typedef enum cranio_status {
  CRANIO_OK = 0,
  CRANIO_ERROR_INVALID_ARGUMENT = 1,
  CRANIO_ERROR_BUNDLE = 2,
  CRANIO_ERROR_IMAGE = 3,
  CRANIO_ERROR_RUNTIME = 4,
  CRANIO_ERROR_OUT_OF_MEMORY = 5,
  CRANIO_ERROR_SCAN = 6, /* bad scan mesh, or the face model could not be fitted to it */
  CRANIO_ERROR_NO_FACE = 7 /* cranio_predict_scan: a scan with no face; cranio_predict_person: none in any image */
} cranio_status;

typedef enum cranio_pixel_format {
  CRANIO_PIXEL_RGB8 = 0,
  CRANIO_PIXEL_RGBA8 = 1,
  CRANIO_PIXEL_BGRA8 = 2,
  CRANIO_PIXEL_BGR8 = 3,
  CRANIO_PIXEL_GRAY8 = 4,
  CRANIO_PIXEL_GRAY16 = 5,
  CRANIO_PIXEL_RGB16 = 6,
  CRANIO_PIXEL_RGBA16 = 7
} cranio_pixel_format;

/* A view of a caller-owned decoded image; stride_bytes 0 = tightly packed. */
typedef struct cranio_image {
  const void* data;
  int32_t width;
  int32_t height;
  size_t stride_bytes;
  int32_t format; /* cranio_pixel_format */
} cranio_image;

typedef enum cranio_vertex_type { CRANIO_VERTEX_FLOAT32 = 0, CRANIO_VERTEX_FLOAT64 = 1 } cranio_vertex_type;
typedef enum cranio_index_type { CRANIO_INDEX_UINT32 = 0, CRANIO_INDEX_INT32 = 1 } cranio_index_type;

/* A view of a caller-owned decoded 3D face scan: vertices [num_vertices, 3] (C order), optional triangles
 * [num_faces, 3] (faces NULL / num_faces 0 = a point cloud). */
typedef struct cranio_mesh {
  const void* vertices;
  size_t num_vertices;
  int32_t vertex_type; /* cranio_vertex_type */
  const void* faces;
  size_t num_faces;
  int32_t index_type; /* cranio_index_type */
} cranio_mesh;

/* The subject's sex, the skull regressor's covariate (male 1, female 0, unknown 0.5: cranio::SexCovariate);
 * the same values as cranio::Sex, Python's PredictorOptions.sex strings and Java's org.cranio.Sex. */
typedef enum cranio_sex { CRANIO_SEX_UNKNOWN = 0, CRANIO_SEX_FEMALE = 1, CRANIO_SEX_MALE = 2 } cranio_sex;

typedef struct cranio_options cranio_options;
typedef struct cranio_predictor cranio_predictor;
typedef struct cranio_result cranio_result;

CRANIO_API const char* cranio_version(void);
CRANIO_API const char* cranio_last_error(void);

/* Options: the C spelling of cranio::PredictorOptions / Python's cranio.PredictorOptions, the same names and
 * defaults (1 thread, bundle thresholds, max_faces 1 (0 = all faces), short range with the fallback, re-crop,
 * sex CRANIO_SEX_UNKNOWN, every stage). The bundle path is an option, as MediaPipe's model_asset_path. */
CRANIO_API cranio_options* cranio_options_create(void);
CRANIO_API void cranio_options_destroy(cranio_options* options);
CRANIO_API cranio_status cranio_options_set_bundle_path(cranio_options* options, const char* path);
CRANIO_API cranio_status cranio_options_set_num_threads(cranio_options* options, int32_t num_threads);
CRANIO_API cranio_status cranio_options_set_score_threshold(cranio_options* options, float threshold);
CRANIO_API cranio_status cranio_options_set_presence_threshold(cranio_options* options, float threshold);
CRANIO_API cranio_status cranio_options_set_max_faces(cranio_options* options, int32_t max_faces);
CRANIO_API cranio_status cranio_options_set_full_range(cranio_options* options, int32_t full_range);
/* fallback (default 1): with the short-range detector, also run the bundle's full-range one when it finds
 * fewer faces than max_faces. recrop (default 1): crop again from the landmarks when presence is low or
 * their roll is off (PredictorOptions::fallback / recrop). */
CRANIO_API cranio_status cranio_options_set_fallback(cranio_options* options, int32_t fallback);
CRANIO_API cranio_status cranio_options_set_recrop(cranio_options* options, int32_t recrop);
/* refine_landmarks (default 0): run the bundle's 478-point attention mesh (landmarker_attention: refined eyes
 * and lips, the iris, cranio_result_iris) instead of its 468-point landmarker, as MediaPipe's
 * refine_landmarks; cranio_predictor_create then fails with CRANIO_ERROR_BUNDLE on a bundle without it
 * (unless its landmarker has 478 points). */
CRANIO_API cranio_status cranio_options_set_refine_landmarks(cranio_options* options, int32_t refine_landmarks);
CRANIO_API cranio_status cranio_options_set_sex(cranio_options* options, int32_t sex /* cranio_sex */);
/* Stages to run, as MediaPipe's output flags (default 1 each; skipped stages open no session):
 * output_face_params 0 = landmarks only (needs output_skull 0: cranio_predictor_create fails with
 * CRANIO_ERROR_INVALID_ARGUMENT otherwise); output_skull 0 = the face fit without a skull. The accessors
 * of what was not computed (face_* / skull_* / save_skull) return NULL / 0 and set the error message;
 * cranio_predict_scan and cranio_predict_person need the skull (CRANIO_ERROR_INVALID_ARGUMENT). */
CRANIO_API cranio_status cranio_options_set_output_face_params(cranio_options* options, int32_t output_face_params);
CRANIO_API cranio_status cranio_options_set_output_skull(cranio_options* options, int32_t output_skull);
/* session_cache_dir (default NULL or "" = off): a directory keeping each model's ONNX Runtime-optimised graph
 * for this machine, so later predictors open faster with bitwise the same outputs (PredictorOptions::
 * session_cache_dir, Python's session_cache_dir; the same files, docs/session_cache.md). A bad entry is
 * rewritten and an unwritable directory gives one warning on stderr: never an error. */
CRANIO_API cranio_status cranio_options_set_session_cache_dir(cranio_options* options, const char* dir);

CRANIO_API cranio_status cranio_predictor_create(const cranio_options* options, cranio_predictor** out);
/* The same from the bytes of a zipped bundle held in memory (Android assets, a download); the bytes are
 * copied, the caller may free them on return. The options' bundle path, if set, only labels error messages
 * (default "bundle.zip (in memory)"). */
CRANIO_API cranio_status cranio_predictor_create_from_memory(const cranio_options* options, const void* zip_data,
                                                             size_t zip_size, cranio_predictor** out);
CRANIO_API void cranio_predictor_destroy(cranio_predictor* predictor);
/* Bundle name and version (owned by the predictor). */
CRANIO_API const char* cranio_predictor_bundle_name(const cranio_predictor* predictor);
CRANIO_API const char* cranio_predictor_bundle_version(const cranio_predictor* predictor);

/* Runs the pipeline. Zero faces is CRANIO_OK with cranio_result_num_faces() == 0. */
CRANIO_API cranio_status cranio_predict(const cranio_predictor* predictor, const cranio_image* image,
                                        cranio_result** out);
/* Skull for a 3D face scan (any topology, any rigid placement): the bundle's face model is fitted to the
 * surface, then the skull regressor and decoder run. units: "mm" (also for NULL), "cm", "m", "in", "auto"
 * (told from the scan's size) or a number of millimetres per scan unit as text ("25.4"). The result has one
 * face whose skull is in the scan's frame and units; the image-only accessors (box, keypoints, landmarks)
 * return NULL for it. A bad mesh or a failed fit is CRANIO_ERROR_SCAN, a scan that holds no face
 * CRANIO_ERROR_NO_FACE ("<name>: no face found in scan: <reason>"). */
CRANIO_API cranio_status cranio_predict_scan(const cranio_predictor* predictor, const cranio_mesh* mesh,
                                             const char* units, cranio_result** out);
CRANIO_API void cranio_result_destroy(cranio_result* result);

CRANIO_API int32_t cranio_result_num_faces(const cranio_result* result);
/* Size of the input image (before any integer downscale). */
CRANIO_API int32_t cranio_result_image_width(const cranio_result* result);
CRANIO_API int32_t cranio_result_image_height(const cranio_result* result);
/* Per-face arrays; *count (if not NULL) receives the number of floats/ints. Owned by the result. */
CRANIO_API const float* cranio_result_box(const cranio_result* result, int32_t face);        /* 4 */
CRANIO_API float cranio_result_score(const cranio_result* result, int32_t face);
CRANIO_API const float* cranio_result_keypoints(const cranio_result* result, int32_t face);  /* 6x2 */
CRANIO_API const float* cranio_result_landmarks(const cranio_result* result, int32_t face, int32_t* count); /* 468x3 or 478x3 */
/* Iris of face (478-point bundles): out[6] = (x, y, radius) px of the subject's right then left iris (JSON
 * "iris"). Returns 1 and fills out when there is one, 0 (out untouched) for 468-point bundles and scans. */
CRANIO_API int32_t cranio_result_iris(const cranio_result* result, int32_t face, float out[6]);
CRANIO_API float cranio_result_presence(const cranio_result* result, int32_t face);
CRANIO_API const float* cranio_result_face_shape(const cranio_result* result, int32_t face, int32_t* count);
CRANIO_API const float* cranio_result_face_expression(const cranio_result* result, int32_t face, int32_t* count);
CRANIO_API float cranio_result_face_jaw(const cranio_result* result, int32_t face);
CRANIO_API const float* cranio_result_face_rotation(const cranio_result* result, int32_t face);    /* 3 */
CRANIO_API const float* cranio_result_face_translation(const cranio_result* result, int32_t face); /* 3 */
CRANIO_API float cranio_result_face_scale(const cranio_result* result, int32_t face);
CRANIO_API const float* cranio_result_skull_coeffs(const cranio_result* result, int32_t face, int32_t* count);
CRANIO_API const float* cranio_result_skull_vertices(const cranio_result* result, int32_t face, int32_t* num_vertices);
CRANIO_API const uint32_t* cranio_result_skull_faces(const cranio_result* result, int32_t* num_triangles);
CRANIO_API const uint8_t* cranio_result_skull_parts(const cranio_result* result, int32_t* num_vertices);
/* Per-vertex SD (mm, per axis) of face's skull ([num_vertices]; a true vertex lies within 2.5003 * sd with
 * 90 % probability on the model's synthetic population, not a clinical error bar) and, in *rms_mm (if not
 * NULL), its RMS over vertices (JSON skull_sd_mm). NULL with *num_vertices = 0 and *rms_mm = -1 when there is
 * none (bundle without the skull_sd arrays, scan input): not an error. */
CRANIO_API const float* cranio_result_skull_sd(const cranio_result* result, int32_t face, int32_t* num_vertices,
                                               double* rms_mm);
/* 1 if the result comes from cranio_predict_scan, 0 otherwise (or for NULL). */
CRANIO_API int32_t cranio_result_is_scan(const cranio_result* result);
/* 1 if face has the face fit's outputs (face_*) / a skull (skull_*), 0 when the predictor skipped that stage
 * (cranio_options_set_output_face_params / _output_skull 0) or for a bad result or index. */
CRANIO_API int32_t cranio_result_has_face_params(const cranio_result* result, int32_t face);
CRANIO_API int32_t cranio_result_has_skull(const cranio_result* result, int32_t face);

/* One skull from several photos of ONE person (cranio::Predictor::PredictPerson, Python's
 * Predictor.predict_person): each image's best face is fitted, views whose face does not match the others
 * are rejected, the rest give one skull. CRANIO_ERROR_NO_FACE when no image has a face, CRANIO_ERROR_BUNDLE
 * when the bundle has no multi-view error model (manifest person_model), CRANIO_ERROR_IMAGE for a bad image. */
typedef struct cranio_person_result cranio_person_result;
CRANIO_API cranio_status cranio_predict_person(const cranio_predictor* predictor, const cranio_image* images,
                                               int32_t num_images, cranio_person_result** out);
/* As cranio_predict_person; joint_fit non-zero: fit one face shape to all kept views' landmarks in perspective when
 * >= 2 views are kept (cranio::PersonOptions::joint_fit), kept only when plausible, else the mean
 * (cranio_person_result_combination says which); 0: as cranio_predict_person. CRANIO_ERROR_BUNDLE also when
 * the joint fit needs the face model arrays and the bundle lacks them. */
CRANIO_API cranio_status cranio_predict_person_joint(const cranio_predictor* predictor, const cranio_image* images,
                                                     int32_t num_images, int32_t joint_fit, cranio_person_result** out);
/* How the views were combined: 0 the precision-weighted mean, 1 the joint fit; -1 for NULL. */
CRANIO_API int32_t cranio_person_result_combination(const cranio_person_result* result);
/* Squared Mahalanobis distance of the joint fit's shape from the mean (the joint fit is kept when <= 200);
 * -1 when the joint fit did not run (not asked for, fewer than 2 kept views) or for NULL. */
CRANIO_API double cranio_person_result_joint_mahalanobis2(const cranio_person_result* result);
CRANIO_API void cranio_person_result_destroy(cranio_person_result* result);
CRANIO_API int32_t cranio_person_result_num_views(const cranio_person_result* result);
CRANIO_API int32_t cranio_person_result_num_used(const cranio_person_result* result);
/* Per input image: 1 used / 0 not (no face, or rejected); -1 for a bad index. */
CRANIO_API int32_t cranio_person_result_view_used(const cranio_person_result* result, int32_t view);
/* Squared Mahalanobis distance of the view's shape from the other views; -1 when none (no face, lone view). */
CRANIO_API double cranio_person_result_view_mahalanobis2(const cranio_person_result* result, int32_t view);
CRANIO_API const float* cranio_person_result_shape(const cranio_person_result* result, int32_t* count);
CRANIO_API const float* cranio_person_result_skull_vertices(const cranio_person_result* result, int32_t* num_vertices);
/* As cranio_result_skull_sd, with the face-fit part scaled for the number of used views. */
CRANIO_API const float* cranio_person_result_skull_sd(const cranio_person_result* result, int32_t* num_vertices,
                                                      double* rms_mm);
/* The cranio.person document (docs/result_schema.md) naming skull_file, without the per-view "input" and
 * "image_size" (the C ABI does not know the files); owned by the result. */
CRANIO_API const char* cranio_person_result_json(cranio_person_result* result, const char* skull_file);
/* Scan results: the face-model fit's mean residual (mm, inlier samples) and inlier fraction. */
CRANIO_API cranio_status cranio_result_scan_fit(const cranio_result* result, int32_t face, double* residual_mm,
                                                double* inlier_fraction);
/* Scan results: whether the fitted face shape lies within the model's prior (plausible = 1 when
 * mahalanobis <= mahalanobis_limit), the Mahalanobis distance of the shape coefficients and its limit (the
 * chi(K) 99.9 % quantile); the JSON's scan_fit.plausible / mahalanobis / mahalanobis_limit. Any out
 * pointer may be NULL. */
CRANIO_API cranio_status cranio_result_scan_plausibility(const cranio_result* result, int32_t face, int32_t* plausible,
                                                         double* mahalanobis, double* mahalanobis_limit);
/* Writes face's skull mesh by extension (.obj .ply .stl). */
CRANIO_API cranio_status cranio_result_save_skull(const cranio_result* result, int32_t face, const char* path);

#ifdef __cplusplus
}
#endif
#endif /* CRANIO_C_H_ */
