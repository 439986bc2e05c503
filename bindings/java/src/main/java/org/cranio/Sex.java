package org.cranio;

/**
 * The subject's sex, the skull regressor's covariate: the C ABI's {@code cranio_sex} ({@code CRANIO_SEX_*}),
 * C++ {@code cranio::Sex} and Python's {@code PredictorOptions.sex} strings "unknown" / "female" / "male".
 * The covariate values (male 1, female 0, unknown 0.5) are mapped in one place, the native library.
 */
public enum Sex {
  UNKNOWN(0),
  FEMALE(1),
  MALE(2);

  private final int code;

  Sex(int code) {
    this.code = code;
  }

  /** The numeric {@code cranio_sex}. */
  public int code() {
    return code;
  }
}
