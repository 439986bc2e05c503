// Drives the demo page (sdk/web/demo/) in Debian's headless Chromium through playwright-core, for
// tests/test_web_runtime.py: loads the page, runs each photo through the file picker, and writes what
// the page computed (exact float32 bytes, base64) and screenshots of the overlay and the 3D viewer.
// Then, with the network cut, reloads the page and predicts the first photo again (the offline copy).
//
//   node run_demo.mjs '{"url": "http://127.0.0.1:PORT/sdk/web/demo/", "photos": [...], "out": "DIR",
//                       "chromium": "/usr/bin/chromium", "offline": true}'
import { chromium } from 'playwright-core';
import { mkdtempSync, rmSync, writeFileSync } from 'node:fs';
import { tmpdir } from 'node:os';
import { join } from 'node:path';

const cfg = JSON.parse(process.argv[2]);
const TIMEOUT = cfg.timeout_ms || 60000;
// Without the background-networking flags Chromium's own connections are refused on a closed network.
const ARGS = ['--headless', '--no-sandbox', '--disable-gpu', '--disable-quic', '--no-first-run',
  '--disable-background-networking', '--disable-component-update', '--disable-sync'];

const profile = mkdtempSync(join(tmpdir(), 'cranio-chromium-'));
const log = [];
let context;
try {
  context = await chromium.launchPersistentContext(profile, {
    executablePath: cfg.chromium || '/usr/bin/chromium', headless: true, args: ARGS, viewport: { width: 1400, height: 760 },
  });
  const page = context.pages()[0] || await context.newPage();
  page.on('console', (m) => log.push(`[${m.type()}] ${m.text()}`));
  page.on('pageerror', (e) => log.push(`[pageerror] ${e.message}`));

  const waitState = async (states) => {
    await page.waitForFunction((s) => window.cranioDemo && s.includes(window.cranioDemo.state), states, { timeout: TIMEOUT, polling: 50 });
    return page.evaluate(() => ({ state: window.cranioDemo.state, error: window.cranioDemo.error }));
  };
  const collect = () => page.evaluate(async () => {
    const d = window.cranioDemo;
    const b64 = (a) => {
      const u = new Uint8Array(a.buffer, a.byteOffset, a.byteLength);
      let s = '';
      for (let i = 0; i < u.length; i += 0x8000) s += String.fromCharCode.apply(null, u.subarray(i, i + 0x8000));
      return btoa(s);
    };
    const hex = (buf) => Array.from(new Uint8Array(buf), (x) => x.toString(16).padStart(2, '0')).join('');
    return {
      width: d.rgb.width, height: d.rgb.height,
      rgb_sha256: hex(await crypto.subtle.digest('SHA-256', d.rgb.data)),
      backend: d.predictor.backend, timings: d.predictor.timings, load_timings: { bundle: d.bundleMs, ...d.predictor.loadTimings },
      result_json: d.resultJSON(), // the JSON download's text
      faces: d.faces.map((f) => ({
        landmarks: b64(f.landmarks), vertices: b64(f.skull.vertices), vertex_count: f.skull.vertexCount,
        skull_coeffs: b64(f.skullCoeffs), box: b64(f.box),
      })),
      // the first skull as the demo's download buttons write it
      files: d.faces.length ? Object.fromEntries(['glb', 'ply', 'obj'].map((fmt) => [fmt, b64(d.faces[0].skull.toBytes(fmt))])) : {},
    };
  });
  const runPhoto = async (photo, shots) => {
    await page.setInputFiles('#file', photo);
    const st = await waitState(['done', 'error']);
    if (st.state === 'error') return { photo, error: st.error };
    const r = { photo, ...(await collect()) };
    if (cfg.repeat) { // benchmark: predict again on the same pixels, per-stage milliseconds of each run
      r.repeat_timings = await page.evaluate(async (n) => {
        const d = window.cranioDemo;
        const out = [];
        for (let i = 0; i < n; i++) {
          const t = performance.now();
          await d.predictor.predictRGB(d.rgb);
          out.push({ ...d.predictor.timings, total: performance.now() - t });
        }
        return out;
      }, cfg.repeat);
    }
    if (shots) {
      const stem = photo.split('/').pop().replace(/\.[^.]*$/, '');
      r.overlay_png = join(cfg.out, `${stem}_overlay.png`);
      r.viewer_png = join(cfg.out, `${stem}_viewer.png`);
      await page.locator('#stack').screenshot({ path: r.overlay_png });
      await page.locator('#viewer').screenshot({ path: r.viewer_png });
      // the same view with skull and landmarks switched off: what the overlay added is the difference
      r.photo_png = join(cfg.out, `${stem}_photo.png`);
      await page.uncheck('#show-skull');
      await page.uncheck('#show-landmarks');
      await page.locator('#stack').screenshot({ path: r.photo_png });
      await page.check('#show-skull');
      await page.check('#show-landmarks');
    }
    return r;
  };

  const t0 = Date.now();
  await page.goto(cfg.url);
  const ready = await waitState(['ready', 'error']);
  const out = { ready, load_ms: Date.now() - t0, runs: [] };
  if (ready.state === 'ready') {
    for (const photo of cfg.photos) out.runs.push(await runPhoto(photo, true));
    await page.screenshot({ path: join(cfg.out, 'demo_page.png') });
    // the library's API on wrong input: each call must fail with its own error class and a message
    out.api_errors = await page.evaluate(async () => {
      const { Predictor } = await import('cranio-web');
      const p = window.cranioDemo.predictor;
      const cases = {
        null_image: () => p.predict(null),
        number_image: () => p.predict(42),
        short_pixels: () => p.predict({ data: new Uint8Array(5), width: 2, height: 2 }),
        float_pixels: () => p.predict({ data: new Float32Array(12), width: 2, height: 2 }),
        empty_canvas: () => p.predict(new OffscreenCanvas(0, 0)),
        empty_blob: () => p.predict(new Blob([])),
        bad_option: () => Predictor.fromBundle(window.cranioDemo.bundle, { maxFaces: -1 }),
        unknown_option: () => Predictor.fromBundle(window.cranioDemo.bundle, { max_faces: 2 }),
        // headless Chromium runs with --disable-gpu: no adapter, so 'webgpu' must say so ('auto' falls back)
        webgpu: () => Predictor.fromBundle(window.cranioDemo.bundle, { backend: 'webgpu' }),
      };
      const res = {};
      for (const [k, f] of Object.entries(cases)) {
        try { await f(); res[k] = 'no error'; } catch (e) { res[k] = `${e.name}: ${e.message}`; }
      }
      // a blank image is no error: no face, an empty list
      res.blank_faces = (await p.predict({ data: new Uint8Array(64 * 64 * 3).fill(128), width: 64, height: 64 })).length;
      return res;
    });
    // a file that is no image: a clear error on the page, and the page keeps working
    out.bad_images = [];
    for (const bad of cfg.bad_images || []) {
      await page.setInputFiles('#file', bad);
      out.bad_images.push({ file: bad, ...(await waitState(['done', 'error'])) });
    }
    if (cfg.offline && cfg.photos.length) {
      await page.evaluate(() => navigator.serviceWorker.ready);
      await context.setOffline(true);
      // proof that the network is really gone for this page: an uncached URL must fail
      out.offline_probe = await page.evaluate(() => fetch(`./not-cached-${Date.now()}.txt`).then((r) => `HTTP ${r.status}`, (e) => `failed: ${e.message}`));
      await page.reload();
      out.offline_ready = await waitState(['ready', 'error']);
      if (out.offline_ready.state === 'ready') out.offline_run = await runPhoto(cfg.photos[0], false);
    }
  }
  // tampered or incomplete bundles: the page must say which file is wrong and why
  out.bad_bundles = [];
  for (const b of cfg.bad_bundles || []) {
    await context.setOffline(false);
    await page.goto(`${cfg.url.split('?')[0]}?sw=0&bundle=${encodeURIComponent(b)}`);
    out.bad_bundles.push({ bundle: b, ...(await waitState(['ready', 'error'])) });
  }
  out.console = log;
  writeFileSync(join(cfg.out, 'results.json'), JSON.stringify(out));
} catch (e) {
  writeFileSync(join(cfg.out, 'results.json'), JSON.stringify({ fatal: String(e && e.stack ? e.stack : e), console: log }));
  process.exitCode = 1;
} finally {
  if (context) await context.close();
  rmSync(profile, { recursive: true, force: true });
}
