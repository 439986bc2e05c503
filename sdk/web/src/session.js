// onnxruntime-web sessions with the contract's settings (sdk/cranio/session.py): all graph optimisations,
// sequential execution, errors-only logging; each session's inputs/outputs checked against the manifest.
//
// The ORT build is imported lazily by its package sub-path, so a bundler or an import map decides where
// it lives: 'onnxruntime-web/wasm' (WASM only, 14 MB binary) unless WebGPU is asked for and the browser
// has an adapter, then 'onnxruntime-web/webgpu' (WebGPU with WASM fallback). One build per page.

import { BundleError, CranioError } from './errors.js';

let ortPromise = null;
let ortBuild = null;

async function hasWebGPU() {
  try {
    return !!(globalThis.navigator && navigator.gpu && await navigator.gpu.requestAdapter());
  } catch {
    return false;
  }
}

/**
 * Load onnxruntime-web once per page.
 * @param {'wasm'|'webgpu'|'auto'} backend  'auto' = WebGPU where the browser has an adapter, else WASM
 * @returns {Promise<{ort: any, build: string, providers: string[]}>}
 */
export async function loadOrt(backend = 'wasm', numThreads = 1) {
  if (!['wasm', 'webgpu', 'auto'].includes(backend)) {
    throw new CranioError(`backend must be 'wasm', 'webgpu' or 'auto', got ${JSON.stringify(backend)}`);
  }
  const want = backend === 'wasm' ? 'wasm' : (await hasWebGPU()) ? 'webgpu' : (backend === 'webgpu' ? null : 'wasm');
  if (want === null) throw new CranioError("backend 'webgpu' asked for, but this browser offers no WebGPU adapter (use 'wasm' or 'auto')");
  if (ortPromise && ortBuild !== want) {
    throw new CranioError(`onnxruntime-web's '${ortBuild}' build is already loaded in this page; one build per page (asked for '${want}')`);
  }
  if (!ortPromise) {
    ortBuild = want;
    ortPromise = (want === 'webgpu' ? import('onnxruntime-web/webgpu') : import('onnxruntime-web/wasm')).then((mod) => {
      const ort = mod.default && mod.default.InferenceSession ? mod.default : mod;
      // threads need a cross-origin-isolated page; 1 thread is what the parity tests run
      ort.env.wasm.numThreads = numThreads;
      ort.env.logLevel = 'error';
      return ort;
    }).catch((e) => {
      ortPromise = null;
      throw new CranioError(`cannot load onnxruntime-web (${want} build): ${e && e.message ? e.message : e}`);
    });
  }
  const ort = await ortPromise;
  return { ort, build: want, providers: want === 'webgpu' ? ['webgpu', 'wasm'] : ['wasm'] };
}

const ORT_TYPES = { float32: 'float32', uint8: 'uint8', uint32: 'uint32', int64: 'int64', int32: 'int32', float64: 'float64', float16: 'float16', bool: 'bool' };

/** Model input/output names, dtypes and fixed dims must match what ONNX Runtime reports (bundle.py check_session_io). */
export function checkSessionIO(spec, session) {
  for (const [kind, declared, names, meta] of [
    ['input', spec.inputs, session.inputNames, session.inputMetadata],
    ['output', spec.outputs, session.outputNames, session.outputMetadata]]) {
    const have = [...names].sort();
    const want = declared.map((t) => t.name).sort();
    if (JSON.stringify(have) !== JSON.stringify(want)) {
      throw new BundleError(`${spec.file}: ${kind}s are ${JSON.stringify(have)} in the ONNX model but ${JSON.stringify(want)} in the manifest`);
    }
    if (!meta) continue; // older ORT builds report names only
    const byName = new Map(meta.map((m) => [m.name, m]));
    for (const t of declared) {
      const a = byName.get(t.name);
      if (!a || !a.isTensor) continue;
      const dtype = ORT_TYPES[a.type] || a.type;
      if (dtype !== t.dtype) throw new BundleError(`${spec.file}: ${kind} '${t.name}' is ${dtype} in the ONNX model, manifest says ${t.dtype}`);
      const shape = a.shape || [];
      if (shape.length === 0) continue; // shape not recorded in the model
      if (shape.length !== t.shape.length) {
        throw new BundleError(`${spec.file}: ${kind} '${t.name}' has rank ${shape.length} in the ONNX model (${JSON.stringify(shape)}), manifest says ${JSON.stringify(t.shape)}`);
      }
      shape.forEach((dModel, i) => {
        const dMan = t.shape[i];
        const fixed = typeof dModel === 'number' && dModel >= 0;
        if (typeof dMan === 'number' && fixed && dModel !== dMan) {
          throw new BundleError(`${spec.file}: ${kind} '${t.name}' dim ${i} is ${dModel} in the ONNX model, manifest says ${dMan}`);
        }
        if (typeof dMan === 'string' && fixed) {
          throw new BundleError(`${spec.file}: ${kind} '${t.name}' dim ${i} is fixed to ${dModel} in the ONNX model, manifest says it is dynamic ('${dMan}')`);
        }
      });
    }
  }
}

/** Create the session for model `key` from the bundle's verified bytes and check its I/O. */
export async function openSession(ortInfo, bundle, key) {
  const spec = bundle.models[key];
  if (!spec) throw new BundleError(`${bundle.source}: bundle has no model '${key}' (has ${JSON.stringify(Object.keys(bundle.models).sort())})`);
  let session;
  try {
    session = await ortInfo.ort.InferenceSession.create(bundle.modelBytes(key), {
      executionProviders: ortInfo.providers,
      graphOptimizationLevel: 'all',
      executionMode: 'sequential',
      logSeverityLevel: 3,
    });
  } catch (e) {
    throw new BundleError(`${spec.file}: ONNX Runtime (web) cannot load model '${key}': ${e && e.message ? e.message : e}`);
  }
  checkSessionIO(spec, session);
  return session;
}
