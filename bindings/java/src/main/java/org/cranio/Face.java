package org.cranio;

/**
 * One predicted face, copied out of the native result (valid after the {@link Result} is closed). Arrays
 * are this face's own copies, in the C ABI's layout (row-major float32). Image-space values are in
 * input-image pixels; meshes in mm in the head frame (docs/contract.md). For a scan result
 * ({@link Result#isScan()}) the image-only fields (box, keypoints, landmarks) are null. Stages the predictor
 * skipped ({@link PredictorOptions#outputFaceParams}, {@link PredictorOptions#outputSkull}) leave their
 * arrays null and their numbers NaN ({@link #hasFaceParams()}, {@link #hasSkull()}).
 */
public final class Face {
  private final float[] box;
  private final float score;
  private final float[] keypoints;
  private final float[] landmarks;
  private final float[] iris;
  private final float presence;
  private final float[] faceShape;
  private final float[] faceExpression;
  private final float faceJaw;
  private final float[] faceRotation;
  private final float[] faceTranslation;
  private final float faceScale;
  private final float[] skullCoeffs;
  private final float[] skullVertices;
  private final float[] skullSd;
  private final boolean hasFaceParams;
  private final boolean hasSkull;
  private final double skullSdMm;
  private final double scanResidualMm;
  private final double scanInlierFraction;

  Face(long result, int i, boolean scan) {
    box = scan ? null : CranioNative.resultBox(result, i);
    score = CranioNative.resultScore(result, i);
    keypoints = scan ? null : CranioNative.resultKeypoints(result, i);
    landmarks = scan ? null : CranioNative.resultLandmarks(result, i);
    iris = scan ? null : CranioNative.resultIris(result, i);
    presence = CranioNative.resultPresence(result, i);
    hasFaceParams = CranioNative.resultHasFaceParams(result, i);
    hasSkull = CranioNative.resultHasSkull(result, i);
    faceShape = hasFaceParams ? CranioNative.resultFaceShape(result, i) : null;
    faceExpression = hasFaceParams ? CranioNative.resultFaceExpression(result, i) : null;
    faceJaw = hasFaceParams ? CranioNative.resultFaceJaw(result, i) : Float.NaN;
    faceRotation = hasFaceParams ? CranioNative.resultFaceRotation(result, i) : null;
    faceTranslation = hasFaceParams ? CranioNative.resultFaceTranslation(result, i) : null;
    faceScale = hasFaceParams ? CranioNative.resultFaceScale(result, i) : Float.NaN;
    skullCoeffs = hasSkull ? CranioNative.resultSkullCoeffs(result, i) : null;
    skullVertices = hasSkull ? CranioNative.resultSkullVertices(result, i) : null;
    double[] rms = {-1};
    skullSd = hasSkull ? CranioNative.resultSkullSd(result, i, rms) : null;
    skullSdMm = skullSd == null ? Double.NaN : rms[0];
    if (scan) {
      double[] fit = CranioNative.resultScanFit(result, i);
      scanResidualMm = fit[0];
      scanInlierFraction = fit[1];
    } else {
      scanResidualMm = Double.NaN;
      scanInlierFraction = Double.NaN;
    }
  }

  /** xmin, ymin, xmax, ymax (px); null for a scan face. */
  public float[] box() { return box; }
  public float score() { return score; }
  /** 6 x (x, y) px, MediaPipe order; null for a scan face. */
  public float[] keypoints() { return keypoints; }
  /** 468 x (x, y, z) px (478 with an attention-mesh bundle: + 10 iris points); null for a scan face. */
  public float[] landmarks() { return landmarks; }
  public int numLandmarks() { return landmarks == null ? 0 : landmarks.length / 3; }
  /** (x, y, radius) px of the subject's right then left iris [6]; null for 468-point bundles and scans. */
  public float[] iris() { return iris; }
  public float presence() { return presence; }
  /** Whether the face fit ran (face* fields set): false with {@link PredictorOptions#outputFaceParams} off. */
  public boolean hasFaceParams() { return hasFaceParams; }
  /** Whether the skull ran (skull* fields set): false with {@link PredictorOptions#outputSkull} off. */
  public boolean hasSkull() { return hasSkull; }
  /** Face model shape coefficients [K] (SD units). */
  public float[] faceShape() { return faceShape; }
  /** Expression coefficients [E]. */
  public float[] faceExpression() { return faceExpression; }
  /** Mouth opening (rad). */
  public float faceJaw() { return faceJaw; }
  /** Axis-angle head to camera (rad) [3]. */
  public float[] faceRotation() { return faceRotation; }
  /** [3] px (scan: scan units). */
  public float[] faceTranslation() { return faceTranslation; }
  /** Pixels per mm (scan: scan units per mm). */
  public float faceScale() { return faceScale; }
  /** Skull PCA coefficients [50] (SD units). */
  public float[] skullCoeffs() { return skullCoeffs; }
  /** Skull vertices [V x 3] (mm, head frame; scan: the scan's frame and units). */
  public float[] skullVertices() { return skullVertices; }
  public int numSkullVertices() { return skullVertices == null ? 0 : skullVertices.length / 3; }
  public boolean hasSkullSd() { return skullSd != null; }
  /** Per-vertex SD (mm per axis) [V], or null (bundle without it, scan input). */
  public float[] skullSd() { return skullSd; }
  /** RMS of {@link #skullSd()} (JSON skull_sd_mm), NaN when there is none. */
  public double skullSdMm() { return skullSdMm; }
  /** Scan faces: mean fit residual (mm); NaN for photos. */
  public double scanResidualMm() { return scanResidualMm; }
  /** Scan faces: inlier fraction; NaN for photos. */
  public double scanInlierFraction() { return scanInlierFraction; }
}
