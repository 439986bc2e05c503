// Model bundle: manifest.json and the files it names, fetched and validated as the Python runtime does
// (sdk/cranio/bundle.py): schema, safe relative paths, byte counts, SHA-256 (SubtleCrypto), array
// dtypes/shapes/byte lengths, required models and arrays, skull topology. Each file is fetched once and
// the bytes that were checksummed are the bytes that are used. Nothing is hard-coded: vertex counts,
// tensor names and shapes all come from the manifest.

import { BundleError } from './errors.js';

export const SCHEMA = 'cranio.bundle';
export const SCHEMA_VERSION = 1;
export const MANIFEST = 'manifest.json';
/** Models and arrays the photo pipeline needs (bundle.py REQUIRED_MODELS / REQUIRED_ARRAYS). */
export const REQUIRED_MODELS = ['detector', 'landmarker', 'face_fit', 'skull_regressor', 'skull_decoder'];
export const REQUIRED_ARRAYS = ['skull_faces', 'skull_parts'];
/** No single bundle file may be larger than this (bundle.py MAX_FILE_BYTES). */
export const MAX_FILE_BYTES = 2 ** 30;
/** Nor all of them together (bundle.py MAX_BUNDLE_BYTES). */
export const MAX_BUNDLE_BYTES = 2 ** 30;
/** Array and tensor dimensions stay below this (bundle.py MAX_DIM). */
export const MAX_DIM = 2 ** 31 - 1;
const MAX_MANIFEST_BYTES = 16 << 20;
const SHA256_RE = /^[0-9a-f]{64}$/;
/** Raw array dtypes of the contract and the typed arrays that hold them. */
export const DTYPES = { uint8: Uint8Array, uint32: Uint32Array, float32: Float32Array };
const LITTLE_ENDIAN = new Uint8Array(new Uint16Array([1]).buffer)[0] === 1;

const fail = (where, problem) => new BundleError(`${where}: ${problem}`);

/** Manifest paths are relative POSIX paths without '..', '.', empty parts, absolute parts, drives or backslashes. */
function checkRelPath(where, p) {
  if (typeof p !== 'string' || !p) throw fail(where, `path must be a non-empty string, got ${JSON.stringify(p)}`);
  if (p.includes('\\') || p.includes('\0') || p.startsWith('/') || /^[A-Za-z]:/.test(p)) {
    throw fail(where, `unsafe path ${JSON.stringify(p)} (must be relative, '/'-separated, no drive or backslash)`);
  }
  if (p.split('/').some((part) => part === '..' || part === '.' || part === '')) {
    throw fail(where, `unsafe path ${JSON.stringify(p)} (no '.', '..' or empty components allowed)`);
  }
  // URL resolution would also interpret these; a bundle file name never needs them
  if (/[?#%]/.test(p)) throw fail(where, `unsafe path ${JSON.stringify(p)} (no '?', '#' or '%' allowed)`);
  return p;
}

const isInt = (v) => typeof v === 'number' && Number.isInteger(v);
const isObj = (v) => v !== null && typeof v === 'object' && !Array.isArray(v);

function tensorSpecs(where, items) {
  if (!Array.isArray(items) || items.length === 0) throw fail(where, 'must be a non-empty list of {name, dtype, shape}');
  const out = items.map((t, i) => {
    const w = `${where}[${i}]`;
    if (!isObj(t)) throw fail(w, `must be an object, got ${JSON.stringify(t)}`);
    const { name, dtype, shape } = t;
    if (typeof name !== 'string' || !name) throw fail(w, `name must be a non-empty string, got ${JSON.stringify(name)}`);
    if (!(dtype in DTYPES)) throw fail(w, `dtype ${JSON.stringify(dtype)} of '${name}' is not one of ${Object.keys(DTYPES).sort()}`);
    if (!Array.isArray(shape) || !shape.every((d) => (isInt(d) && d >= 0 && d <= MAX_DIM) || (typeof d === 'string' && d))) {
      throw fail(w, `shape of '${name}' must be a list of ints in [0, ${MAX_DIM}] or symbolic names, got ${JSON.stringify(shape).slice(0, 120)}`);
    }
    return { name, dtype, shape: [...shape] };
  });
  const names = out.map((t) => t.name);
  if (new Set(names).size !== names.length) throw fail(where, `duplicate tensor names ${JSON.stringify(names)}`);
  return out;
}

function entryFile(where, spec, fields, files) {
  if (!isObj(spec)) throw fail(where, `must be an object ${fields}`);
  const rel = checkRelPath(`${where}.file`, spec.file);
  if (!files.has(rel)) throw fail(where, `file '${rel}' is not listed in 'files' (so it is not checksummed)`);
  return rel;
}

/** Raw little-endian bytes -> a native typed array (a copy, so later changes to the bytes cannot leak in). */
function typedArray(dtype, bytes) {
  const Ctor = DTYPES[dtype];
  const n = bytes.byteLength / Ctor.BYTES_PER_ELEMENT;
  if (LITTLE_ENDIAN) return new Ctor(bytes.slice().buffer, 0, n);
  const view = new DataView(bytes.buffer, bytes.byteOffset, bytes.byteLength);
  const out = new Ctor(n);
  for (let i = 0; i < n; i++) {
    out[i] = dtype === 'uint8' ? view.getUint8(i) : dtype === 'uint32' ? view.getUint32(4 * i, true) : view.getFloat32(4 * i, true);
  }
  return out;
}

async function sha256Hex(bytes) {
  const subtle = globalThis.crypto && globalThis.crypto.subtle;
  if (!subtle) {
    throw new BundleError('checksums need SubtleCrypto (crypto.subtle), which browsers offer only to secure pages: '
      + 'serve the page over https:// or from http://localhost / http://127.0.0.1');
  }
  const digest = new Uint8Array(await subtle.digest('SHA-256', bytes));
  return Array.from(digest, (b) => b.toString(16).padStart(2, '0')).join('');
}

/**
 * A bundle source that fetches files relative to a base URL (a directory URL, or the URL of manifest.json).
 * @param {string|URL} url
 * @param {{fetch?: typeof fetch}} [opts]
 */
export function urlSource(url, opts = {}) {
  const fetchFn = opts.fetch || globalThis.fetch.bind(globalThis);
  let base = new URL(String(url), globalThis.location ? globalThis.location.href : undefined);
  if (base.pathname.endsWith('/' + MANIFEST)) base = new URL('.', base);
  else if (!base.pathname.endsWith('/')) base = new URL(base.pathname + '/' + base.search, base);
  return {
    label: base.href,
    /** @returns {Promise<Uint8Array|null>} null when the file does not exist */
    async read(rel, limit) {
      const u = new URL(rel, base);
      let resp;
      try {
        resp = await fetchFn(u.href);
      } catch (e) {
        throw fail(rel, `cannot fetch ${u.href} (${e && e.message ? e.message : e})`);
      }
      if (resp.status === 404 || resp.status === 410) return null;
      if (!resp.ok) throw fail(rel, `cannot fetch ${u.href} (HTTP ${resp.status} ${resp.statusText})`);
      const declared = Number(resp.headers.get('content-length'));
      if (Number.isFinite(declared) && declared > limit && !resp.headers.get('content-encoding')) {
        throw fail(rel, `is ${declared} bytes, more than expected (${limit})`);
      }
      const data = new Uint8Array(await resp.arrayBuffer());
      if (data.byteLength > limit) throw fail(rel, `is ${data.byteLength} bytes, more than expected (${limit})`);
      return data;
    },
  };
}

/**
 * A bundle source over files the user picked or dropped: a Map (or object) from the manifest's relative
 * paths to Blob/File/ArrayBuffer/Uint8Array.
 */
export function filesSource(files, label = 'files') {
  const map = files instanceof Map ? files : new Map(Object.entries(files));
  return {
    label,
    async read(rel, limit) {
      const f = map.get(rel);
      if (f === undefined) return null;
      const size = f.size !== undefined ? f.size : f.byteLength;
      if (size > limit) throw fail(rel, `is ${size} bytes, more than expected (${limit})`);
      if (typeof Blob !== 'undefined' && f instanceof Blob) return new Uint8Array(await f.arrayBuffer());
      if (f instanceof ArrayBuffer) return new Uint8Array(f.slice(0));
      if (ArrayBuffer.isView(f)) return new Uint8Array(f.buffer.slice(f.byteOffset, f.byteOffset + f.byteLength));
      throw fail(rel, `unsupported file object ${Object.prototype.toString.call(f)}`);
    },
  };
}

/** A validated bundle; use {@link Bundle.load}. */
export class Bundle {
  constructor(source, manifest, files, models, arrays, blobs) {
    /** where it came from (URL or label) */
    this.source = source;
    this.manifest = manifest;
    /** @type {Map<string, {path: string, sha256: string, bytes: number}>} */
    this.files = files;
    /** @type {Object<string, {key: string, file: string, inputs: Array, outputs: Array}>} */
    this.models = models;
    /** @type {Object<string, {data: Uint8Array|Uint32Array|Float32Array, shape: number[], dtype: string}>} */
    this.arrays = arrays;
    this._blobs = blobs;
  }

  get name() { return this.manifest.name; }
  get version() { return this.manifest.version; }
  get thresholds() { return { ...(this.manifest.thresholds || {}) }; }
  get partNames() { return [...this.manifest.part_names]; }
  get licenses() { return [...(this.manifest.licenses || [])]; }

  hasModel(key) { return Object.prototype.hasOwnProperty.call(this._blobs, key); }

  /** The verified bytes of model `key`. */
  modelBytes(key) {
    if (!this.hasModel(key)) throw new BundleError(`${this.source}: bundle has no model '${key}' (has ${Object.keys(this._blobs).sort()})`);
    return this._blobs[key];
  }

  /**
   * Fetch and validate a bundle.
   * @param {string|URL|{label: string, read: Function}} source  base URL (directory or manifest.json URL) or a source object
   * @param {{fetch?: typeof fetch}} [opts]
   */
  static async load(source, opts = {}) {
    const src = typeof source === 'string' || source instanceof URL ? urlSource(source, opts) : source;
    if (!src || typeof src.read !== 'function') throw new BundleError('Bundle.load needs a URL or a source with read(path, limit)');
    const raw = await src.read(MANIFEST, MAX_MANIFEST_BYTES);
    if (raw === null) throw fail(`${src.label}${src.label.endsWith('/') ? '' : '/'}${MANIFEST}`, 'missing (is this a cranio bundle?)');
    let m;
    try {
      m = JSON.parse(new TextDecoder('utf-8', { fatal: true }).decode(raw)); // drops a byte-order mark, as bundle.py
    } catch (e) {
      throw fail(MANIFEST, `not valid UTF-8 JSON (${e.message})`);
    }
    if (!isObj(m)) throw fail(MANIFEST, 'must be a JSON object');
    if (m.schema !== SCHEMA) throw fail(MANIFEST, `schema is ${JSON.stringify(m.schema)}, expected '${SCHEMA}'`);
    if (m.schema_version !== SCHEMA_VERSION) {
      throw fail(MANIFEST, `schema_version ${JSON.stringify(m.schema_version)} is not supported (this runtime reads version ${SCHEMA_VERSION})`);
    }
    for (const [key, check, what] of [['name', (v) => typeof v === 'string', 'str'], ['version', (v) => typeof v === 'string', 'str'],
      ['files', Array.isArray, 'list'], ['models', isObj, 'dict'], ['arrays', isObj, 'dict'], ['part_names', Array.isArray, 'list']]) {
      if (!check(m[key])) throw fail(MANIFEST, `'${key}' is missing or not a ${what}`);
    }
    if ((m.units ?? 'mm') !== 'mm') throw fail(MANIFEST, `units ${JSON.stringify(m.units)} unsupported (mm expected)`);
    const th = m.thresholds ?? {};
    if (!isObj(th) || !Object.values(th).every((v) => typeof v === 'number' && Number.isFinite(v) && v >= 0 && v <= 1)) {
      throw fail(MANIFEST, `thresholds must map names to numbers in [0, 1], got ${JSON.stringify(th)}`);
    }
    if (m.part_names.length === 0 || !m.part_names.every((n) => typeof n === 'string' && n)) {
      throw fail(MANIFEST, `part_names must be a non-empty list of strings, got ${JSON.stringify(m.part_names)}`);
    }

    // files: safe paths, unique, byte counts and SHA-256 verified on the bytes we keep
    const declared = m.files.reduce((a, f) => a + (isObj(f) && isInt(f.bytes) && f.bytes > 0 ? f.bytes : 0), 0);
    if (declared > MAX_BUNDLE_BYTES) throw fail(MANIFEST, `files add up to ${declared} bytes, more than the total limit of ${MAX_BUNDLE_BYTES}`);
    const files = new Map();
    const data = new Map();
    const entries = m.files.map((f, i) => {
      const w = `${MANIFEST} files[${i}]`;
      if (!isObj(f)) throw fail(w, 'must be an object {path, sha256, bytes}');
      const rel = checkRelPath(w, f.path);
      if (rel === MANIFEST) throw fail(w, 'manifest.json cannot list itself');
      if (files.has(rel)) throw fail(w, `duplicate path '${rel}'`);
      const { sha256, bytes } = f;
      if (typeof sha256 !== 'string' || !SHA256_RE.test(sha256)) {
        throw fail(rel, `sha256 in the manifest must be 64 lowercase hex digits, got ${JSON.stringify(sha256)}`);
      }
      if (!isInt(bytes) || bytes < 0 || bytes > MAX_FILE_BYTES) {
        throw fail(rel, `byte count in the manifest must be an integer in [0, ${MAX_FILE_BYTES}], got ${JSON.stringify(bytes)}`);
      }
      files.set(rel, { path: rel, sha256, bytes });
      return files.get(rel);
    });
    // fetch in parallel (the browser pipelines the requests), verify each as it arrives
    await Promise.all(entries.map(async ({ path: rel, sha256, bytes }) => {
      const blob = await src.read(rel, bytes);
      if (blob === null) throw fail(rel, `listed in the manifest but missing from the bundle (${src.label})`);
      if (blob.byteLength !== bytes) throw fail(rel, `is ${blob.byteLength} bytes, manifest says ${bytes} (truncated or replaced?)`);
      const digest = await sha256Hex(blob);
      if (digest !== sha256) throw fail(rel, `SHA-256 mismatch: file has ${digest}, manifest says ${sha256} (tampered or corrupt)`);
      data.set(rel, blob);
    }));

    const models = {};
    const blobs = {};
    for (const [key, spec] of Object.entries(m.models)) {
      const w = `${MANIFEST} models.${key}`;
      const rel = entryFile(w, spec, '{file, inputs, outputs}', files);
      models[key] = { key, file: rel, inputs: tensorSpecs(`${w}.inputs`, spec.inputs), outputs: tensorSpecs(`${w}.outputs`, spec.outputs) };
      blobs[key] = data.get(rel);
    }
    const missingModels = REQUIRED_MODELS.filter((k) => !(k in models));
    if (missingModels.length) throw fail(MANIFEST, `models ${JSON.stringify(missingModels)} are required but missing (has ${JSON.stringify(Object.keys(models).sort())})`);

    const arrays = {};
    for (const [key, spec] of Object.entries(m.arrays)) {
      const w = `${MANIFEST} arrays.${key}`;
      const rel = entryFile(w, spec, '{file, dtype, shape}', files);
      const { dtype, shape } = spec;
      if (!(dtype in DTYPES)) throw fail(rel, `dtype ${JSON.stringify(dtype)} is not one of ${Object.keys(DTYPES).sort()}`);
      if (!Array.isArray(shape) || shape.length > 32 || !shape.every((d) => isInt(d) && d >= 0 && d <= MAX_DIM)) {
        throw fail(rel, `shape must be a list of at most 32 integers in [0, ${MAX_DIM}], got ${JSON.stringify(shape).slice(0, 120)}`);
      }
      const expect = shape.reduce((a, b) => a * b, 1) * DTYPES[dtype].BYTES_PER_ELEMENT;
      const bytes = data.get(rel);
      if (bytes.byteLength !== expect) throw fail(rel, `is ${bytes.byteLength} bytes but ${dtype} ${JSON.stringify(shape)} needs ${expect}`);
      arrays[key] = { data: typedArray(dtype, bytes), shape: [...shape], dtype };
    }
    const missingArrays = REQUIRED_ARRAYS.filter((k) => !(k in arrays));
    if (missingArrays.length) throw fail(MANIFEST, `arrays ${JSON.stringify(missingArrays)} are required but missing (has ${JSON.stringify(Object.keys(arrays).sort())})`);
    checkSkullTopology(m, arrays, models);
    checkSkullSd(arrays);
    return new Bundle(src.label, m, files, models, arrays, blobs);
  }
}

function checkSkullTopology(m, arrays, models) {
  const faces = arrays.skull_faces;
  const parts = arrays.skull_parts;
  if (faces.shape.length !== 2 || faces.shape[1] !== 3) throw fail('skull_faces', `shape must be [F, 3], got ${JSON.stringify(faces.shape)}`);
  if (parts.shape.length !== 1) throw fail('skull_parts', `shape must be [V], got ${JSON.stringify(parts.shape)}`);
  const nv = parts.shape[0];
  let fmax = -1;
  for (const i of faces.data) if (i > fmax) fmax = i;
  if (fmax >= nv) throw fail('skull_faces', `index ${fmax} out of range for ${nv} skull vertices`);
  let pmax = -1;
  for (const p of parts.data) if (p > pmax) pmax = p;
  if (pmax >= m.part_names.length) throw fail('skull_parts', `label ${pmax} has no entry in part_names ${JSON.stringify(m.part_names)}`);
  const declared = m.num_skull_vertices;
  if (isInt(declared) && declared && declared !== nv) throw fail(MANIFEST, `num_skull_vertices is ${declared} but skull_parts has ${nv} entries`);
  const v = models.skull_decoder.outputs.find((t) => t.name === 'vertices');
  if (v && v.shape.length === 3 && isInt(v.shape[1]) && v.shape[1] !== nv) {
    throw fail('skull_decoder', `declares ${v.shape[1]} output vertices but skull_parts has ${nv}`);
  }
}

/** Optional per-vertex skull SD (bundle.py _check_skull_sd): both arrays or neither, float32 [V], finite, >= 0. */
export const SKULL_SD_ARRAYS = ['skull_sd_reg_mm', 'skull_sd_fit_mm'];
function checkSkullSd(arrays) {
  const have = SKULL_SD_ARRAYS.filter((k) => k in arrays);
  if (!have.length) return;
  if (have.length !== SKULL_SD_ARRAYS.length) {
    const missing = SKULL_SD_ARRAYS.filter((k) => !(k in arrays));
    throw fail(MANIFEST, `arrays ${JSON.stringify(missing)} missing: the skull uncertainty needs both ${JSON.stringify(SKULL_SD_ARRAYS)}`);
  }
  const nv = arrays.skull_parts.shape[0];
  for (const k of SKULL_SD_ARRAYS) {
    const a = arrays[k];
    if (a.dtype !== 'float32' || a.shape.length !== 1 || a.shape[0] !== nv) {
      throw fail(k, `must be float32 [${nv}] (one SD per skull vertex), got ${a.dtype} ${JSON.stringify(a.shape)}`);
    }
    for (const v of a.data) if (!Number.isFinite(v) || v < 0) throw fail(k, 'must hold finite SDs >= 0 (mm)');
  }
}

/** The runtime feeds and fetches tensors by the contract's names; fail early and clearly if one is absent. */
export function requireIO(spec, inputs, outputs) {
  const haveIn = new Set(spec.inputs.map((t) => t.name));
  const haveOut = new Set(spec.outputs.map((t) => t.name));
  const missIn = inputs.filter((n) => !haveIn.has(n));
  const missOut = outputs.filter((n) => !haveOut.has(n));
  if (missIn.length || missOut.length) {
    throw fail(spec.file, `model '${spec.key}' lacks contract tensors: inputs ${JSON.stringify(missIn)} outputs ${JSON.stringify(missOut)}`);
  }
}
