// Images in: anything the browser can draw (ImageBitmap, canvas, <img>, <video>, VideoFrame, ImageData),
// a Blob/File (decoded by the browser), or raw pixels {data, width, height, channels}; out comes the
// contract's uint8 [H, W, 3] RGB (sdk/cranio/image.py): gray replicated, alpha dropped without blending,
// and the integer block downscale of huge images ("prepare"), bit-exact with the Python runtime.
//
// Decoding: createImageBitmap with colorSpaceConversion 'none' and premultiplyAlpha 'none', so the
// browser hands over the file's own samples (PNG decoding is lossless and matches OpenCV's; JPEG decoders
// differ by a few levels). EXIF orientation is applied, as the Python runtime does.

import { ImageError } from './errors.js';

/** Above this longest side the integer block downscale of the contract applies (image.py MAX_SIDE). */
export const MAX_SIDE = 2048;
/** Refuse more pixels than this (image.py MAX_PIXELS). */
export const MAX_PIXELS = 2 ** 28;

/**
 * @typedef {{data: Uint8Array, width: number, height: number}} RGBImage  uint8 RGB, row-major, 3 bytes a pixel
 */

const isDrawable = (x) => (typeof ImageBitmap !== 'undefined' && x instanceof ImageBitmap)
  || (typeof HTMLCanvasElement !== 'undefined' && x instanceof HTMLCanvasElement)
  || (typeof OffscreenCanvas !== 'undefined' && x instanceof OffscreenCanvas)
  || (typeof HTMLImageElement !== 'undefined' && x instanceof HTMLImageElement)
  || (typeof HTMLVideoElement !== 'undefined' && x instanceof HTMLVideoElement)
  || (typeof VideoFrame !== 'undefined' && x instanceof VideoFrame);

function sizeOf(x) {
  if (typeof HTMLImageElement !== 'undefined' && x instanceof HTMLImageElement) return [x.naturalWidth, x.naturalHeight];
  if (typeof HTMLVideoElement !== 'undefined' && x instanceof HTMLVideoElement) return [x.videoWidth, x.videoHeight];
  if (typeof VideoFrame !== 'undefined' && x instanceof VideoFrame) return [x.displayWidth, x.displayHeight];
  return [x.width, x.height];
}

function checkSize(w, h, name) {
  if (!(w > 0 && h > 0)) throw new ImageError(`${name}: image has no pixels (${w}x${h})`);
  if (w * h > MAX_PIXELS) throw new ImageError(`${name}: ${w}x${h} is more than ${MAX_PIXELS} pixels`);
}

/** RGBA bytes -> RGB bytes (alpha dropped, no blending). */
function rgbaToRgb(rgba, w, h) {
  const n = w * h;
  const out = new Uint8Array(n * 3);
  for (let i = 0, j = 0; i < n; i++, j += 4) {
    out[3 * i] = rgba[j];
    out[3 * i + 1] = rgba[j + 1];
    out[3 * i + 2] = rgba[j + 2];
  }
  return out;
}

function drawToRgb(src, name) {
  const [w, h] = sizeOf(src);
  checkSize(w, h, name);
  let ctx;
  if (typeof OffscreenCanvas !== 'undefined') {
    ctx = new OffscreenCanvas(w, h).getContext('2d', { willReadFrequently: true, colorSpace: 'srgb' });
  } else {
    const c = document.createElement('canvas');
    c.width = w;
    c.height = h;
    ctx = c.getContext('2d', { willReadFrequently: true, colorSpace: 'srgb' });
  }
  if (!ctx) throw new ImageError(`${name}: this browser gives no 2D canvas to read the pixels from`);
  ctx.drawImage(src, 0, 0);
  const img = ctx.getImageData(0, 0, w, h, { colorSpace: 'srgb' });
  return { data: rgbaToRgb(img.data, w, h), width: w, height: h };
}

/**
 * Any supported image input -> RGB uint8. Blobs/Files are decoded by the browser.
 * @param {*} image
 * @param {string} [name] how errors name the input
 * @returns {Promise<RGBImage>}
 */
export async function toRGB(image, name = 'image') {
  if (image == null) throw new ImageError(`${name}: no image given`);
  if (typeof Blob !== 'undefined' && image instanceof Blob) {
    if (image.size === 0) throw new ImageError(`${name}: file is empty (0 bytes)`);
    let bmp;
    try {
      bmp = await createImageBitmap(image, { colorSpaceConversion: 'none', premultiplyAlpha: 'none', imageOrientation: 'from-image' });
    } catch (e) {
      throw new ImageError(`${name}: the browser cannot decode this file as an image (${e && e.message ? e.message : e})`);
    }
    try {
      return drawToRgb(bmp, name);
    } finally {
      bmp.close();
    }
  }
  if (typeof ImageData !== 'undefined' && image instanceof ImageData) {
    checkSize(image.width, image.height, name);
    return { data: rgbaToRgb(image.data, image.width, image.height), width: image.width, height: image.height };
  }
  if (isDrawable(image)) return drawToRgb(image, name);
  if (typeof image === 'object' && 'data' in image && 'width' in image && 'height' in image) {
    const { width: w, height: h } = image;
    if (!Number.isInteger(w) || !Number.isInteger(h)) throw new ImageError(`${name}: width and height must be integers, got ${w}x${h}`);
    checkSize(w, h, name);
    const data = image.data;
    if (!(data instanceof Uint8Array || data instanceof Uint8ClampedArray)) {
      throw new ImageError(`${name}: raw pixels must be a Uint8Array (8-bit samples), got ${Object.prototype.toString.call(data)}`);
    }
    const c = image.channels ?? data.length / (w * h);
    if (![1, 3, 4].includes(c) || data.length !== w * h * c) {
      throw new ImageError(`${name}: ${data.length} bytes do not make a ${w}x${h} image of 1, 3 or 4 channels`);
    }
    if (c === 3) return { data: new Uint8Array(data), width: w, height: h };
    if (c === 4) return { data: rgbaToRgb(data, w, h), width: w, height: h };
    const out = new Uint8Array(w * h * 3);
    for (let i = 0; i < w * h; i++) out[3 * i] = out[3 * i + 1] = out[3 * i + 2] = data[i];
    return { data: out, width: w, height: h };
  }
  throw new ImageError(`${name}: unsupported image input (${Object.prototype.toString.call(image)}); give an ImageBitmap, `
    + 'canvas, <img>, <video>, VideoFrame, ImageData, a Blob/File, or {data: Uint8Array, width, height} RGB');
}

/** Contract: k = ceil(max(H, W) / 2048) when max(H, W) > 2048, else 1. */
export function downscaleFactor(height, width) {
  const m = Math.max(height, width);
  return m <= MAX_SIDE ? 1 : Math.ceil(m / MAX_SIDE);
}

/** Integer k x k block mean with round-half-up, remainder rows/cols dropped (contract, "Huge images"). */
export function downscale(img, k) {
  if (k === 1) return img;
  const w = Math.floor(img.width / k);
  const h = Math.floor(img.height / k);
  if (w === 0 || h === 0) throw new ImageError(`image ${img.width}x${img.height} too thin to downscale by ${k}`);
  const out = new Uint8Array(w * h * 3);
  const kk = k * k;
  const half = Math.floor(kk / 2);
  const acc = new Uint32Array(w * 3);
  const src = img.data;
  const stride = img.width * 3;
  for (let r = 0; r < h; r++) {
    acc.fill(0);
    for (let i = 0; i < k; i++) {
      const row = (r * k + i) * stride;
      for (let x = 0; x < w; x++) {
        for (let j = 0; j < k; j++) {
          const p = row + (x * k + j) * 3;
          acc[3 * x] += src[p];
          acc[3 * x + 1] += src[p + 1];
          acc[3 * x + 2] += src[p + 2];
        }
      }
    }
    const o = r * w * 3;
    for (let q = 0; q < w * 3; q++) out[o + q] = Math.floor((acc[q] + half) / kk);
  }
  return { data: out, width: w, height: h };
}

/** The graph input for an RGB image and the factor k to map image-space outputs back. */
export function prepare(img) {
  const k = downscaleFactor(img.height, img.width);
  return [downscale(img, k), k];
}
