// Predictor: photo -> faces -> skull meshes, on one model bundle, in the browser.
//
// Mirrors sdk/cranio/predictor.py stage for stage: prepare (huge-image downscale) -> detector (score
// threshold in the graph) -> full-range fallback merged by IoU -> max_faces -> landmarker on the ROIs,
// re-cropped from the landmarks where presence or roll says the crop was off -> presence filter ->
// face_fit -> skull_regressor (sex covariate) -> skull_decoder (coefficients, jaw, and the face shape
// when the decoder takes it). All preprocessing lives inside the graphs; this file only moves tensors,
// and every comparison is made on the same float32 values as in Python.

import { Bundle, requireIO } from './bundle.js';
import { BundleError, CranioError, OptionsError } from './errors.js';
import { prepare, toRGB } from './image.js';
import { FACE_MESH_POINTS, Face, Mesh, Pose, irisFromLandmarks } from './face.js';
import { loadOrt, openSession } from './session.js';

/** Re-crop when the landmarks' eye line is further than this from the crop's rotation (degrees). */
export const RECROP_ROLL_DEGREES = 10.0;
/** At most this many re-crops per face. */
export const MAX_RECROPS = 2;
/** A full-range detection overlapping a short-range one by more than this IoU is the same face. */
export const MERGE_IOU = 0.3;
/** Sex covariate values of the skull regressor (1 = male, 0 = female, 0.5 = unknown). */
export const SEX_VALUES = { unknown: 0.5, male: 1.0, female: 0.0 };
/** Landmarker outputs a bundle may add to the contract's two; all three or none. */
const RECROP_OUTPUTS = ['landmark_rois', 'roll_offset', 'in_image'];

const f32 = Math.fround;

/**
 * @typedef {Object} PredictorOptions
 * @property {number|null} [scoreThreshold]  minimum detector score; null = manifest thresholds.detection_score
 * @property {number} [maxFaces=1]  at most this many faces (best first); 0 = all (as every cranio API)
 * @property {number|null} [presenceThreshold]  null = manifest thresholds.presence
 * @property {boolean} [fullRange=false]  use only the full-range detector
 * @property {boolean} [fallback=true]  run the full-range detector too when short range finds fewer than maxFaces
 * @property {boolean} [recrop=true]  re-crop from the landmarks when the detector's crop was off
 * @property {boolean} [refineLandmarks=false]  the bundle's 478-point attention mesh (landmarker_attention:
 *   refined eyes and lips, the iris) instead of its 468-point landmarker, as MediaPipe's refine_landmarks
 * @property {'unknown'|'female'|'male'} [sex='unknown']  the skull regressor's covariate (0.5, 0, 1)
 * @property {'wasm'|'webgpu'|'auto'} [backend='wasm']  'auto' = WebGPU where available, else WASM
 * @property {number} [numThreads=1]  WASM threads (more than 1 needs a cross-origin-isolated page)
 * @property {typeof fetch} [fetch]  custom fetch for the bundle files
 */

function validateOptions(o) {
  const out = {
    scoreThreshold: null, maxFaces: 1, presenceThreshold: null, fullRange: false, fallback: true, recrop: true,
    refineLandmarks: false, sex: 'unknown', backend: 'wasm', numThreads: 1, fetch: undefined, ...o,
  };
  const known = new Set(['scoreThreshold', 'maxFaces', 'presenceThreshold', 'fullRange', 'fallback', 'recrop', 'refineLandmarks', 'sex', 'backend', 'numThreads', 'fetch']);
  for (const k of Object.keys(out)) if (!known.has(k)) throw new OptionsError(`unknown option '${k}' (known: ${[...known].join(', ')})`);
  for (const name of ['scoreThreshold', 'presenceThreshold']) {
    const v = out[name];
    if (v !== null && !(typeof v === 'number' && Number.isFinite(v) && v >= 0 && v <= 1)) {
      throw new OptionsError(`${name} must be a number in [0, 1] or null, got ${JSON.stringify(v)}`);
    }
  }
  if (!(Number.isInteger(out.maxFaces) && out.maxFaces >= 0)) {
    throw new OptionsError(`maxFaces must be an integer >= 1, or 0 for all faces, got ${JSON.stringify(out.maxFaces)}`);
  }
  if (!(Number.isInteger(out.numThreads) && out.numThreads >= 1)) throw new OptionsError(`numThreads must be an integer >= 1, got ${JSON.stringify(out.numThreads)}`);
  for (const name of ['fullRange', 'fallback', 'recrop', 'refineLandmarks']) {
    if (typeof out[name] !== 'boolean') throw new OptionsError(`${name} must be true or false, got ${JSON.stringify(out[name])}`);
  }
  if (!(typeof out.sex === 'string' && Object.prototype.hasOwnProperty.call(SEX_VALUES, out.sex))) throw new OptionsError(`sex must be 'unknown', 'female' or 'male', got ${JSON.stringify(out.sex)}`);
  if (!['wasm', 'webgpu', 'auto'].includes(out.backend)) throw new OptionsError(`backend must be 'wasm', 'webgpu' or 'auto', got ${JSON.stringify(out.backend)}`);
  return out;
}

/** IoU of two float32 boxes in double; the same expression in the same order as detector.py box_iou. */
export function boxIoU(a, b) {
  const iw = Math.min(a[2], b[2]) - Math.max(a[0], b[0]);
  const ih = Math.min(a[3], b[3]) - Math.max(a[1], b[1]);
  if (iw <= 0.0 || ih <= 0.0) return 0.0;
  const inter = iw * ih;
  const union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter;
  return union > 0.0 ? inter / union : 0.0;
}

/** All of `primary` plus the faces of `extra` that overlap none of them, best score first (stable). */
export function mergeDetections(primary, extra, iou = MERGE_IOU) {
  const add = extra.filter((e) => primary.every((p) => boxIoU(e.box, p.box) <= iou));
  return [...primary, ...add].sort((x, y) => y.score - x.score); // Array.prototype.sort is stable
}

class Stage {
  constructor(predictor, key, inputs, outputs) {
    this.p = predictor;
    this.key = key;
    this.spec = predictor.bundle.models[key];
    requireIO(this.spec, inputs, outputs);
    this.outputs = [...outputs];
  }

  async open() {
    this.session = await openSession(this.p.ortInfo, this.p.bundle, this.key);
    return this;
  }

  /** Run with {name: [dtype, data, dims]} feeds; returns {name: {data, dims}}. */
  async run(feeds) {
    const ort = this.p.ortInfo.ort;
    const tensors = {};
    for (const [name, [dtype, data, dims]] of Object.entries(feeds)) tensors[name] = new ort.Tensor(dtype, data, dims);
    let res;
    try {
      res = await this.session.run(tensors, this.outputs);
    } catch (e) {
      const shapes = Object.fromEntries(Object.entries(feeds).map(([k, v]) => [k, v[2]]));
      throw new CranioError(`${this.key} (${this.spec.file}) failed on inputs ${JSON.stringify(shapes)}: ${e && e.message ? e.message : e}`);
    }
    const out = {};
    for (const name of this.outputs) {
      const t = res[name];
      // WebGPU outputs may live on the GPU; getData() downloads them (WASM: already on the CPU)
      const data = t.location && t.location !== 'cpu' ? await t.getData(true) : t.data;
      out[name] = { data, dims: [...t.dims] };
      if (t.location && t.location !== 'cpu' && t.dispose) t.dispose();
    }
    return out;
  }
}

const rows = (flat, n) => {
  const w = n ? flat.length / n : 0;
  return Array.from({ length: n }, (_, i) => flat.slice(i * w, (i + 1) * w));
};

/** Use {@link Predictor.fromBundle}. `await predict(image)` returns a list of {@link Face} (empty if none). */
export class Predictor {
  constructor(bundle, options, ortInfo) {
    this.bundle = bundle;
    this.options = options;
    this.ortInfo = ortInfo;
    const th = bundle.thresholds;
    this.scoreThreshold = options.scoreThreshold ?? th.detection_score ?? 0.5;
    this.presenceThreshold = options.presenceThreshold ?? th.presence ?? 0.5;
    this.sexValue = SEX_VALUES[options.sex];
    /** which ORT build and execution providers run the models */
    this.backend = { build: ortInfo.build, providers: [...ortInfo.providers] };
    /** milliseconds per stage of the last predict() */
    this.timings = {};
    /** milliseconds spent opening each model's session */
    this.loadTimings = {};
    this._queue = Promise.resolve();
  }

  /**
   * Fetch and verify a bundle (URL of its directory or manifest.json, a source object, or a loaded
   * Bundle) and open its sessions.
   * @param {string|URL|Bundle|{label: string, read: Function}} bundle
   * @param {PredictorOptions} [options]
   */
  static async fromBundle(bundle, options = {}) {
    const o = validateOptions(options);
    const t0 = performance.now();
    const b = bundle instanceof Bundle ? bundle : await Bundle.load(bundle, { fetch: o.fetch });
    const tBundle = performance.now() - t0;
    const ortInfo = await loadOrt(o.backend, o.numThreads);
    const p = new Predictor(b, o, ortInfo);
    if (!(bundle instanceof Bundle)) p.loadTimings.bundle = tBundle; // fetch + SHA-256 + checks
    await p._openStages();
    return p;
  }

  async _openStages() {
    const o = this.options;
    const b = this.bundle;
    const detKey = o.fullRange ? 'detector_full' : 'detector';
    if (!(detKey in b.models)) throw new BundleError(`${b.source}: fullRange needs model 'detector_full', which this bundle lacks`);
    const detIO = [['image', 'score_threshold'], ['boxes', 'keypoints', 'scores', 'rois']];
    const timed = async (stage) => {
      const t = performance.now();
      await stage.open();
      this.loadTimings[stage.key] = performance.now() - t;
      return stage;
    };
    this.detector = await timed(new Stage(this, detKey, ...detIO));
    this.fallbackDetector = null;
    if (!o.fullRange && o.fallback && 'detector_full' in b.models) {
      this.fallbackDetector = await timed(new Stage(this, 'detector_full', ...detIO));
    }
    // refineLandmarks (as predictor.py landmarker_key): the optional attention mesh, or a 478-point landmarker
    let lmKey = 'landmarker';
    if (o.refineLandmarks && 'landmarker_attention' in b.models) lmKey = 'landmarker_attention';
    else if (o.refineLandmarks && !b.models.landmarker.outputs.some((t) => t.name === 'landmarks' && t.shape[1] === 478)) {
      throw new BundleError(`${b.source}: refineLandmarks needs model 'landmarker_attention' (the 478-point attention mesh), which this bundle lacks (the default bundle ships it, the mobile one does not)`);
    }
    const lmSpec = b.models[lmKey];
    const lmOut = new Set(lmSpec.outputs.map((t) => t.name));
    this.landmarkerRecrop = RECROP_OUTPUTS.every((n) => lmOut.has(n));
    this.landmarker = await timed(new Stage(this, lmKey, ['image', 'rois'],
      ['landmarks', 'presence', ...(this.landmarkerRecrop ? RECROP_OUTPUTS : [])]));
    this.faceFit = await timed(new Stage(this, 'face_fit', ['landmarks'], ['shape', 'expression', 'jaw', 'rotation', 'translation', 'scale']));
    this.skullRegressor = await timed(new Stage(this, 'skull_regressor', ['shape', 'sex'], ['skull_coeffs']));
    this.skullDecoder = await timed(new Stage(this, 'skull_decoder', ['skull_coeffs', 'jaw'], ['vertices']));
    this.decoderTakesShape = b.models.skull_decoder.inputs.some((t) => t.name === 'shape');
    this.skullFaces = b.arrays.skull_faces.data;
    this.skullParts = b.arrays.skull_parts.data;
    this.partNames = b.partNames;
    // per-vertex SD of a photo's skull (bundle.py skull_sd_photo): sqrt(reg * reg + fit * fit) in float32
    // steps (fround after each double op is exact float32 arithmetic), and its RMS (face.py skull_sd_summary)
    this.skullSd = null;
    this.skullSdSummary = null;
    if (b.arrays.skull_sd_reg_mm && b.arrays.skull_sd_fit_mm) {
      const reg = b.arrays.skull_sd_reg_mm.data, fit = b.arrays.skull_sd_fit_mm.data;
      const sd = new Float32Array(reg.length);
      let acc = 0;
      for (let i = 0; i < reg.length; i++) {
        sd[i] = Math.sqrt(Math.fround(Math.fround(reg[i] * reg[i]) + Math.fround(fit[i] * fit[i])));
        acc += sd[i] * sd[i];
      }
      this.skullSd = sd;
      if (sd.length) this.skullSdSummary = Math.sqrt(acc / sd.length);
    }
  }

  /**
   * Faces in `image`, best score first. One prediction at a time per predictor (calls are queued).
   * @param {ImageBitmap|HTMLCanvasElement|OffscreenCanvas|HTMLImageElement|HTMLVideoElement|VideoFrame|ImageData|Blob|{data: Uint8Array, width: number, height: number}} image
   * @returns {Promise<Face[]>}
   */
  predict(image) {
    const run = this._queue.then(() => this._predict(image));
    this._queue = run.catch(() => {});
    return run;
  }

  async _predict(image) {
    const tm = {};
    let t = performance.now();
    const lap = (name) => { const now = performance.now(); tm[name] = (tm[name] || 0) + now - t; t = now; };
    const rgb = await toRGB(image);
    lap('decode');
    const faces = await this.predictRGB(rgb, tm, t);
    return faces;
  }

  /**
   * Like {@link predict} for already converted pixels {data: Uint8Array RGB, width, height}.
   * @returns {Promise<Face[]>}
   */
  async predictRGB(rgb, tm = {}, t0 = performance.now()) {
    let t = t0;
    const lap = (name) => { const now = performance.now(); tm[name] = (tm[name] || 0) + now - t; t = now; };
    this.timings = tm;
    const [graphImage, k] = prepare(rgb); // contract: integer downscale of huge images (identity otherwise)
    lap('prepare');

    const det = await this.detect(graphImage);
    lap('detector');
    if (det.length === 0) return [];

    const lm = await this.landmarks(graphImage, det.map((d) => d.roi));
    lap('landmarker');
    const keep = [];
    const thr = f32(this.presenceThreshold);
    lm.presence.forEach((p, i) => { if (p >= thr) keep.push(i); });
    if (keep.length === 0) return [];
    const n = keep.length;
    const L = lm.numLandmarks;
    const landmarks = new Float32Array(n * L * 3);
    keep.forEach((i, j) => landmarks.set(lm.landmarks[i], j * L * 3));
    // the face fit takes the first 468 of each face (478-point landmarkers: the iris is not fitted)
    const F = FACE_MESH_POINTS;
    const fitIn = new Float32Array(n * F * 3);
    keep.forEach((i, j) => fitIn.set(lm.landmarks[i].subarray(0, F * 3), j * F * 3));

    // face_fit runs on the graph image's pixels; translation and scale are mapped back with k below
    const fit = await this.faceFit.run({ landmarks: ['float32', fitIn, [n, F, 3]] });
    lap('face_fit');
    const shape = fit.shape;
    const sex = new Float32Array(n).fill(this.sexValue);
    const coeffs = (await this.skullRegressor.run({ shape: ['float32', shape.data, shape.dims], sex: ['float32', sex, [n, 1]] })).skull_coeffs;
    lap('skull_regressor');
    const feeds = { skull_coeffs: ['float32', coeffs.data, coeffs.dims], jaw: ['float32', fit.jaw.data, [n, 1]] };
    if (this.decoderTakesShape) feeds.shape = ['float32', shape.data, shape.dims];
    const vertices = (await this.skullDecoder.run(feeds)).vertices;
    lap('skull_decoder');

    const kf = f32(k);
    const scaleBy = (a) => (k !== 1 ? a.map((v) => f32(v * kf)) : a.slice());
    const params = Object.fromEntries(Object.entries(fit).map(([name, v]) => [name, rows(v.data, n)]));
    const coeffRows = rows(coeffs.data, n);
    const vertRows = rows(vertices.data, n);
    return keep.map((i, j) => {
      const fp = Object.fromEntries(Object.keys(params).map((name) => [name, params[name][j].slice()]));
      if (k !== 1) {
        fp.translation = fp.translation.map((v) => f32(v * kf));
        fp.scale = fp.scale.map((v) => f32(v * kf));
      }
      const d = det[i];
      const faceLm = scaleBy(landmarks.subarray(j * L * 3, (j + 1) * L * 3));
      return new Face({
        box: scaleBy(d.box),
        score: d.score,
        keypoints: scaleBy(d.keypoints),
        landmarks: faceLm,
        iris: irisFromLandmarks(faceLm),
        presence: lm.presence[i],
        detector: d.source,
        recropped: lm.recropped[i],
        inImage: lm.inImage === null ? null : lm.inImage[i],
        faceParams: fp,
        skullCoeffs: coeffRows[j],
        skull: new Mesh(vertRows[j], this.skullFaces, this.skullParts, this.partNames),
        pose: new Pose(fp.rotation.slice(), fp.translation.slice(), fp.scale[0]),
        skullSd: this.skullSd,
        skullSdSummary: this.skullSdSummary,
      });
    });
  }

  async _runDetector(stage, img) {
    const out = await stage.run({
      image: ['uint8', img.data, [img.height, img.width, 3]],
      score_threshold: ['float32', new Float32Array([this.scoreThreshold]), [1]],
    });
    const n = out.scores.data.length;
    return Array.from({ length: n }, (_, i) => ({
      box: out.boxes.data.slice(4 * i, 4 * i + 4),
      keypoints: out.keypoints.data.slice(12 * i, 12 * i + 12),
      score: out.scores.data[i],
      roi: out.rois.data.slice(6 * i, 6 * i + 6),
      source: stage.key,
    }));
  }

  /** Detections on the prepared image, best first, at most maxFaces (predictor.py detect). */
  async detect(img) {
    const mf = this.options.maxFaces;
    let det = await this._runDetector(this.detector, img);
    if (this.fallbackDetector !== null && (mf === 0 || det.length < mf)) {  // maxFaces 0 = all faces
      det = mergeDetections(det, await this._runDetector(this.fallbackDetector, img));
    }
    return mf !== 0 ? det.slice(0, mf) : det;
  }

  /** One face per graph run, as the native runtimes (sdk/cranio/stages/landmarker.py): roll_offset's last
   * bits depend on the batch, and ONNX Runtime runs several crops in one batch slower than one at a time. */
  async _runLandmarker(img, rois) {
    const outs = [];
    for (const roi of rois) {
      outs.push(await this.landmarker.run({ image: ['uint8', img.data, [img.height, img.width, 3]],
                                            rois: ['float32', Float32Array.from(roi), [1, 2, 3]] }));
    }
    const each = (name) => outs.map((o) => o[name].data);  // one row per face
    const r = {
      numLandmarks: outs.length ? outs[0].landmarks.dims[1] : 0,
      landmarks: each('landmarks'),
      presence: each('presence').map((d) => d[0]),
    };
    if (this.landmarkerRecrop) {
      r.rois = each('landmark_rois');
      r.roll = each('roll_offset').map((d) => d[0]);
      r.inImage = each('in_image').map((d) => d[0]);
    }
    return r;
  }

  /** Landmarks for each ROI with the re-crop rounds of predictor.py landmarks(): re-crop where the presence
   * is below the threshold or the roll is off by more than RECROP_ROLL_DEGREES; the re-crop replaces the
   * first result when its presence is higher (first below the threshold) or still above the threshold. */
  async landmarks(img, rois) {
    const r = await this._runLandmarker(img, rois);
    const n = rois.length;
    const res = { numLandmarks: r.numLandmarks, landmarks: r.landmarks, presence: r.presence, recropped: new Array(n).fill(false), inImage: r.inImage ?? null };
    if (!(this.options.recrop && this.landmarkerRecrop)) return res;
    const { rois: lroi, roll, inImage } = r;
    const thr = f32(this.presenceThreshold);
    const tol = f32(RECROP_ROLL_DEGREES);
    let active = [...Array(n).keys()];
    for (let round = 0; round < MAX_RECROPS; round++) {
      active = active.filter((i) => res.presence[i] < thr || Math.abs(roll[i]) > tol);
      if (active.length === 0) break;
      const r2 = await this._runLandmarker(img, active.map((i) => lroi[i]));
      const next = [];
      active.forEach((i, a) => {
        const low = res.presence[i] < thr;
        // the crop from the landmarks is trusted over the detector's while its presence holds
        const better = low ? r2.presence[a] > res.presence[i] : r2.presence[a] >= thr;
        if (!better) return;
        res.landmarks[i] = r2.landmarks[a];
        res.presence[i] = r2.presence[a];
        lroi[i] = r2.rois[a];
        roll[i] = r2.roll[a];
        inImage[i] = r2.inImage[a];
        res.recropped[i] = true;
        next.push(i);
      });
      active = next;
    }
    return res;
  }

  /** Close the ONNX Runtime sessions. */
  async release() {
    for (const s of [this.detector, this.fallbackDetector, this.landmarker, this.faceFit, this.skullRegressor, this.skullDecoder]) {
      if (s && s.session) await s.session.release();
    }
  }
}
