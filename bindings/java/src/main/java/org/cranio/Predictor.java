package org.cranio;

import java.nio.ByteBuffer;
import java.nio.file.Path;
import java.util.concurrent.locks.ReentrantReadWriteLock;

/**
 * A loaded bundle with its ONNX Runtime sessions (a {@code cranio_predictor}). Creating one validates the
 * bundle (schema, paths, byte counts, SHA-256, model I/O). Predict calls may run from several threads at
 * once; {@link #close()} waits for running calls and frees the native predictor.
 *
 * <pre>{@code
 * try (Predictor p = Predictor.create(new PredictorOptions().bundlePath("models/default").maxFaces(0));
 *      Result r = p.predictFile(Path.of("photo.jpg"))) {
 *   for (Face f : r.faces()) System.out.println(f.skullCoeffs()[0]);
 * }
 * }</pre>
 */
public final class Predictor implements AutoCloseable {
  private final ReentrantReadWriteLock lock = new ReentrantReadWriteLock();
  private long handle;

  private Predictor(long handle) {
    this.handle = handle;
  }

  /** Loads the bundle at {@code options.bundlePath()} (a directory or a .zip). */
  public static Predictor create(PredictorOptions options) {
    long o = options.toNative();
    try {
      return new Predictor(CranioNative.predictorCreate(o));
    } finally {
      CranioNative.optionsDestroy(o);
    }
  }

  /** Loads the bundle at {@code bundlePath} with default options. */
  public static Predictor create(String bundlePath) {
    return create(new PredictorOptions().bundlePath(bundlePath));
  }

  /**
   * Loads a zipped bundle from its bytes (an Android asset, a download); the bytes are copied.
   * {@code options.bundlePath()}, if set, only labels error messages.
   */
  public static Predictor createFromMemory(PredictorOptions options, byte[] zip) {
    if (zip == null) throw new NullPointerException("zip");
    long o = options.toNative();
    try {
      return new Predictor(CranioNative.predictorCreateFromMemory(o, zip));
    } finally {
      CranioNative.optionsDestroy(o);
    }
  }

  /**
   * The same from a buffer's remaining bytes (position to limit), e.g. an asset memory-mapped with
   * {@code FileChannel.map}; a heap buffer is copied to an array first.
   */
  public static Predictor createFromMemory(PredictorOptions options, ByteBuffer zip) {
    if (!zip.isDirect()) {
      byte[] a = new byte[zip.remaining()];
      zip.duplicate().get(a);
      return createFromMemory(options, a);
    }
    long o = options.toNative();
    try {
      return new Predictor(CranioNative.predictorCreateFromBuffer(o, zip.slice(), zip.remaining()));
    } finally {
      CranioNative.optionsDestroy(o);
    }
  }

  public String bundleName() {
    lock.readLock().lock();
    try {
      return CranioNative.predictorBundleName(live());
    } finally {
      lock.readLock().unlock();
    }
  }

  public String bundleVersion() {
    lock.readLock().lock();
    try {
      return CranioNative.predictorBundleVersion(live());
    } finally {
      lock.readLock().unlock();
    }
  }

  /** Decodes an image file (PNG or JPEG, EXIF orientation applied, as the CLI and the Python runtime) and predicts. */
  public Result predictFile(Path path) {
    lock.readLock().lock();
    try {
      return new Result(CranioNative.predictFile(live(), path.toString()));
    } finally {
      lock.readLock().unlock();
    }
  }

  /** Decodes encoded image bytes (PNG or JPEG file contents) and predicts. */
  public Result predictEncoded(byte[] encoded) {
    if (encoded == null) throw new NullPointerException("encoded");
    lock.readLock().lock();
    try {
      return new Result(CranioNative.predictEncoded(live(), encoded, "image bytes"));
    } finally {
      lock.readLock().unlock();
    }
  }

  /**
   * Predicts on decoded pixels: {@code height} rows of {@code width} pixels, row {@code y} starting at
   * {@code offset + y * strideBytes} ({@code strideBytes} 0 = tightly packed).
   */
  public Result predictPixels(byte[] pixels, int offset, int width, int height, int strideBytes, PixelFormat format) {
    if (pixels == null) throw new NullPointerException("pixels");
    checkPixels(pixels.length - (long) offset, offset, width, height, strideBytes, format);
    lock.readLock().lock();
    try {
      return new Result(CranioNative.predictPixels(live(), pixels, offset, width, height, strideBytes, format.code()));
    } finally {
      lock.readLock().unlock();
    }
  }

  public Result predictPixels(byte[] pixels, int width, int height, int strideBytes, PixelFormat format) {
    return predictPixels(pixels, 0, width, height, strideBytes, format);
  }

  /**
   * The same from a direct buffer's bytes starting at its position (e.g. an Android Bitmap copied with
   * {@code copyPixelsToBuffer} into {@code ByteBuffer.allocateDirect}: RGBA8, stride {@code getRowBytes()});
   * a heap buffer is copied to an array first.
   */
  public Result predictPixels(ByteBuffer pixels, int width, int height, int strideBytes, PixelFormat format) {
    if (!pixels.isDirect()) {
      byte[] a = new byte[pixels.remaining()];
      pixels.duplicate().get(a);
      return predictPixels(a, 0, width, height, strideBytes, format);
    }
    checkPixels(pixels.remaining(), 0, width, height, strideBytes, format);
    lock.readLock().lock();
    try {
      return new Result(CranioNative.predictBuffer(live(), pixels.slice(), width, height, strideBytes, format.code()));
    } finally {
      lock.readLock().unlock();
    }
  }

  /**
   * Skull for a 3D face scan: {@code vertices} [M x 3] in the scan's frame, {@code triangles} [F x 3] or
   * null (a point cloud); {@code units} "mm", "cm", "m", "in", "auto" or millimetres per unit as text.
   */
  public Result predictScan(float[] vertices, int[] triangles, String units) {
    if (vertices == null) throw new NullPointerException("vertices");
    if (vertices.length % 3 != 0 || (triangles != null && triangles.length % 3 != 0))
      throw new CranioException(Status.SCAN, "scan: vertices and triangles must hold 3 values each, got "
          + vertices.length + " and " + (triangles == null ? 0 : triangles.length));
    lock.readLock().lock();
    try {
      return new Result(CranioNative.predictScan(live(), vertices, triangles, units));
    } finally {
      lock.readLock().unlock();
    }
  }

  /**
   * One skull from several photos of ONE person (Python's {@code Predictor.predict_person}): each image's
   * best face is fitted, views whose face does not match the others are rejected, the rest give one skull.
   * Needs a bundle with a multi-view error model (manifest {@code person_model}; else {@link Status#BUNDLE});
   * no face in any image is {@link Status#NO_FACE}. The same as {@code predictPerson(false, files)}.
   */
  public PersonResult predictPerson(Path... files) {
    return predictPerson(false, files);
  }

  /**
   * As {@link #predictPerson(Path...)}; {@code joint} true (Python's {@code predict_person(images, joint=True)}):
   * when at least 2 views are kept, one face shape is fitted to all kept views' landmarks in perspective and kept
   * only when plausible (squared Mahalanobis distance from the views' mean at most 200), else the mean is kept;
   * {@link PersonResult#combination()} says which, {@link PersonResult#jointMahalanobis2()} the distance. A bundle
   * without the face model arrays the joint fit needs is {@link Status#BUNDLE}. {@code joint} false: the mean.
   */
  public PersonResult predictPerson(boolean joint, Path... files) {
    String[] paths = new String[files.length];
    for (int i = 0; i < files.length; i++) paths[i] = files[i].toString();
    lock.readLock().lock();
    try {
      return new PersonResult(CranioNative.predictPersonFiles(live(), paths, joint));
    } finally {
      lock.readLock().unlock();
    }
  }

  @Override
  public void close() {
    lock.writeLock().lock();
    try {
      if (handle != 0) {
        CranioNative.predictorDestroy(handle);
        handle = 0;
      }
    } finally {
      lock.writeLock().unlock();
    }
  }

  private long live() {
    if (handle == 0) throw new IllegalStateException("Predictor is closed");
    return handle;
  }

  // The C ABI reads height rows of the caller's buffer without knowing its size: refuse a short buffer here.
  private static void checkPixels(long available, int offset, int width, int height, int strideBytes,
                                  PixelFormat format) {
    if (format == null) throw new NullPointerException("format");
    if (offset < 0 || available < 0)
      throw new CranioException(Status.IMAGE, "pixel buffer offset " + offset + " is outside the buffer");
    if (width <= 0 || height <= 0)
      throw new CranioException(Status.IMAGE, "image size must be positive, got " + width + "x" + height);
    long row = (long) width * format.bytesPerPixel();
    if (strideBytes != 0 && strideBytes < row)
      throw new CranioException(Status.IMAGE, "stride " + strideBytes + " bytes is shorter than a row of "
          + width + " " + format + " pixels (" + row + " bytes)");
    long stride = strideBytes == 0 ? row : strideBytes;
    long need = (height - 1) * stride + row;
    if (available < need)
      throw new CranioException(Status.IMAGE, "pixel buffer holds " + available + " bytes; a " + width + "x"
          + height + " " + format + " image with stride " + stride + " needs " + need);
  }
}
