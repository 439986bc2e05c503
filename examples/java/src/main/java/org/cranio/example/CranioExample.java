package org.cranio.example;

import ai.onnxruntime.OnnxJavaType;
import ai.onnxruntime.OnnxTensor;
import ai.onnxruntime.OrtEnvironment;
import ai.onnxruntime.OrtException;
import ai.onnxruntime.OrtLoggingLevel;
import ai.onnxruntime.OrtSession;
import java.awt.image.BufferedImage;
import java.awt.image.IndexColorModel;
import java.awt.image.Raster;
import java.io.File;
import java.io.IOException;
import java.nio.ByteBuffer;
import java.nio.ByteOrder;
import java.nio.FloatBuffer;
import java.nio.file.Files;
import java.nio.file.Path;
import java.security.MessageDigest;
import java.security.NoSuchAlgorithmException;
import java.util.HashMap;
import java.util.Locale;
import java.util.Map;
import javax.imageio.ImageIO;
import org.json.JSONArray;
import org.json.JSONObject;

/**
 * Runs a cranio bundle on one photo with the ONNX Runtime Java API (what an Android app does) and prints
 * the first face's skull coefficients as one JSON line.
 *
 * <p>A thin re-implementation of the runtime over the bundle: manifest checks (schema, safe paths, byte
 * counts, SHA-256), the contract's image conversion (alpha dropped, gray replicated, 16-bit &gt;&gt; 8, the
 * integer downscale of huge images) and the five graphs in the Python runtime's order with its session
 * settings, so the numbers are bitwise those of Python and C++. Usage: CranioExample BUNDLE_DIR IMAGE
 */
public final class CranioExample {
  static final int MAX_SIDE = 2048;

  public static void main(String[] args) throws Exception {
    if (args.length != 2) {
      System.err.println("usage: CranioExample BUNDLE_DIR IMAGE");
      System.exit(2);
    }
    Path bundle = Path.of(args[0]);
    try {
      Map<String, byte[]> models = loadBundle(bundle);
      JSONObject manifest = new JSONObject(Files.readString(bundle.resolve("manifest.json")));
      float scoreThreshold = (float) manifest.optJSONObject("thresholds", new JSONObject()).optDouble("detection_score", 0.5);
      float presenceThreshold = (float) manifest.optJSONObject("thresholds", new JSONObject()).optDouble("presence", 0.5);
      Rgb rgb = readImage(new File(args[1]));
      System.out.println(predict(models, rgb, scoreThreshold, presenceThreshold, args[1]).toString());
    } catch (BundleException | IOException e) {
      System.err.println("cranio-java: error: " + e.getMessage());
      System.exit(2);
    }
  }

  static final class BundleException extends Exception {
    BundleException(String m) {
      super(m);
    }
  }

  /** Validates manifest.json and returns the verified bytes of every model, by manifest key. */
  static Map<String, byte[]> loadBundle(Path dir) throws IOException, BundleException, NoSuchAlgorithmException {
    Path mp = dir.resolve("manifest.json");
    if (!Files.isRegularFile(mp)) throw new BundleException(mp + ": missing");
    JSONObject m = new JSONObject(Files.readString(mp));
    if (!"cranio.bundle".equals(m.optString("schema")) || m.optInt("schema_version", -1) != 1)
      throw new BundleException("manifest.json: not a cranio.bundle schema_version 1 manifest");
    Map<String, byte[]> files = new HashMap<>();
    JSONArray list = m.getJSONArray("files");
    for (int i = 0; i < list.length(); i++) {
      JSONObject f = list.getJSONObject(i);
      String rel = f.getString("path");
      if (rel.isEmpty() || rel.startsWith("/") || rel.contains("\\") || rel.matches("^[A-Za-z]:.*")
          || ("/" + rel + "/").contains("/../") || ("/" + rel + "/").contains("/./"))
        throw new BundleException("manifest.json files[" + i + "]: unsafe path '" + rel + "'");
      byte[] b = Files.readAllBytes(dir.resolve(rel));
      if (b.length != f.getLong("bytes"))
        throw new BundleException(rel + ": is " + b.length + " bytes, manifest says " + f.getLong("bytes"));
      String digest = hex(MessageDigest.getInstance("SHA-256").digest(b));
      if (!digest.equals(f.getString("sha256")))
        throw new BundleException(rel + ": SHA-256 mismatch (tampered or corrupt)");
      files.put(rel, b);
    }
    Map<String, byte[]> models = new HashMap<>();
    JSONObject ms = m.getJSONObject("models");
    for (String key : ms.keySet()) {
      String file = ms.getJSONObject(key).getString("file");
      if (!files.containsKey(file)) throw new BundleException("models." + key + ": file '" + file + "' is not listed in 'files'");
      models.put(key, files.get(file));
    }
    for (String k : new String[] {"detector", "landmarker", "face_fit", "skull_regressor", "skull_decoder"})
      if (!models.containsKey(k)) throw new BundleException("manifest.json: model '" + k + "' is required but missing");
    return models;
  }

  /** uint8 [H, W, 3] RGB by the contract's integer rules, plus the downscale factor k. */
  static final class Rgb {
    byte[] data;
    int width, height, k = 1, origWidth, origHeight;
  }

  static Rgb readImage(File f) throws IOException {
    BufferedImage img = ImageIO.read(f);
    if (img == null) throw new IOException(f + ": not an image file (format not recognised)");
    int w = img.getWidth(), h = img.getHeight();
    Raster r = img.getRaster();
    int bands = r.getNumBands();
    int bits = img.getColorModel().getComponentSize(0);
    boolean indexed = img.getColorModel() instanceof IndexColorModel;
    int[] px = new int[w * h * 3];
    int[] s = new int[bands];
    for (int y = 0; y < h; y++)
      for (int x = 0; x < w; x++) {
        int o = (y * w + x) * 3;
        if (indexed) {  // palette: the palette's RGB, alpha dropped
          int argb = img.getColorModel().getRGB(r.getDataElements(x, y, null));
          px[o] = (argb >> 16) & 255; px[o + 1] = (argb >> 8) & 255; px[o + 2] = argb & 255;
          continue;
        }
        r.getPixel(x, y, s);  // raw samples, no colour conversion
        int shift = bits > 8 ? bits - 8 : 0;  // 16-bit -> v >> 8
        if (bands < 3) {  // gray (+ alpha): replicate
          px[o] = px[o + 1] = px[o + 2] = s[0] >> shift;
        } else {  // RGB (+ alpha): drop alpha
          px[o] = s[0] >> shift; px[o + 1] = s[1] >> shift; px[o + 2] = s[2] >> shift;
        }
      }
    Rgb out = new Rgb();
    out.origWidth = w;
    out.origHeight = h;
    int longest = Math.max(w, h);
    int k = longest > MAX_SIDE ? (longest + MAX_SIDE - 1) / MAX_SIDE : 1;
    out.k = k;
    out.width = w / k;
    out.height = h / k;
    out.data = new byte[out.width * out.height * 3];
    long kk = (long) k * k;
    for (int oy = 0; oy < out.height; oy++)
      for (int ox = 0; ox < out.width; ox++)
        for (int c = 0; c < 3; c++) {
          long sum = 0;
          for (int dy = 0; dy < k; dy++)
            for (int dx = 0; dx < k; dx++) sum += px[((oy * k + dy) * w + ox * k + dx) * 3 + c];
          out.data[(oy * out.width + ox) * 3 + c] = (byte) ((sum + kk / 2) / kk);
        }
    return out;
  }

  static OrtSession open(OrtEnvironment env, byte[] model) throws OrtException {
    // Contract: ORT_ENABLE_ALL, CPU, intra-op threads 1 (parity), inter-op 1, sequential.
    OrtSession.SessionOptions so = new OrtSession.SessionOptions();
    so.setOptimizationLevel(OrtSession.SessionOptions.OptLevel.ALL_OPT);
    so.setIntraOpNumThreads(1);
    so.setInterOpNumThreads(1);
    so.setExecutionMode(OrtSession.SessionOptions.ExecutionMode.SEQUENTIAL);
    so.setSessionLogLevel(OrtLoggingLevel.ORT_LOGGING_LEVEL_ERROR);
    so.addConfigEntry("session.intra_op.allow_spinning", "0");  // as the Python runtime; numerics unchanged
    return env.createSession(model, so);
  }

  static float[] floats(OrtSession.Result r, String name) throws OrtException {
    OnnxTensor t = (OnnxTensor) r.get(name).orElseThrow(() -> new IllegalStateException("no output " + name));
    FloatBuffer b = t.getFloatBuffer();
    float[] a = new float[b.remaining()];
    b.get(a);
    return a;
  }

  static OnnxTensor tensor(OrtEnvironment env, float[] v, long... shape) throws OrtException {
    return OnnxTensor.createTensor(env, FloatBuffer.wrap(v), shape);
  }

  static float[] slice(float[] a, int from, int n) {
    float[] o = new float[n];
    System.arraycopy(a, from, o, 0, n);
    return o;
  }

  static JSONObject predict(Map<String, byte[]> models, Rgb img, float scoreThreshold, float presenceThreshold,
                            String input) throws Exception {
    OrtEnvironment env = OrtEnvironment.getEnvironment();
    JSONObject out = new JSONObject();
    out.put("input", input);
    out.put("image_size", new JSONArray(new int[] {img.origWidth, img.origHeight}));
    JSONArray faces = new JSONArray();
    out.put("faces", faces);
    ByteBuffer pixels = ByteBuffer.allocateDirect(img.data.length).order(ByteOrder.nativeOrder());
    pixels.put(img.data).rewind();
    long[] ishape = {img.height, img.width, 3};
    try (OrtSession det = open(env, models.get("detector"));
         OrtSession lmk = open(env, models.get("landmarker"));
         OrtSession fit = open(env, models.get("face_fit"));
         OrtSession reg = open(env, models.get("skull_regressor"));
         OrtSession dec = open(env, models.get("skull_decoder"));
         OnnxTensor image = OnnxTensor.createTensor(env, pixels, ishape, OnnxJavaType.UINT8);
         OnnxTensor thr = tensor(env, new float[] {scoreThreshold}, 1)) {
      float[] scores, rois, boxes;
      try (OrtSession.Result r = det.run(Map.of("image", image, "score_threshold", thr))) {
        scores = floats(r, "scores");
        rois = floats(r, "rois");
        boxes = floats(r, "boxes");
      }
      if (scores.length == 0) return out;  // no face: an empty result
      // max_faces = 1: the first detection (sorted by score).
      float[] lm, presence;
      try (OnnxTensor roi = tensor(env, slice(rois, 0, 6), 1, 2, 3);
           OrtSession.Result r = lmk.run(Map.of("image", image, "rois", roi))) {
        lm = floats(r, "landmarks");
        presence = floats(r, "presence");
      }
      if (presence[0] < presenceThreshold) return out;
      float[] shape, jaw, rotation, translation, scale;
      try (OnnxTensor l = tensor(env, lm, 1, 468, 3); OrtSession.Result r = fit.run(Map.of("landmarks", l))) {
        shape = floats(r, "shape");
        jaw = floats(r, "jaw");
        rotation = floats(r, "rotation");
        translation = floats(r, "translation");
        scale = floats(r, "scale");
      }
      float[] coeffs;
      try (OnnxTensor s = tensor(env, shape, 1, shape.length); OnnxTensor sex = tensor(env, new float[] {0.5f}, 1, 1);
           OrtSession.Result r = reg.run(Map.of("shape", s, "sex", sex))) {
        coeffs = floats(r, "skull_coeffs");
      }
      float[] vertices;
      try (OnnxTensor c = tensor(env, coeffs, 1, coeffs.length); OnnxTensor j = tensor(env, jaw, 1, 1);
           OnnxTensor s = tensor(env, shape, 1, shape.length)) {
        // Decoders with skin clearance also take the face shape (the skull is kept inside that face).
        Map<String, OnnxTensor> feeds = dec.getInputNames().contains("shape")
            ? Map.of("skull_coeffs", c, "jaw", j, "shape", s) : Map.of("skull_coeffs", c, "jaw", j);
        try (OrtSession.Result r = dec.run(feeds)) {
          vertices = floats(r, "vertices");
        }
      }
      float k = (float) img.k;  // image-space outputs back to original pixels
      if (img.k != 1) {
        for (int i = 0; i < lm.length; i++) lm[i] *= k;
        for (int i = 0; i < 4; i++) boxes[i] *= k;
      }
      JSONObject face = new JSONObject();
      face.put("score", (double) scores[0]);
      face.put("box", floatsJson(slice(boxes, 0, 4)));
      face.put("presence", (double) presence[0]);
      face.put("skull_coeffs", floatsJson(coeffs));
      face.put("skull_coeffs_bits", bits(coeffs));
      face.put("face_shape_bits", bits(shape));
      face.put("landmarks_sha256", sha256(lm));
      face.put("skull_vertices_sha256", sha256(vertices));
      face.put("num_skull_vertices", vertices.length / 3);
      faces.put(face);
    }
    return out;
  }

  static JSONArray floatsJson(float[] a) {
    JSONArray j = new JSONArray();
    for (float f : a) j.put(Float.toString(f));  // shortest decimal that round-trips the float32
    return j;
  }

  static JSONArray bits(float[] a) {
    JSONArray j = new JSONArray();
    for (float f : a) j.put(String.format(Locale.ROOT, "%08x", Float.floatToRawIntBits(f)));
    return j;
  }

  static String sha256(float[] a) throws NoSuchAlgorithmException {
    ByteBuffer b = ByteBuffer.allocate(a.length * 4).order(ByteOrder.LITTLE_ENDIAN);
    for (float f : a) b.putFloat(f);
    return hex(MessageDigest.getInstance("SHA-256").digest(b.array()));
  }

  static String hex(byte[] d) {
    StringBuilder s = new StringBuilder();
    for (byte x : d) s.append(String.format(Locale.ROOT, "%02x", x & 255));
    return s.toString();
  }

  private CranioExample() {}
}
