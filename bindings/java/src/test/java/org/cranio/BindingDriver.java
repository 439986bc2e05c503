package org.cranio;

import java.io.IOException;
import java.io.PrintStream;
import java.nio.ByteBuffer;
import java.nio.ByteOrder;
import java.nio.charset.StandardCharsets;
import java.nio.file.Files;
import java.nio.file.Path;
import java.util.Arrays;
import java.util.List;

/**
 * Driver for tests/test_java_binding.py (not a unit test: the numbers are compared with the Python
 * runtime's there).
 *
 * <pre>
 * predict BUNDLE OUT_DIR OPTIONS SPEC...      OPTIONS = maxFaces=N[,fallback=0|1][,recrop=0|1][,sex=unknown|female|male][,fullRange=0|1][,refineLandmarks=0|1][,outputFaceParams=0|1][,outputSkull=0|1][,sessionCacheDir=DIR]   SPEC = tag=file:PATH | tag=bytes:PATH
 *                                            | tag=pixels:RAW:W:H:STRIDE:FORMAT | tag=direct:RAW:W:H:STRIDE:FORMAT
 *   BUNDLE "memory:ZIP" loads the zip's bytes with Predictor.createFromMemory. Writes OUT_DIR/tag/: info.txt
 *   (faces width height), per face i: i_NAME.f32 arrays (little-endian) and i_scalars.f64, i_skull.obj.
 * person BUNDLE OUT_DIR [--joint] FILE...
 *   Predictor.predictPerson (--joint: predictPerson(true, ...)): OUT_DIR/views.txt (used 0/1 and mahalanobis2 per
 *   view), combination.txt (combination and jointMahalanobis2, NaN when empty), shape.f32, skull_vertices.f32,
 *   skull_sd.f32, person.json.
 * scan BUNDLE OUT_DIR VERTICES.f32 TRIANGLES.i32 UNITS
 *   Predictor.predictScan; writes OUT_DIR/scan/ as predict does (no box, keypoints, landmarks) plus i_scan.f64.
 * bench BUNDLE IMAGE N
 *   N predictFile calls after one warm-up: per call the native predict (decode + pipeline) and the copy of the
 *   result into Java objects (Result/Face), as this thread's CPU ms and wall ms (benchmarks/bench_java.py).
 * errors BUNDLE MISSING_BUNDLE JUNK_FILE MISSING_FILE
 *   One line per misuse: name TAB status TAB message (or name TAB OK / name TAB JavaExceptionClass TAB message).
 * </pre>
 */
public final class BindingDriver {
  private BindingDriver() {}

  public static void main(String[] args) throws IOException {
    if (args.length > 0 && args[0].equals("predict")) {
      predict(args);
    } else if (args.length > 0 && args[0].equals("person")) {
      person(args);
    } else if (args.length > 0 && args[0].equals("scan")) {
      scan(args);
    } else if (args.length > 0 && args[0].equals("bench")) {
      bench(args[1], args[2], Integer.parseInt(args[3]));
    } else if (args.length > 0 && args[0].equals("errors")) {
      errors(args[1], args[2], Path.of(args[3]), args[4]);
    } else {
      System.err.println("usage: BindingDriver predict|errors ...");
      System.exit(2);
    }
  }

  private static Predictor open(String bundle, String options) throws IOException {
    PredictorOptions o = new PredictorOptions().numThreads(1);
    for (String kv : options.split(",")) {
      String k = kv.substring(0, kv.indexOf('=')), v = kv.substring(k.length() + 1);
      switch (k) {
        case "maxFaces": o.maxFaces(Integer.parseInt(v)); break;
        case "fallback": o.fallback(v.equals("1")); break;
        case "recrop": o.recrop(v.equals("1")); break;
        case "fullRange": o.fullRange(v.equals("1")); break;
        case "refineLandmarks": o.refineLandmarks(v.equals("1")); break;
        case "sex": o.sex(Sex.valueOf(v.toUpperCase(java.util.Locale.ROOT))); break;
        case "outputFaceParams": o.outputFaceParams(v.equals("1")); break;
        case "outputSkull": o.outputSkull(v.equals("1")); break;
        case "sessionCacheDir": o.sessionCacheDir(v); break;
        default: throw new IllegalArgumentException("unknown option " + k);
      }
    }
    if (bundle.startsWith("memory:")) {
      Path zip = Path.of(bundle.substring(7));
      return Predictor.createFromMemory(o.bundlePath(zip.getFileName().toString()), Files.readAllBytes(zip));
    }
    return Predictor.create(o.bundlePath(bundle));
  }

  private static void predict(String[] args) throws IOException {
    Path out = Path.of(args[2]);
    try (Predictor p = open(args[1], args[3])) {
      System.out.println("bundle " + p.bundleName() + " " + p.bundleVersion() + " native " + Cranio.version());
      for (String spec : Arrays.asList(args).subList(4, args.length)) {
        String tag = spec.substring(0, spec.indexOf('='));
        String[] f = spec.substring(tag.length() + 1).split(":");
        try (Result r = run(p, f)) {
          write(r, Files.createDirectories(out.resolve(tag)));
        }
      }
    }
  }

  private static Result run(Predictor p, String[] f) throws IOException {
    switch (f[0]) {
      case "file":
        return p.predictFile(Path.of(f[1]));
      case "bytes":
        return p.predictEncoded(Files.readAllBytes(Path.of(f[1])));
      case "pixels":
      case "direct": {
        byte[] raw = Files.readAllBytes(Path.of(f[1]));
        int w = Integer.parseInt(f[2]), h = Integer.parseInt(f[3]), stride = Integer.parseInt(f[4]);
        PixelFormat fmt = PixelFormat.valueOf(f[5]);
        if (f[0].equals("pixels")) return p.predictPixels(raw, w, h, stride, fmt);
        ByteBuffer b = ByteBuffer.allocateDirect(raw.length + 7);
        b.position(7);  // a buffer whose position is not 0: the bytes start there
        b.put(raw).position(7);
        return p.predictPixels(b, w, h, stride, fmt);
      }
      default:
        throw new IllegalArgumentException("unknown input kind " + f[0]);
    }
  }

  private static void scan(String[] args) throws IOException {
    ByteBuffer v = ByteBuffer.wrap(Files.readAllBytes(Path.of(args[3]))).order(ByteOrder.LITTLE_ENDIAN);
    ByteBuffer t = ByteBuffer.wrap(Files.readAllBytes(Path.of(args[4]))).order(ByteOrder.LITTLE_ENDIAN);
    float[] vertices = new float[v.remaining() / 4];
    int[] triangles = new int[t.remaining() / 4];
    v.asFloatBuffer().get(vertices);
    t.asIntBuffer().get(triangles);
    try (Predictor p = Predictor.create(new PredictorOptions().bundlePath(args[1]).numThreads(1));
         Result r = p.predictScan(vertices, triangles, args[5])) {
      Path dir = Files.createDirectories(Path.of(args[2]).resolve("scan"));
      write(r, dir);
      for (int i = 0; i < r.faces().size(); i++) {
        Face f = r.faces().get(i);
        ByteBuffer b = ByteBuffer.allocate(16).order(ByteOrder.LITTLE_ENDIAN);
        b.asDoubleBuffer().put(new double[] {f.scanResidualMm(), f.scanInlierFraction()});
        Files.write(dir.resolve(i + "_scan.f64"), b.array());
      }
    }
  }

  private static void person(String[] args) throws IOException {
    Path out = Files.createDirectories(Path.of(args[2]));
    boolean joint = args.length > 3 && args[3].equals("--joint");
    Path[] files = Arrays.stream(args).skip(joint ? 4 : 3).map(Path::of).toArray(Path[]::new);
    try (Predictor p = Predictor.create(new PredictorOptions().bundlePath(args[1]).numThreads(1));
         PersonResult r = joint ? p.predictPerson(true, files) : p.predictPerson(files)) {
      StringBuilder v = new StringBuilder(r.numUsed() + "\n");
      for (int i = 0; i < r.numViews(); i++) v.append(r.viewUsed(i) ? 1 : 0).append(' ').append(r.viewMahalanobis2(i)).append('\n');
      Files.write(out.resolve("views.txt"), v.toString().getBytes(StandardCharsets.UTF_8));
      Files.write(out.resolve("combination.txt"), (r.combination() + " " + r.jointMahalanobis2().orElse(Double.NaN)
          + "\n").getBytes(StandardCharsets.UTF_8));
      f32(out, "shape", r.shape());
      f32(out, "skull_vertices", r.skullVertices());
      if (r.skullSd() != null) f32(out, "skull_sd", r.skullSd());
      Files.write(out.resolve("person.json"), r.json("skull.obj").getBytes(StandardCharsets.UTF_8));
    }
  }

  // This thread's CPU time (ns resolution; ONNX Runtime with 1 intra-op thread runs on the calling thread).
  private static long cpuNanos() {
    return java.lang.management.ManagementFactory.getThreadMXBean().getCurrentThreadCpuTime();
  }

  private static void bench(String bundle, String image, int n) {
    try (Predictor p = Predictor.create(new PredictorOptions().bundlePath(bundle).numThreads(1))) {
      long h = CranioNative.predictFile(handleOf(p), image);
      new Result(h).close();  // warm-up: first-run allocations, JIT of the copy path
      long predictCpu = 0, predictWall = 0, copyCpu = 0, copyWall = 0;
      int faces = 0;
      for (int i = 0; i < n; i++) {
        long c0 = cpuNanos(), w0 = System.nanoTime();
        h = CranioNative.predictFile(handleOf(p), image);
        long c1 = cpuNanos(), w1 = System.nanoTime();
        try (Result r = new Result(h)) {
          faces = r.faces().size();
        }
        long c2 = cpuNanos(), w2 = System.nanoTime();
        predictCpu += c1 - c0;
        predictWall += w1 - w0;
        copyCpu += c2 - c1;
        copyWall += w2 - w1;
      }
      System.out.printf(java.util.Locale.ROOT,
          "{\"n\": %d, \"faces\": %d, \"predict_cpu_ms\": %.3f, \"predict_wall_ms\": %.3f, "
              + "\"copy_cpu_ms\": %.4f, \"copy_wall_ms\": %.4f}%n",
          n, faces, predictCpu / 1e6 / n, predictWall / 1e6 / n, copyCpu / 1e6 / n, copyWall / 1e6 / n);
    }
  }

  // The native predictor handle (same package), to time the C ABI call apart from the Java copy.
  private static long handleOf(Predictor p) {
    try {
      java.lang.reflect.Field f = Predictor.class.getDeclaredField("handle");
      f.setAccessible(true);
      return f.getLong(p);
    } catch (ReflectiveOperationException e) {
      throw new IllegalStateException(e);
    }
  }

  private static void write(Result r, Path dir) throws IOException {
    List<Face> faces = r.faces();
    Files.write(dir.resolve("info.txt"), (faces.size() + " " + r.imageWidth() + " " + r.imageHeight() + " "
        + r.skullTriangles().length + " " + r.skullParts().length + "\n").getBytes(StandardCharsets.UTF_8));
    if (!faces.isEmpty()) {
      ByteBuffer t = ByteBuffer.allocate(r.skullTriangles().length * 4).order(ByteOrder.LITTLE_ENDIAN);
      t.asIntBuffer().put(r.skullTriangles());
      Files.write(dir.resolve("skull_triangles.i32"), t.array());
      Files.write(dir.resolve("skull_parts.u8"), r.skullParts());
    }
    for (int i = 0; i < faces.size(); i++) {
      Face x = faces.get(i);
      f32(dir, i, "box", x.box());
      f32(dir, i, "keypoints", x.keypoints());
      f32(dir, i, "landmarks", x.landmarks());
      if (x.iris() != null) f32(dir, i, "iris", x.iris());
      f32(dir, i, "face_shape", x.faceShape());
      f32(dir, i, "face_expression", x.faceExpression());
      f32(dir, i, "face_rotation", x.faceRotation());
      f32(dir, i, "face_translation", x.faceTranslation());
      f32(dir, i, "skull_coeffs", x.skullCoeffs());
      f32(dir, i, "skull_vertices", x.skullVertices());
      if (x.hasSkullSd()) f32(dir, i, "skull_sd", x.skullSd());
      double[] s = {x.score(), x.presence(), x.faceJaw(), x.faceScale(), x.skullSdMm()};
      ByteBuffer b = ByteBuffer.allocate(s.length * 8).order(ByteOrder.LITTLE_ENDIAN);
      b.asDoubleBuffer().put(s);
      Files.write(dir.resolve(i + "_scalars.f64"), b.array());
      if (x.hasSkull()) r.saveSkull(i, dir.resolve(i + "_skull.obj"));
    }
  }

  private static void f32(Path dir, int i, String name, float[] v) throws IOException {
    if (v != null) f32(dir, i + "_" + name, v);  // null: not in a scan result, or a skipped stage
  }

  private static void f32(Path dir, String name, float[] v) throws IOException {
    ByteBuffer b = ByteBuffer.allocate(v.length * 4).order(ByteOrder.LITTLE_ENDIAN);
    b.asFloatBuffer().put(v);
    Files.write(dir.resolve(name + ".f32"), b.array());
  }

  interface Call {
    void run() throws Exception;
  }

  private static void report(PrintStream o, String name, Call c) {
    try {
      c.run();
      o.println(name + "\tOK");
    } catch (CranioException e) {
      o.println(name + "\t" + e.status() + "\t" + e.getMessage().replace('\n', ' '));
    } catch (Exception e) {
      o.println(name + "\t" + e.getClass().getSimpleName() + "\t" + e.getMessage());
    }
  }

  private static void errors(String bundle, String missingBundle, Path junk, String missingFile) {
    PrintStream o = System.out;
    report(o, "missing_bundle", () -> Predictor.create(missingBundle).close());
    report(o, "junk_zip", () -> Predictor.createFromMemory(new PredictorOptions(), Files.readAllBytes(junk)).close());
    report(o, "junk_zip_direct", () -> {
      byte[] j = Files.readAllBytes(junk);
      ByteBuffer b = ByteBuffer.allocateDirect(j.length);
      b.put(j).flip();
      Predictor.createFromMemory(new PredictorOptions().bundlePath("asset.zip"), b).close();
    });
    report(o, "bad_threads", () -> Predictor.create(new PredictorOptions().bundlePath(bundle).numThreads(0)).close());
    report(o, "bad_stages", () -> Predictor.create(new PredictorOptions().bundlePath(bundle).outputFaceParams(false)).close());
    report(o, "bad_max_faces", () -> Predictor.create(new PredictorOptions().bundlePath(bundle).maxFaces(-1)).close());
    Predictor p = Predictor.create(bundle);
    report(o, "junk_image_file", () -> p.predictFile(junk).close());
    report(o, "missing_image_file", () -> p.predictFile(Path.of(missingFile)).close());
    report(o, "junk_image_bytes", () -> p.predictEncoded(Files.readAllBytes(junk)).close());
    report(o, "short_pixels", () -> p.predictPixels(new byte[100], 10, 10, 0, PixelFormat.RGB8).close());
    report(o, "short_stride", () -> p.predictPixels(new byte[1000], 10, 10, 20, PixelFormat.RGB8).close());
    report(o, "zero_size", () -> p.predictPixels(new byte[10], 0, 10, 0, PixelFormat.RGB8).close());
    report(o, "person_no_model", () -> p.predictPerson(junk.resolveSibling("a.png"), junk.resolveSibling("a.png")).close());
    report(o, "person_bad_file", () -> p.predictPerson(Path.of(missingFile)).close());
    report(o, "person_joint_no_model", () -> p.predictPerson(true, junk.resolveSibling("a.png"), junk.resolveSibling("a.png")).close());
    report(o, "person_joint_bad_file", () -> p.predictPerson(true, Path.of(missingFile)).close());
    report(o, "person_joint_no_images", () -> p.predictPerson(true).close());
    report(o, "bad_scan", () -> p.predictScan(new float[] {0, 0, 0, 1, 1, 1}, null, "mm").close());
    report(o, "bad_scan_units", () -> p.predictScan(new float[300], null, "furlong").close());
    // A blank image has no face: not an error, an empty result.
    report(o, "blank_image", () -> {
      try (Result r = p.predictPixels(new byte[64 * 48 * 4], 64, 48, 0, PixelFormat.RGBA8)) {
        if (!r.faces().isEmpty() || r.imageWidth() != 64 || r.imageHeight() != 48)
          throw new IllegalStateException("blank image gave " + r.faces().size() + " faces");
      }
    });
    p.close();
    p.close();  // idempotent
    report(o, "closed_predictor", () -> p.predictFile(junk).close());
  }
}
