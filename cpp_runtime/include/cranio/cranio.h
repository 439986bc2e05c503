// cranio C++ API: skull prediction from one face photo (or a 3D face scan).
//
// Error policy: configuration, bundle, image and scan problems throw cranio::Error (a std::runtime_error)
// whose code() says which kind and whose what() names the file/field and the problem. A photo with no
// face is not an error: Predict returns an empty vector. A Predictor is immutable after Create and
// Predict / PredictScan may be called from several threads at once (ONNX Runtime sessions are
// thread-safe for Run; the scan fit keeps no state).
#pragma once

#include <array>
#include <cstddef>
#include <cstdint>
#include <map>
#include <memory>
#include <stdexcept>
#include <string>
#include <vector>

namespace cranio {

const char* Version();             // library version, e.g. "0.1.0"
const char* OnnxRuntimeVersion();  // version string reported by the linked ONNX Runtime

// One table with the C ABI: each value equals its cranio_status (cranio_c.h CRANIO_ERROR_*), and the C ABI
// returns it unchanged. kOutOfMemory is what the C ABI reports for std::bad_alloc. kNoFace: a scan that was
// read but holds no face ("<name>: no face found in scan: <reason>"), or PredictPerson with no face in any
// image; the CLIs exit 3 for it (their exit codes are their own table: docs/runtime_cpp.md).
enum class ErrorCode {
  kInvalidArgument = 1,
  kBundle = 2,
  kImage = 3,
  kRuntime = 4,
  kOutOfMemory = 5,
  kScan = 6,
  kNoFace = 7,
};

class Error : public std::runtime_error {
 public:
  Error(ErrorCode code, const std::string& message) : std::runtime_error(message), code_(code) {}
  ErrorCode code() const { return code_; }

 private:
  ErrorCode code_;
};

// Pixel layouts an app typically hands over. 16-bit formats hold host-endian uint16 samples.
enum class PixelFormat { kRGB8, kRGBA8, kBGRA8, kBGR8, kGray8, kGray16, kRGB16, kRGBA16 };
int BytesPerPixel(PixelFormat format);

// A non-owning view of a caller's decoded image (an Android Bitmap or iOS CGImage buffer).
// stride_bytes is the distance between row starts; 0 means tightly packed.
struct ImageView {
  const void* data = nullptr;
  int width = 0;
  int height = 0;
  std::size_t stride_bytes = 0;
  PixelFormat format = PixelFormat::kRGB8;

  static ImageView RGB(const void* data, int width, int height, std::size_t stride_bytes = 0);
  static ImageView RGBA(const void* data, int width, int height, std::size_t stride_bytes = 0);
  static ImageView BGRA(const void* data, int width, int height, std::size_t stride_bytes = 0);
  std::size_t RowBytes() const;  // effective stride
  void Validate() const;         // throws Error(kImage) naming the problem
};

// A non-owning view of a caller's decoded 3D face scan (any topology, any rigid placement): vertices
// [num_vertices, 3] float32 or float64 in C order, optional triangles [num_faces, 3] int32 or uint32
// (no triangles = a point cloud). Vertices are rounded to float32 first, as the Python runtime's Mesh.
struct MeshView {
  enum class VertexType { kFloat32, kFloat64 };
  enum class IndexType { kInt32, kUInt32 };
  const void* vertices = nullptr;
  std::size_t num_vertices = 0;
  VertexType vertex_type = VertexType::kFloat32;
  const void* faces = nullptr;
  std::size_t num_faces = 0;
  IndexType index_type = IndexType::kUInt32;
  std::string name = "scan mesh";  // how error messages name the scan (e.g. its file path)

  static MeshView Float(const float* vertices, std::size_t num_vertices, const uint32_t* faces = nullptr,
                        std::size_t num_faces = 0);
  static MeshView Double(const double* vertices, std::size_t num_vertices, const uint32_t* faces = nullptr,
                         std::size_t num_faces = 0);
  void Validate() const;  // throws Error(kScan): null buffers, no vertices, NaN/inf, face index out of range
};

// The unit of a scan's coordinates: "mm", "cm", "m", "in", "auto" (told apart by the scan's size; inches
// are never guessed), or a number of millimetres per scan unit.
struct ScanUnits {
  std::string name = "mm";
  bool is_number = false;
  double mm_per_unit = 0;  // when is_number
  static ScanUnits Named(const std::string& name);
  static ScanUnits Number(double mm_per_unit);
  // As `cranio predict --scan-units U`: a number where Python's float(U) accepts it, else a name (checked
  // when a scan is fitted, as the Python runtime does).
  static ScanUnits Parse(const std::string& text);
};

// The subject's sex, mapped to the skull regressor's covariate in one place (SexCovariate: male 1, female 0,
// unknown 0.5); the same three as Python's PredictorOptions.sex strings and the C ABI's CRANIO_SEX_*.
enum class Sex { kUnknown = 0, kFemale = 1, kMale = 2 };
float SexCovariate(Sex sex);

// How a Predictor runs: the same options, names and defaults as Python's cranio.PredictorOptions and the C
// ABI's cranio_options. The bundle path sits here as MediaPipe's BaseOptions.model_asset_path does (Python
// takes it as Predictor.from_bundle's first argument, where None is the embedded default bundle).
struct PredictorOptions {
  std::string bundle_path;          // bundle directory or .zip (contains manifest.json)
  int num_threads = 1;              // ONNX Runtime intra-op threads (inter-op is always 1)
  float score_threshold = -1.0f;    // detection score threshold; < 0 = the bundle's thresholds.detection_score
  float presence_threshold = -1.0f; // landmark presence threshold; < 0 = the bundle's thresholds.presence
  int max_faces = 1;                // keep the first max_faces detections (sorted by score); 0 = all faces
  bool full_range = false;          // use only detector_full (small / distant faces)
  bool fallback = true;             // short range, then detector_full (if bundled) when it finds < max_faces
  bool recrop = true;               // re-crop from the landmarks when presence is low or the roll is off
  bool refine_landmarks = false;    // the bundle's 478-point landmarker_attention (iris), as MediaPipe's
                                    // refine_landmarks; a bundle without it: kBundle unless landmarker is 478
  Sex sex = Sex::kUnknown;          // the skull regressor's covariate (SexCovariate)
  // Stages to run (MediaPipe-style output flags); skipped ones open no ONNX Runtime session.
  bool output_face_params = true;   // face_fit (Face::face_params); false = landmarks only (needs output_skull false)
  bool output_skull = true;         // skull_regressor + skull_decoder (Face::skull, skull_coeffs)
  // A directory (created if missing) keeping each model's ONNX Runtime-optimised graph for this machine, so
  // later predictors skip ONNX Runtime's graph optimiser (about half of opening the sessions; outputs
  // bitwise the same); "" = off. The same files as Python's session_cache_dir (docs/session_cache.md): a bad
  // entry is rewritten, an unwritable directory gives one warning on stderr, never an error.
  std::string session_cache_dir;

  void Validate() const;            // throws Error(kInvalidArgument) naming the field
  std::string ToString() const;
};

// A triangle mesh in the head frame (mm). Topology is shared by every face of one predictor.
struct Mesh {
  std::vector<float> vertices;                          // [V*3]
  std::shared_ptr<const std::vector<uint32_t>> faces;   // [F*3]
  std::shared_ptr<const std::vector<uint8_t>> parts;    // [V] 0 cranium, 1 mandible, 2 upper, 3 lower teeth
  std::shared_ptr<const std::vector<std::string>> part_names;  // the bundle's part_names
  // [V] per-vertex SD of a predicted skull (mm, per axis), or null (bundle without it, scan input);
  // written by .ply (property float sd_mm) and .glb (attribute _SD_MM), as the Python runtime does.
  std::shared_ptr<const std::vector<float>> sd_mm;
  std::size_t num_vertices() const { return vertices.size() / 3; }
  std::size_t num_faces() const { return faces ? faces->size() / 3 : 0; }
  // Writes by extension: .obj .ply (binary little-endian) .stl (binary) .glb, byte-identical to the Python
  // runtime's writers (.glb: its BIN chunk; its JSON chunk has the same values); written to PATH.partial
  // and renamed. Throws Error(kInvalidArgument/kRuntime).
  void Save(const std::string& path) const;
  std::string ToBytes(const std::string& format) const;  // "obj", "ply", "stl" or "glb"
  // The sub-mesh of one part (triangles whose first vertex has that label), vertices re-indexed in
  // ascending order, as Python's Mesh.part; SplitParts lists (name, sub-mesh) for parts with triangles.
  Mesh Part(int label) const;
  std::vector<std::pair<std::string, Mesh>> SplitParts() const;
};

struct FaceParams {
  std::vector<float> shape;        // [K]
  std::vector<float> expression;   // [E]
  float jaw = 0;                   // mouth opening, rad
  std::array<float, 3> rotation{}; // axis-angle, head -> camera
  std::array<float, 3> translation{};
  float scale = 0;                 // pixels per mm
};

struct Face {
  // Photos: box, score, keypoints, landmarks, presence are set, face_params holds the weak-perspective
  // pose (head -> camera). Scans (from_scan): those five are unset (zeros / empty), face_params' rotation
  // (axis-angle), translation (scan units) and scale (scan units per mm) place the head frame in the scan,
  // the skull is in the scan's frame and units, and scan_fit says how well the face model fits.
  std::array<float, 4> box{};        // xmin, ymin, xmax, ymax (original image px)
  float score = 0;
  std::array<float, 12> keypoints{}; // 6 x (x, y)
  std::vector<float> landmarks;      // 468 x (x, y, z); 478 with an attention-mesh bundle (+ 10 iris points)
  // 478-point bundles: (x, y, radius) px of the subject's right then left iris (JSON "iris"), else unset
  bool has_iris = false;
  std::array<float, 6> iris{};
  float presence = 0;
  std::string detector;              // model key of the detector that found the face
  bool recropped = false;            // landmarks from a second crop around the first landmarks
  float in_image = -1;               // fraction of landmarks inside the image; < 0: landmarker predates it
  bool truncated() const { return in_image >= 0 && in_image < 1.0f; }  // cut by the image border
  FaceParams face_params;
  std::vector<float> skull_coeffs;   // [50]
  Mesh skull;
  // false when the predictor skipped that stage (PredictorOptions::output_face_params / output_skull): the
  // fields above stay empty and the JSON omits "face_params" / "skull_coeffs"
  bool has_face_params = true;
  bool has_skull = true;
  // Uncertainty (bundles with skull_sd_*_mm arrays, photo input): skull.sd_mm holds the per-vertex SD
  // (mm, per axis; a true vertex lies within 2.5003 * sd with 90 % probability on the synthetic
  // population: not a clinical error bar) and skull_sd_mm its RMS over vertices; < 0 when there is none.
  double skull_sd_mm = -1;
  bool has_skull_sd() const { return skull.sd_mm != nullptr; }
  bool from_scan = false;
  struct ScanFit {
    double residual_mm = 0;          // mean model-to-scan distance over the inlier samples
    double inlier_fraction = 0;      // of the model's samples
    bool plausible = true;           // shape within the prior (mahalanobis <= mahalanobis_limit)
    double mahalanobis = 0, mahalanobis_limit = 0;  // of the shape coefficients; limit: chi(K) 99.9 %
  } scan_fit;
};

struct ArrayInfo { std::string name, file, dtype; std::vector<int64_t> shape; };
struct ModelInfo {
  std::string name, file;
  std::vector<std::string> inputs, outputs;
  std::string sha256;
  uint64_t bytes = 0;
  std::string license, version, description;  // the ONNX file's metadata_props (InspectBundle only)
};

struct BundleInfo {
  std::string path, name, version, description, units;
  int schema_version = 0;
  int num_shape = 0, num_expression = 0, num_skull_coeffs = 0, num_skull_vertices = 0;
  float detection_score = 0, nms_iou = 0, presence = 0;
  std::vector<std::string> part_names;
  std::vector<ModelInfo> models;
  std::vector<ArrayInfo> arrays;
  std::string manifest_json;  // the manifest as loaded, key order kept (for `info`)
  uint64_t total_bytes = 0;   // of all files listed
  int num_files = 0;
};

// Loads and validates a bundle and opens every model in it (checking I/O against ONNX Runtime),
// filling each ModelInfo's metadata. What `cranio-cli info` reports. Throws Error.
BundleInfo InspectBundle(const std::string& bundle_path);

// Wall-clock milliseconds spent in each stage of one Predict call.
struct StageTimings {
  double prepare = 0, detector = 0, landmarker = 0, face_fit = 0, skull_regressor = 0, skull_decoder = 0, total = 0;
};

struct PersonResult;  // below: the result of Predictor::PredictPerson
struct PersonView;    // below: one input of it

// How PredictPerson combines the kept views (Python's predict_person(images, joint=...)).
struct PersonOptions {
  // Fit one face shape to all kept views' landmarks in perspective (sdk/cranio/joint_fit.py) when >= 2 views
  // are kept, instead of the precision-weighted mean of their shapes; kept only when plausible (its squared
  // Mahalanobis distance from the mean <= 200), else the mean (PersonResult::combination says which).
  // Measured on synthetic photos only (benchmarks/results/multiview.md); on the real photos and videos tried so
  // far the gate rejects it (Mahalanobis² 233-606).
  bool joint_fit = false;
};

class Predictor {
 public:
  // Loads and validates the bundle (checksums, schema, model I/O). Throws Error.
  static std::unique_ptr<Predictor> Create(const PredictorOptions& options);
  // The same from a bundle held in memory (e.g. read from Android assets): manifest-relative path ->
  // file bytes, including "manifest.json"; options.bundle_path only labels error messages.
  static std::unique_ptr<Predictor> CreateFromMemory(const PredictorOptions& options,
                                                     std::map<std::string, std::vector<uint8_t>> files);
  // The same from the bytes of a zipped bundle (an Android asset, a download): as Create on a .zip file.
  static std::unique_ptr<Predictor> CreateFromZip(const PredictorOptions& options, std::vector<uint8_t> zip);
  ~Predictor();
  Predictor(const Predictor&) = delete;
  Predictor& operator=(const Predictor&) = delete;

  // Thread-safe. Throws Error(kImage) for a bad view; returns {} when no face is found.
  std::vector<Face> Predict(const ImageView& image, StageTimings* timings = nullptr) const;

  // Skull for a 3D face scan (Python's Predictor.predict_scan): the bundle's face model (face_mean,
  // face_shape_basis, ...) is fitted to the surface (a port of sdk/cranio/scan_fit.py), then the skull
  // regressor and decoder run as for photos. Returns one Face with from_scan set. Thread-safe. Throws
  // Error(kScan) for a bad scan or a failed fit ("<name>: face model fit failed: ..."), Error(kNoFace) for
  // a scan with no face in it ("<name>: no face found in scan: <reason>"), Error(kBundle) if the bundle
  // lacks the face model arrays.
  std::vector<Face> PredictScan(const MeshView& scan, const ScanUnits& units = ScanUnits()) const;

  // One skull from several photos of ONE person (Python's Predictor.predict_person, sdk/cranio/person.py):
  // each image's best face is fitted on its own, views whose identity shape is far from the others' are
  // rejected, the rest are combined (precision-weighted) into one shape -> one skull whose sd_mm has its
  // face-fit part scaled for the number of used views. Thread-safe. Throws Error(kImage) for a bad view,
  // Error(kNoFace) when no image has a face, Error(kBundle) when the bundle has no multi-view error model
  // (manifest person_model and the person_* arrays; with joint_fit also the face model arrays),
  // Error(kInvalidArgument) for no images.
  PersonResult PredictPerson(const std::vector<ImageView>& images, const PersonOptions& options = PersonOptions()) const;
  // The same from faces already found (Python's cranio.person.predict_person(predictor, faces, reasons,
  // image_sizes, joint)), e.g. by an app that ran Predict on the photos or video frames itself: views[i]'s
  // has_face, face (image i's best face, from this bundle's Predict) and reason (why none; the kNoFace message
  // quotes it); image_sizes[i] = {width, height} px of image i, {0, 0} when unknown (then no joint fit, as in
  // Python). Their used and mahalanobis2 are ignored. Throws as above, Error(kInvalidArgument) for sizes
  // that do not match the views or a face without this bundle's shape coefficients.
  PersonResult PredictPerson(const std::vector<PersonView>& views, const std::vector<std::array<int, 2>>& image_sizes,
                             const PersonOptions& options = PersonOptions()) const;

  const PredictorOptions& options() const;  // with thresholds resolved from the bundle
  const BundleInfo& bundle_info() const;
  // What the session cache did per model key ("hit", "miss" = written, "rewritten" = a bad entry replaced,
  // "off" = not cached); empty without PredictorOptions::session_cache_dir.
  std::map<std::string, std::string> session_cache_events() const;

  struct Impl;

 private:
  explicit Predictor(std::unique_ptr<Impl> impl);
  std::unique_ptr<Impl> impl_;
};

// One input of PredictPerson: its best face (has_face false: none found, reason says so) and its verdict.
struct PersonView {
  int index = 0;
  bool has_face = false;
  Face face;
  bool used = false;
  std::string reason;        // why it is not used; empty when used
  double mahalanobis2 = -1;  // squared distance of its shape from the other views; < 0: n/a (a lone view)
};

struct PersonResult {
  std::vector<float> shape;         // [K] the combined identity shape
  float jaw = 0;                    // mean over the used views
  std::vector<float> skull_coeffs;  // [50]
  Mesh skull;                       // head frame, mm; sd_mm's face-fit part scaled for the number of used views
                                    // (per vertex for a kept joint fit: person_joint_fit_sd_ratio)
  double skull_sd_mm = -1;          // RMS of skull.sd_mm; < 0 when the bundle has no SD arrays
  double d2_threshold = 0;          // the rejection threshold (squared Mahalanobis)
  std::string combination = "mean";  // "mean" or "joint" (PersonOptions::joint_fit, kept)
  double joint_mahalanobis2 = -1;    // d2 of the joint shape from the mean; < 0: the joint fit did not run
  double joint_max_mahalanobis2 = -1;  // the gate it was compared with (200); < 0: the joint fit did not run
  std::vector<PersonView> views;
  int num_used() const;
};

// What person.json says about each input (name as given, image size) and the skull file written.
struct PersonInput {
  std::string name;
  int width = 0, height = 0;
};
// The cranio.person v1 document (docs/result_schema.md): the Python CLI's keys and values (float32 numbers
// parse back bit for bit; the text is nlohmann-json's, not json.dumps' byte for byte). indent < 0: one line.
// In the library because the C ABI (cranio_person_result_json) and the Java binding return it.
std::string PersonJson(const std::vector<PersonInput>& inputs, const BundleInfo& bundle, const PersonResult& result,
                       const std::string& skull_file, int indent = -1);

// Image preparation shared with the Python runtime (docs/contract.md "Images", "Huge images").
// A tightly packed RGB8 view of the caller's buffer is used in place (no copy); anything else is
// converted into `storage`.
struct PreparedImage {
  const uint8_t* data = nullptr;  // [height, width, 3] RGB
  // Owns the pixels when they had to be converted; new uint8_t[] because a std::vector would zero-fill them
  // first (1.4 ms of the 4.9 of a 4000x3000 downscale on the EPYC VM, speed.md session 10).
  std::unique_ptr<uint8_t[]> storage;
  int width = 0, height = 0;
  int k = 1;                      // integer downscale factor; image-space outputs are multiplied by k
  std::size_t size() const { return std::size_t(width) * std::size_t(height) * 3; }
  std::vector<uint8_t> Bytes() const { return std::vector<uint8_t>(data, data + size()); }
};
PreparedImage PrepareImage(const ImageView& image, int max_side = 2048);

}  // namespace cranio
