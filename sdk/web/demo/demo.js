// The demo page: pick, drop or photograph a face; see the landmarks and the skull over the photo; turn
// the skull in 3D; download GLB/OBJ/PLY and the JSON result. URL parameters: bundle=<url of a bundle
// directory> (default: the repository's embedded default bundle), backend=wasm|webgpu|auto (default
// wasm), sw=0 (no service worker, i.e. no offline copy).
//
// window.cranioDemo exposes the state for scripted use (tests/test_web_runtime.py drives this page).

import { Bundle, Predictor, dumpsResult, resultDict, toRGB } from 'cranio-web';
import { SkullOverlay, SkullViewer } from './viewer.js';

const params = new URLSearchParams(location.search);
const BUNDLE_URL = new URL(params.get('bundle') || '../../cranio/models/default/', location.href).href;
const BACKEND = params.get('backend') || 'wasm';

const $ = (id) => document.getElementById(id);
const status = (text) => { $('status').textContent = text; };

const demo = {
  state: 'loading', error: null, bundle: null, bundleMs: null, predictor: null, faces: [], rgb: null, result: null, name: null,
  /** Run on a Blob/File (what the file picker, drop and camera hand over). */
  run: (blob, name) => runOn(blob, name),
  /** The JSON download's text. */
  resultJSON: () => dumpsResult(demo.result, 1),
};
window.cranioDemo = demo;

function fail(e) {
  demo.state = 'error';
  demo.error = e && e.message ? e.message : String(e);
  status(`Error: ${demo.error}`);
  console.error(e);
}

// Offline: the service worker keeps a copy of everything this page fetched (code, ORT, the bundle).
if ('serviceWorker' in navigator && params.get('sw') !== '0') {
  navigator.serviceWorker.register('sw.js').catch((e) => console.warn('no offline copy:', e));
}

const viewer = new SkullViewer($('viewer'));
const overlay = new SkullOverlay($('overlay'));

async function makePredictor() {
  const mf = $('max-faces').value;
  demo.predictor = await Predictor.fromBundle(demo.bundle, { maxFaces: mf === '' ? 0 : Number(mf), backend: BACKEND });
}

/** Store what this first visit loaded before the service worker took control, so a reload works offline. */
async function keepOffline() {
  if (!('caches' in window) || params.get('sw') === '0') return;
  try {
    const loaded = performance.getEntriesByType('resource').filter((r) => !r.responseStatus || r.responseStatus === 200);
    const urls = [location.href, ...loaded.map((r) => r.name)].filter((u) => new URL(u).origin === location.origin);
    const cache = await caches.open('cranio-demo-v1'); // the cache sw.js reads
    const done = await Promise.allSettled([...new Set(urls)].map(async (u) => { if (!(await cache.match(u))) await cache.add(u); }));
    const failed = done.filter((d) => d.status === 'rejected');
    if (failed.length) console.warn(`offline copy: ${failed.length} of ${done.length} files not stored`, failed[0].reason);
  } catch (e) {
    console.warn('offline copy incomplete:', e);
  }
}

async function start() {
  const t0 = performance.now();
  demo.bundle = await Bundle.load(BUNDLE_URL);
  demo.bundleMs = performance.now() - t0; // fetch + SHA-256 + checks
  await makePredictor();
  const p = demo.predictor;
  demo.state = 'ready';
  status(`Ready: bundle '${p.bundle.name}' ${p.bundle.version} (${p.bundle.files.size} files, SHA-256 verified), `
    + `${p.backend.providers.join('+')} backend, loaded in ${((performance.now() - t0) / 1000).toFixed(1)} s.\nChoose a photo.`);
  keepOffline();
  $('credits').textContent = 'Models and data: ' + p.bundle.licenses.map((l) => `${l.component}: ${l.license}${l.credit ? ` (${l.credit})` : ''}`).join(' · ');
}

function drawMarks(faces, w, h) {
  const c = $('marks');
  c.width = w;
  c.height = h;
  const ctx = c.getContext('2d');
  if (!$('show-landmarks').checked) return;
  const r = Math.max(1, Math.round(Math.max(w, h) / 400));
  for (const f of faces) {
    ctx.strokeStyle = '#4fd1ff';
    ctx.lineWidth = r;
    ctx.strokeRect(f.box[0], f.box[1], f.box[2] - f.box[0], f.box[3] - f.box[1]);
    ctx.fillStyle = '#7CFC00';
    for (let i = 0; i < f.landmarks.length; i += 3) ctx.fillRect(f.landmarks[i] - r / 2, f.landmarks[i + 1] - r / 2, r, r);
    ctx.fillStyle = '#ff4f4f';
    for (let i = 0; i < f.keypoints.length; i += 2) ctx.fillRect(f.keypoints[i] - r, f.keypoints[i + 1] - r, 2 * r, 2 * r);
  }
}

function drawPhoto(rgb) {
  const c = $('photo');
  c.width = rgb.width;
  c.height = rgb.height;
  const img = new ImageData(rgb.width, rgb.height);
  for (let i = 0, j = 0; i < rgb.width * rgb.height; i++, j += 4) {
    img.data[j] = rgb.data[3 * i];
    img.data[j + 1] = rgb.data[3 * i + 1];
    img.data[j + 2] = rgb.data[3 * i + 2];
    img.data[j + 3] = 255;
  }
  c.getContext('2d').putImageData(img, 0, 0);
}

function redraw() {
  if (!demo.rgb) return;
  const { width: w, height: h } = demo.rgb;
  drawMarks(demo.faces, w, h);
  overlay.show($('show-skull').checked ? demo.faces : [], w, h);
}

async function runOn(blob, name = blob.name || 'image') {
  if (!demo.predictor) return;
  demo.state = 'busy';
  status(`Predicting ${name}…`);
  try {
    const t0 = performance.now();
    const rgb = await toRGB(blob, name); // decoded once: what is shown is what the models saw
    const faces = await demo.predictor.predictRGB(rgb);
    const ms = performance.now() - t0;
    Object.assign(demo, { rgb, faces, name, result: resultDict(name, [rgb.width, rgb.height], demo.predictor.bundle, faces) });
    drawPhoto(rgb);
    redraw();
    for (const b of document.querySelectorAll('[data-download]')) b.disabled = faces.length === 0;
    if (faces.length) viewer.show(faces[0].skull);
    const t = demo.predictor.timings;
    $('info').textContent = faces.length === 0 ? '' : faces.map((f, i) => `face ${i}: score ${f.score.toFixed(3)}, presence ${f.presence.toFixed(3)}, `
      + `${f.detector}${f.recropped ? ', re-cropped' : ''}${f.truncated ? ', cut by the border' : ''}\n`
      + `  skull: ${f.skull.vertexCount} vertices, ${f.skull.faceCount} triangles (${f.skull.partNames.join(', ')})`).join('\n')
      + '\n' + Object.entries(t).map(([k, v]) => `${k} ${v.toFixed(0)} ms`).join(' · ');
    status(faces.length ? `${name}: ${faces.length} face(s) in ${ms.toFixed(0)} ms.` : `${name}: no face found.`);
    demo.state = 'done';
  } catch (e) {
    fail(e);
  }
}

// -- inputs ---------------------------------------------------------------------------------------
$('file').addEventListener('change', (e) => { if (e.target.files[0]) runOn(e.target.files[0]); });
const drop = $('drop');
drop.addEventListener('dragover', (e) => { e.preventDefault(); drop.classList.add('over'); });
drop.addEventListener('dragleave', () => drop.classList.remove('over'));
drop.addEventListener('drop', (e) => {
  e.preventDefault();
  drop.classList.remove('over');
  const f = [...e.dataTransfer.files].find((x) => x.type.startsWith('image/')) || e.dataTransfer.files[0];
  if (f) runOn(f);
});
document.addEventListener('paste', (e) => {
  const f = [...(e.clipboardData?.files || [])].find((x) => x.type.startsWith('image/'));
  if (f) runOn(f, 'pasted image');
});

let stream = null;
$('camera').addEventListener('click', async () => {
  const video = $('video');
  if (stream) {
    stream.getTracks().forEach((t) => t.stop());
    stream = null;
    video.hidden = $('capture').hidden = true;
    $('camera').textContent = 'Use the camera';
    return;
  }
  try {
    stream = await navigator.mediaDevices.getUserMedia({ video: { facingMode: 'user' }, audio: false });
  } catch (e) {
    status(`No camera: ${e.message}`);
    return;
  }
  video.srcObject = stream;
  await video.play();
  video.hidden = $('capture').hidden = false;
  $('camera').textContent = 'Stop the camera';
});
$('capture').addEventListener('click', async () => {
  const video = $('video');
  const c = new OffscreenCanvas(video.videoWidth, video.videoHeight);
  c.getContext('2d').drawImage(video, 0, 0);
  runOn(await c.convertToBlob({ type: 'image/png' }), 'camera');
});

$('show-landmarks').addEventListener('change', redraw);
$('show-skull').addEventListener('change', redraw);
$('max-faces').addEventListener('change', async () => {
  try {
    await demo.predictor.release();
    await makePredictor();
    status('Faces per photo changed; choose a photo.');
  } catch (e) { fail(e); }
});
for (const b of document.querySelectorAll('[data-view]')) b.addEventListener('click', () => viewer.view(b.dataset.view));

// -- downloads -------------------------------------------------------------------------------------
function save(bytes, filename, type) {
  const url = URL.createObjectURL(new Blob([bytes], { type }));
  const a = Object.assign(document.createElement('a'), { href: url, download: filename });
  document.body.append(a);
  a.click();
  a.remove();
  setTimeout(() => URL.revokeObjectURL(url), 10000);
}
const TYPES = { glb: 'model/gltf-binary', obj: 'model/obj', ply: 'application/octet-stream', json: 'application/json' };
for (const b of document.querySelectorAll('[data-download]')) {
  b.addEventListener('click', () => {
    const fmt = b.dataset.download;
    const stem = (demo.name || 'image').replace(/\.[^.]*$/, '').replace(/[^\w.-]+/g, '_');
    if (fmt === 'json') save(demo.resultJSON(), `${stem}.json`, TYPES.json);
    else demo.faces.forEach((f, i) => save(f.skull.toBytes(fmt), `${stem}_face${i}_skull.${fmt}`, TYPES[fmt]));
  });
}

start().catch(fail);
