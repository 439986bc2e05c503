package org.cranio;

/**
 * Pixel layouts {@link Predictor#predictPixels} accepts ({@code cranio_pixel_format}). 16-bit formats
 * hold native-endian samples ({@link java.nio.ByteOrder#nativeOrder()}). Alpha is dropped without
 * blending, gray is replicated, 16-bit samples become {@code v >> 8} (docs/contract.md).
 */
public enum PixelFormat {
  RGB8(0, 3),
  /** Android's {@code Bitmap.Config.ARGB_8888} as {@code copyPixelsToBuffer} writes it (R, G, B, A bytes). */
  RGBA8(1, 4),
  BGRA8(2, 4),
  BGR8(3, 3),
  GRAY8(4, 1),
  GRAY16(5, 2),
  RGB16(6, 6),
  RGBA16(7, 8);

  private final int code;
  private final int bytesPerPixel;

  PixelFormat(int code, int bytesPerPixel) {
    this.code = code;
    this.bytesPerPixel = bytesPerPixel;
  }

  public int code() {
    return code;
  }

  public int bytesPerPixel() {
    return bytesPerPixel;
  }
}
