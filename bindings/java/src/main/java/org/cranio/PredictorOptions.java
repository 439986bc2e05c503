package org.cranio;

/**
 * What a {@link Predictor} is created with: the C ABI's {@code cranio_options}, the same options as Python's
 * {@code cranio.PredictorOptions} and C++ {@code cranio::PredictorOptions}. Unset fields keep the C ABI's
 * defaults (1 thread, the bundle's thresholds, max 1 face, short range with the full-range fallback,
 * re-crop on, {@link Sex#UNKNOWN}, every stage).
 * Values are checked by the C ABI when the predictor is created; a bad one is a {@link CranioException}
 * ({@link Status#INVALID_ARGUMENT}) naming the field.
 */
public final class PredictorOptions {
  private String bundlePath;
  private Integer numThreads;
  private Float scoreThreshold;
  private Float presenceThreshold;
  private Integer maxFaces;
  private Boolean fullRange;
  private Boolean fallback;
  private Boolean recrop;
  private Boolean refineLandmarks;
  private Sex sex;
  private Boolean outputFaceParams;
  private Boolean outputSkull;
  private String sessionCacheDir;

  /** Bundle directory or .zip; with {@link Predictor#createFromMemory} it only labels error messages. */
  public PredictorOptions bundlePath(String path) {
    this.bundlePath = path;
    return this;
  }

  /** ONNX Runtime intra-op threads, 1..256. */
  public PredictorOptions numThreads(int n) {
    this.numThreads = n;
    return this;
  }

  /** Detection score threshold in [0, 1]; below 0 = the bundle's default. */
  public PredictorOptions scoreThreshold(float t) {
    this.scoreThreshold = t;
    return this;
  }

  /** Landmark presence threshold in [0, 1]; below 0 = the bundle's default. */
  public PredictorOptions presenceThreshold(float t) {
    this.presenceThreshold = t;
    return this;
  }

  /** Keep the first n detections by score; 0 = all faces. */
  public PredictorOptions maxFaces(int n) {
    this.maxFaces = n;
    return this;
  }

  /** Use only the full-range detector (small or distant faces). */
  public PredictorOptions fullRange(boolean on) {
    this.fullRange = on;
    return this;
  }

  /**
   * With the short-range detector, also run the bundle's full-range one when it finds fewer faces than
   * maxFaces (default on).
   */
  public PredictorOptions fallback(boolean on) {
    this.fallback = on;
    return this;
  }

  /** Crop again from the landmarks when presence is low or their roll is off (default on). */
  public PredictorOptions recrop(boolean on) {
    this.recrop = on;
    return this;
  }

  /**
   * Run the bundle's 478-point attention mesh (refined eyes and lips, the iris) instead of its 468-point
   * landmarker, as MediaPipe's refine_landmarks (default off: it finds fewer hard faces). Creating the
   * predictor on a bundle without it (the mobile one) is a {@link CranioException} ({@link Status#BUNDLE}).
   */
  public PredictorOptions refineLandmarks(boolean on) {
    this.refineLandmarks = on;
    return this;
  }

  /** The subject's sex, the skull regressor's covariate (default {@link Sex#UNKNOWN}). */
  public PredictorOptions sex(Sex sex) {
    if (sex == null) throw new IllegalArgumentException("sex must be Sex.UNKNOWN, FEMALE or MALE, not null");
    this.sex = sex;
    return this;
  }

  /**
   * Run the face fit (default on). Off = landmarks only, as MediaPipe's output flags: the face fit and skull
   * sessions are not opened and {@link Face#hasFaceParams()} is false; needs {@link #outputSkull} off too
   * (else creating the predictor is a {@link CranioException}, {@link Status#INVALID_ARGUMENT}).
   */
  public PredictorOptions outputFaceParams(boolean on) {
    this.outputFaceParams = on;
    return this;
  }

  /**
   * Run the skull regressor and decoder (default on). Off = the face fit without a skull: their sessions are
   * not opened and {@link Face#hasSkull()} is false; predictScan / predictPerson then fail.
   */
  public PredictorOptions outputSkull(boolean on) {
    this.outputSkull = on;
    return this;
  }

  /**
   * A directory keeping each model's ONNX Runtime-optimised graph for this machine (default none = off):
   * later predictors open faster with bitwise the same outputs; the same files as Python's
   * {@code session_cache_dir} (docs/session_cache.md). A bad entry is rewritten, an unwritable directory gives
   * one warning on stderr: never an exception.
   */
  public PredictorOptions sessionCacheDir(String dir) {
    this.sessionCacheDir = dir;
    return this;
  }

  public String bundlePath() {
    return bundlePath;
  }

  // A cranio_options handle with every set field applied (the C ABI checks each); the caller destroys it.
  long toNative() {
    long o = CranioNative.optionsCreate();
    try {
      if (bundlePath != null) CranioNative.optionsSetBundlePath(o, bundlePath);
      if (numThreads != null) CranioNative.optionsSetNumThreads(o, numThreads);
      if (scoreThreshold != null) CranioNative.optionsSetScoreThreshold(o, scoreThreshold);
      if (presenceThreshold != null) CranioNative.optionsSetPresenceThreshold(o, presenceThreshold);
      if (maxFaces != null) CranioNative.optionsSetMaxFaces(o, maxFaces);
      if (fullRange != null) CranioNative.optionsSetFullRange(o, fullRange);
      if (fallback != null) CranioNative.optionsSetFallback(o, fallback);
      if (recrop != null) CranioNative.optionsSetRecrop(o, recrop);
      if (refineLandmarks != null) CranioNative.optionsSetRefineLandmarks(o, refineLandmarks);
      if (sex != null) CranioNative.optionsSetSex(o, sex.code());
      if (outputFaceParams != null) CranioNative.optionsSetOutputFaceParams(o, outputFaceParams);
      if (outputSkull != null) CranioNative.optionsSetOutputSkull(o, outputSkull);
      if (sessionCacheDir != null) CranioNative.optionsSetSessionCacheDir(o, sessionCacheDir);
      return o;
    } catch (RuntimeException e) {
      CranioNative.optionsDestroy(o);
      throw e;
    }
  }
}
