package org.cranio;

import java.nio.file.Path;
import java.util.ArrayList;
import java.util.Collections;
import java.util.List;

/**
 * What one predict call returned (a {@code cranio_result}). Faces, topology and sizes are copied into
 * Java on construction; the native result is kept only for {@link #saveSkull} and freed by
 * {@link #close()} (use try-with-resources). No face is not an error: {@link #faces()} is empty.
 */
public final class Result implements AutoCloseable {
  private long handle;
  private final int imageWidth;
  private final int imageHeight;
  private final boolean scan;
  private final List<Face> faces;
  private final int[] skullTriangles;
  private final byte[] skullParts;

  Result(long handle) {
    this.handle = handle;
    try {
      imageWidth = CranioNative.resultImageWidth(handle);
      imageHeight = CranioNative.resultImageHeight(handle);
      scan = CranioNative.resultIsScan(handle);
      int n = CranioNative.resultNumFaces(handle);
      List<Face> list = new ArrayList<>(n);
      for (int i = 0; i < n; i++) list.add(new Face(handle, i, scan));
      faces = Collections.unmodifiableList(list);
      skullTriangles = n > 0 ? CranioNative.resultSkullFaces(handle) : new int[0];
      skullParts = n > 0 ? CranioNative.resultSkullParts(handle) : new byte[0];
    } catch (RuntimeException e) {
      close();
      throw e;
    }
  }

  /** Input image size before any integer downscale (0 for a scan). */
  public int imageWidth() { return imageWidth; }
  public int imageHeight() { return imageHeight; }
  /** True for {@link Predictor#predictScan} results. */
  public boolean isScan() { return scan; }
  public List<Face> faces() { return faces; }
  /** Skull triangles [F x 3] vertex indices, shared by every face (empty when there is no face). */
  public int[] skullTriangles() { return skullTriangles; }
  /** Part label per skull vertex [V]: 0 cranium, 1 mandible, 2 upper teeth, 3 lower teeth. */
  public byte[] skullParts() { return skullParts; }

  /** Writes face's skull mesh by extension (.obj .ply .stl), byte-identical to the Python runtime's. */
  public synchronized void saveSkull(int face, Path path) {
    if (handle == 0) throw new IllegalStateException("Result is closed");
    CranioNative.resultSaveSkull(handle, face, path.toString());
  }

  @Override
  public synchronized void close() {
    if (handle != 0) {
      CranioNative.resultDestroy(handle);
      handle = 0;
    }
  }
}
