package org.cranio;

/** The C ABI's {@code cranio_status} codes (cranio_c.h), as carried by {@link CranioException}. */
public enum Status {
  OK(0),
  INVALID_ARGUMENT(1),
  BUNDLE(2),
  IMAGE(3),
  RUNTIME(4),
  OUT_OF_MEMORY(5),
  /** A bad scan mesh, or the face model could not be fitted to it. */
  SCAN(6),
  /** {@link Predictor#predictScan}: a scan that holds no face; {@link Predictor#predictPerson}: no face in any image. */
  NO_FACE(7);

  private final int code;

  Status(int code) {
    this.code = code;
  }

  /** The numeric {@code cranio_status}. */
  public int code() {
    return code;
  }

  /** The status for a C ABI code; an unknown code (a newer library) reads as {@link #RUNTIME}. */
  public static Status fromCode(int code) {
    for (Status s : values()) {
      if (s.code == code) return s;
    }
    return RUNTIME;
  }
}
