package org.cranio;

/** Library-wide facts. */
public final class Cranio {
  private Cranio() {}

  /** The native library's version ({@code cranio_version()}). */
  public static String version() {
    return CranioNative.version();
  }
}
