// Per-face results: Pose (weak perspective), Mesh (skull in mm, head frame) and Face, with the JSON
// result document of the Python runtime (schema cranio.result v1, docs/result_schema.md).

import { toGLB, toOBJ, toPLY } from './export.js';

export const FACE_PARAM_KEYS = ['shape', 'expression', 'jaw', 'rotation', 'translation', 'scale'];
export const RESULT_SCHEMA = 'cranio.result';
/** The face fit's landmarks: the 468-point Face Mesh (the first 468 of the attention mesh's 478). */
export const FACE_MESH_POINTS = 468;
/** Attention-mesh iris points (centre, then the right, top, left, bottom edge), subject's right eye first. */
export const IRIS_POINTS = { right: 468, left: 473 };

/**
 * (x, y, radius) px of the subject's right and left iris from 478 landmarks (flat [478*3]), null for 468:
 * radius = (|right - left edge| + |top - bottom edge|) / 4 in float32, in the order of the Python runtime's
 * iris_from_landmarks. Float32Array [6].
 */
export function irisFromLandmarks(lm) {
  if (lm.length <= FACE_MESH_POINTS * 3) return null;
  const f = Math.fround;
  const out = new Float32Array(6);
  Object.values(IRIS_POINTS).forEach((start, e) => {
    const p = (k, c) => lm[(start + k) * 3 + c];
    const hx = f(p(1, 0) - p(3, 0)), hy = f(p(1, 1) - p(3, 1));
    const vx = f(p(2, 0) - p(4, 0)), vy = f(p(2, 1) - p(4, 1));
    const h = f(Math.sqrt(f(f(hx * hx) + f(hy * hy)))), v = f(Math.sqrt(f(f(vx * vx) + f(vy * vy))));
    out.set([p(0, 0), p(0, 1), f(f(h + v) * 0.25)], e * 3);
  });
  return out;
}
export const RESULT_SCHEMA_VERSION = 1;

/** Rodrigues: axis-angle vector (rad) -> row-major 3x3 rotation matrix (float64), as face.py rotation_matrix. */
export function rotationMatrix(r) {
  const theta = Math.hypot(r[0], r[1], r[2]);
  if (theta < 1e-12) return [1, 0, 0, 0, 1, 0, 0, 0, 1];
  const [x, y, z] = [r[0] / theta, r[1] / theta, r[2] / theta];
  const s = Math.sin(theta);
  const c = 1 - Math.cos(theta);
  // I + sin K + (1 - cos) K^2, K the cross-product matrix of the unit axis
  return [
    1 + c * (-z * z - y * y), -s * z + c * x * y, s * y + c * x * z,
    s * z + c * x * y, 1 + c * (-z * z - x * x), -s * x + c * y * z,
    -s * y + c * x * z, s * x + c * y * z, 1 + c * (-y * y - x * x),
  ];
}

/** Weak-perspective pose, head frame (mm) -> image: p = scale * R(rotation) X + translation; p = (u, v, z) px. */
export class Pose {
  constructor(rotation, translation, scale) {
    this.rotation = Float32Array.from(rotation);
    this.translation = Float32Array.from(translation);
    this.scale = scale;
  }

  get matrix() { return rotationMatrix(this.rotation); }

  /** Float32Array [P*3] head-frame mm -> Float32Array [P*3] (u, v, z) image px. */
  project(points) {
    const R = this.matrix;
    const s = this.scale;
    const [tx, ty, tz] = this.translation;
    const out = new Float32Array(points.length);
    for (let i = 0; i < points.length; i += 3) {
      const x = points[i], y = points[i + 1], z = points[i + 2];
      out[i] = s * (R[0] * x + R[1] * y + R[2] * z) + tx;
      out[i + 1] = s * (R[3] * x + R[4] * y + R[5] * z) + ty;
      out[i + 2] = s * (R[6] * x + R[7] * y + R[8] * z) + tz;
    }
    return out;
  }
}

/** Triangle mesh: vertices Float32Array [V*3] (mm), faces Uint32Array [F*3], parts Uint8Array [V], partNames. */
export class Mesh {
  constructor(vertices, faces, parts, partNames) {
    this.vertices = vertices;
    this.faces = faces;
    this.parts = parts;
    this.partNames = [...partNames];
  }

  get vertexCount() { return this.vertices.length / 3; }
  get faceCount() { return this.faces.length / 3; }

  /** The file bytes for 'obj', 'ply' or 'glb' (the Python runtime's layouts: one group/node per part). */
  toBytes(format) {
    const f = String(format).toLowerCase().replace(/^\./, '');
    if (f === 'obj') return toOBJ(this);
    if (f === 'ply') return toPLY(this);
    if (f === 'glb') return toGLB(this);
    throw new Error(`unknown mesh format '${format}' (obj, ply, glb)`);
  }
}

const plain = (a) => Array.from(a);
const nested = (a, w) => Array.from({ length: a.length / w }, (_, i) => Array.from(a.subarray ? a.subarray(i * w, (i + 1) * w) : a.slice(i * w, (i + 1) * w)));

/** One predicted face; image-space quantities are in original-image pixels, flat Float32Arrays. */
export class Face {
  constructor(f) {
    /** Float32Array [4] xmin, ymin, xmax, ymax px */
    this.box = f.box;
    this.score = f.score;
    /** Float32Array [6*2] px */
    this.keypoints = f.keypoints;
    /** Float32Array [468*3] (x, y px, z MediaPipe depth); [478*3] with an attention-mesh bundle */
    this.landmarks = f.landmarks;
    /** Float32Array [6] (x, y, radius px) of the subject's right then left iris, null for 468-point bundles */
    this.iris = f.iris ?? null;
    this.presence = f.presence;
    /** model key of the detector that found the face */
    this.detector = f.detector;
    this.recropped = f.recropped;
    /** fraction of the landmarks inside the image (null for older landmarkers) */
    this.inImage = f.inImage;
    /** {shape, expression, jaw, rotation, translation, scale}: Float32Arrays */
    this.faceParams = f.faceParams;
    this.skullCoeffs = f.skullCoeffs;
    /** @type {Mesh} */
    this.skull = f.skull;
    /** @type {Pose} */
    this.pose = f.pose;
    /** Float32Array [V] per-vertex SD of the skull (mm, per axis; shared), or null (bundle without it) */
    this.skullSd = f.skullSd ?? null;
    /** RMS of skullSd (mm): JSON skull_sd_mm, or null */
    this.skullSdSummary = f.skullSdSummary ?? null;
  }

  get truncated() { return this.inImage !== null && this.inImage < 1.0; }

  /** Skull vertices projected into the image through the fitted pose: Float32Array [V*3] (u, v, z). */
  skullInImage() { return this.pose.project(this.skull.vertices); }

  /** The face entry of the JSON result, with the Python runtime's keys (Face.to_dict). */
  toDict() {
    const d = {
      box: plain(this.box), score: this.score, keypoints: nested(this.keypoints, 2), landmarks: nested(this.landmarks, 3),
      presence: this.presence,
    };
    if (this.detector) d.detector = this.detector;
    d.recropped = this.recropped;
    if (this.iris !== null) d.iris = { right: plain(this.iris.subarray(0, 3)), left: plain(this.iris.subarray(3, 6)) };
    if (this.inImage !== null) {
      d.in_image = this.inImage;
      d.truncated = this.truncated;
    }
    d.face_params = {};
    for (const k of FACE_PARAM_KEYS) if (k in this.faceParams) d.face_params[k] = plain(this.faceParams[k]);
    d.skull_coeffs = plain(this.skullCoeffs);
    if (this.skullSdSummary !== null) d.skull_sd_mm = this.skullSdSummary;
    return d;
  }

  toJSON() { return this.toDict(); }
}

/** One input's result document (result_json.py result_dict); imageSize is [W, H]. */
export function resultDict(inputName, imageSize, bundle, faces, outputs = null) {
  return {
    schema: RESULT_SCHEMA,
    schema_version: RESULT_SCHEMA_VERSION,
    input: inputName,
    input_type: 'image',
    image_size: [imageSize[0], imageSize[1]],
    bundle: { name: bundle.name, version: bundle.version },
    faces: faces.map((f, i) => ({ ...f.toDict(), outputs: outputs && outputs[i] ? { ...outputs[i] } : {} })),
  };
}

/** Keys whose numbers are integers in the result document; every other number is a float. */
const INTEGER_KEYS = new Set(['schema_version', 'image_size']);

/**
 * The result document as JSON text. Like Python's json.dumps it writes every float field as a float
 * ("1.0", not "1"), so readers that tell the two apart (cranio.result_json.validate_result) see the
 * Python runtime's types. NaN/Infinity are refused, as allow_nan=False does.
 */
export function dumpsResult(doc, indent = 0) {
  const pad = (n) => (indent ? '\n' + ' '.repeat(indent * n) : '');
  const write = (v, depth, isInt) => {
    if (typeof v === 'number') {
      if (!Number.isFinite(v)) throw new Error(`result holds a non-finite number (${v})`);
      return Number.isInteger(v) && !isInt ? `${v}.0` : JSON.stringify(v);
    }
    if (Array.isArray(v)) {
      if (v.length === 0) return '[]';
      return '[' + v.map((x) => pad(depth + 1) + write(x, depth + 1, isInt)).join(',') + pad(depth) + ']';
    }
    if (v !== null && typeof v === 'object') {
      const entries = Object.entries(v).filter(([, x]) => x !== undefined);
      if (entries.length === 0) return '{}';
      const sep = indent ? ': ' : ':';
      return '{' + entries.map(([k, x]) => pad(depth + 1) + JSON.stringify(k) + sep + write(x, depth + 1, INTEGER_KEYS.has(k))).join(',') + pad(depth) + '}';
    }
    return JSON.stringify(v);
  };
  return write(doc, 0, false);
}
