package org.cranio;

import java.util.OptionalDouble;

/**
 * One skull from several photos of one person ({@link Predictor#predictPerson}; a
 * {@code cranio_person_result}): the combined identity shape, the skull (mm, head frame, the topology of
 * {@link Result#skullTriangles()}) with its SD scaled for the number of used views, and per input view
 * whether it was used, and how the views were combined ({@link #combination()}). Values are copied on construction; {@link #close()} frees the native result.
 */
public final class PersonResult implements AutoCloseable {
  private long handle;
  private final boolean[] viewUsed;
  private final double[] viewMahalanobis2;
  private final int numUsed;
  private final String combination;
  private final OptionalDouble jointMahalanobis2;
  private final float[] shape;
  private final float[] skullVertices;
  private final float[] skullSd;
  private final double skullSdMm;

  PersonResult(long handle) {
    this.handle = handle;
    try {
      int n = CranioNative.personNumViews(handle);
      viewUsed = new boolean[n];
      viewMahalanobis2 = new double[n];
      for (int i = 0; i < n; i++) {
        viewUsed[i] = CranioNative.personViewUsed(handle, i) == 1;
        double d2 = CranioNative.personViewMahalanobis2(handle, i);
        viewMahalanobis2[i] = d2 < 0 ? Double.NaN : d2;
      }
      numUsed = CranioNative.personNumUsed(handle);
      int c = CranioNative.personCombination(handle);
      if (c != 0 && c != 1) throw new IllegalStateException("cranio_person_result_combination returned " + c);
      combination = c == 1 ? "joint" : "mean";
      double jd2 = CranioNative.personJointMahalanobis2(handle);
      jointMahalanobis2 = jd2 < 0 ? OptionalDouble.empty() : OptionalDouble.of(jd2);
      shape = CranioNative.personShape(handle);
      skullVertices = CranioNative.personSkullVertices(handle);
      double[] rms = {-1};
      skullSd = CranioNative.personSkullSd(handle, rms);
      skullSdMm = skullSd == null ? Double.NaN : rms[0];
    } catch (RuntimeException e) {
      close();
      throw e;
    }
  }

  public int numViews() { return viewUsed.length; }
  public int numUsed() { return numUsed; }
  /** Whether input {@code view} went into the skull (false: no face, or its face did not match the others). */
  public boolean viewUsed(int view) { return viewUsed[view]; }
  /** Squared Mahalanobis distance of the view's shape from the other views; NaN when none (no face, a lone view). */
  public double viewMahalanobis2(int view) { return viewMahalanobis2[view]; }
  /**
   * How the views were combined: "mean" (the precision-weighted mean of the kept views' shapes) or "joint" (one
   * shape fitted to all kept views' landmarks, {@link Predictor#predictPerson(boolean, java.nio.file.Path...)} with joint true,
   * kept because plausible); Python's {@code PersonResult.combination}.
   */
  public String combination() { return combination; }
  /**
   * Squared Mahalanobis distance of the joint fit's shape from the mean (the joint fit is kept when at most 200);
   * empty when the joint fit did not run (not asked for, fewer than 2 kept views). Python's
   * {@code PersonResult.joint_mahalanobis2}.
   */
  public OptionalDouble jointMahalanobis2() { return jointMahalanobis2; }
  /** The combined identity shape [K]. */
  public float[] shape() { return shape; }
  /** Skull vertices [V x 3] (mm, head frame). */
  public float[] skullVertices() { return skullVertices; }
  /** Per-vertex SD [V] (mm per axis), or null (bundle without the SD arrays). */
  public float[] skullSd() { return skullSd; }
  /** RMS of {@link #skullSd()}, NaN when there is none. */
  public double skullSdMm() { return skullSdMm; }

  /** The cranio.person JSON document (docs/result_schema.md) naming {@code skullFile}, without per-view inputs. */
  public synchronized String json(String skullFile) {
    if (handle == 0) throw new IllegalStateException("PersonResult is closed");
    return CranioNative.personJson(handle, skullFile);
  }

  @Override
  public synchronized void close() {
    if (handle != 0) {
      CranioNative.personDestroy(handle);
      handle = 0;
    }
  }
}
