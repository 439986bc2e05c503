// Offline copy of the demo: every same-origin GET the page makes (its code, onnxruntime-web and its
// WASM, three.js, the bundle files) is stored as it is fetched. Network first, so a rebuilt bundle or a
// new version is picked up whenever the server is reachable; the stored copy answers when it is not.
// (The bundle is checksummed against its manifest on every load either way.)
const CACHE = 'cranio-demo-v1';

self.addEventListener('install', () => self.skipWaiting());
self.addEventListener('activate', (e) => e.waitUntil(self.clients.claim()));

self.addEventListener('fetch', (event) => {
  const req = event.request;
  if (req.method !== 'GET' || new URL(req.url).origin !== self.location.origin) return;
  event.respondWith((async () => {
    const cache = await caches.open(CACHE);
    try {
      const resp = await fetch(req);
      if (resp.ok && resp.status === 200) await cache.put(req, resp.clone());
      return resp;
    } catch (e) {
      const hit = await cache.match(req, { ignoreVary: true });
      if (hit) return hit;
      throw e;
    }
  })());
});
