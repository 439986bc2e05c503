package org.cranio;

import java.nio.ByteBuffer;

/**
 * The JNI shim (libcranio_jni, src/main/native/cranio_jni.cc): one method per C ABI function, handles as
 * longs. A failing call throws {@link CranioException} with {@code cranio_last_error()}'s text.
 * Loaded from the path in the system property {@code cranio.jni.library} if set, else by
 * {@code System.loadLibrary("cranio_jni")} ({@code java.library.path}; on Android the APK's
 * {@code lib/<abi>/libcranio_jni.so}).
 */
final class CranioNative {
  static {
    String path = System.getProperty("cranio.jni.library");
    if (path != null && !path.isEmpty()) {
      System.load(path);
    } else {
      System.loadLibrary("cranio_jni");
    }
  }

  private CranioNative() {}

  static native String version();

  static native long optionsCreate();
  static native void optionsDestroy(long options);
  static native void optionsSetBundlePath(long options, String path);
  static native void optionsSetNumThreads(long options, int numThreads);
  static native void optionsSetScoreThreshold(long options, float threshold);
  static native void optionsSetPresenceThreshold(long options, float threshold);
  static native void optionsSetMaxFaces(long options, int maxFaces);
  static native void optionsSetFullRange(long options, boolean fullRange);
  static native void optionsSetFallback(long options, boolean fallback);
  static native void optionsSetRecrop(long options, boolean recrop);
  static native void optionsSetRefineLandmarks(long options, boolean refineLandmarks);
  static native void optionsSetSex(long options, int sex);
  static native void optionsSetOutputFaceParams(long options, boolean outputFaceParams);
  static native void optionsSetOutputSkull(long options, boolean outputSkull);
  static native void optionsSetSessionCacheDir(long options, String dir);

  static native long predictorCreate(long options);
  static native long predictorCreateFromMemory(long options, byte[] zip);
  static native long predictorCreateFromBuffer(long options, ByteBuffer directZip, long size);
  static native void predictorDestroy(long predictor);
  static native String predictorBundleName(long predictor);
  static native String predictorBundleVersion(long predictor);

  static native long predictPixels(long predictor, byte[] data, int offset, int width, int height, long stride,
                                   int format);
  static native long predictBuffer(long predictor, ByteBuffer direct, int width, int height, long stride, int format);
  static native long predictEncoded(long predictor, byte[] data, String name);
  static native long predictFile(long predictor, String path);
  static native long predictScan(long predictor, float[] vertices, int[] triangles, String units);

  static native void resultDestroy(long result);
  static native int resultNumFaces(long result);
  static native int resultImageWidth(long result);
  static native int resultImageHeight(long result);
  static native boolean resultIsScan(long result);
  static native float[] resultBox(long result, int face);
  static native float resultScore(long result, int face);
  static native float[] resultKeypoints(long result, int face);
  static native float[] resultLandmarks(long result, int face);
  /** {right x, y, radius, left x, y, radius} px, or null (468-point bundles, scans). */
  static native float[] resultIris(long result, int face);
  static native float resultPresence(long result, int face);
  static native boolean resultHasFaceParams(long result, int face);
  static native boolean resultHasSkull(long result, int face);
  static native float[] resultFaceShape(long result, int face);
  static native float[] resultFaceExpression(long result, int face);
  static native float resultFaceJaw(long result, int face);
  static native float[] resultFaceRotation(long result, int face);
  static native float[] resultFaceTranslation(long result, int face);
  static native float resultFaceScale(long result, int face);
  static native float[] resultSkullCoeffs(long result, int face);
  static native float[] resultSkullVertices(long result, int face);
  static native int[] resultSkullFaces(long result);
  static native byte[] resultSkullParts(long result);
  /** null when the result has no SD (bundle without skull_sd arrays, scan input); rms[0] receives the RMS. */
  static native float[] resultSkullSd(long result, int face, double[] rms);
  /** {residual_mm, inlier_fraction}. */
  static native double[] resultScanFit(long result, int face);
  static native void resultSaveSkull(long result, int face, String path);

  static native long predictPersonFiles(long predictor, String[] paths, boolean joint);
  static native void personDestroy(long person);
  static native int personNumViews(long person);
  static native int personNumUsed(long person);
  static native int personCombination(long person);
  static native double personJointMahalanobis2(long person);
  static native int personViewUsed(long person, int view);
  static native double personViewMahalanobis2(long person, int view);
  static native float[] personShape(long person);
  static native float[] personSkullVertices(long person);
  static native float[] personSkullSd(long person, double[] rms);
  static native String personJson(long person, String skullFile);
}
