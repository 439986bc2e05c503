"""Images in: file paths, encoded bytes or numpy arrays, converted to the contract's ``uint8 [H, W, 3]`` RGB.

Conversion rules (docs/contract.md, "Images"), integer-exact so the C++ runtime produces the same bytes:
gray -> replicate, RGBA/BGRA -> drop alpha (no blending), 16-bit -> ``v >> 8``. EXIF orientation is
honoured for files and bytes. Float arrays are refused: their scale (0..1 or 0..255) is ambiguous, and
a silent guess would change the numbers; convert explicitly, e.g.
``(np.clip(a, 0, 1) * 255 + 0.5).astype(np.uint8)``.
"""
from __future__ import annotations

import math
import os
import struct
from typing import Optional, Tuple, Union

import numpy as np

from .errors import ImageError
from .fsio import MAX_INPUT_BYTES, read_regular_file

#: above this longest side the integer block downscale of the contract applies
MAX_SIDE = 2048
#: refuse to decode more pixels than this (a decompression bomb would otherwise exhaust memory)
MAX_PIXELS = 1 << 28  # 268 Mpx, e.g. 16384 x 16384

# OpenCV's own header-time limit, as a second line behind header_size() for formats it does not parse
# (Radiance HDR, PAM, ...). OpenCV reads it once; it takes effect when cranio is imported before cv2
# (as in the CLI), otherwise OpenCV's default of 2^30 pixels applies to those formats.
os.environ.setdefault("OPENCV_IO_MAX_IMAGE_PIXELS", str(MAX_PIXELS))
import cv2  # noqa: E402

ImageInput = Union[str, os.PathLike, bytes, bytearray, memoryview, np.ndarray]

# ANYCOLOR|ANYDEPTH keeps 16-bit samples and gray as decoded (we convert them ourselves by the contract's
# rules), drops alpha without blending, and -- unlike IMREAD_UNCHANGED -- applies EXIF orientation.
_DECODE_FLAGS = cv2.IMREAD_ANYCOLOR | cv2.IMREAD_ANYDEPTH


def load_image(src: ImageInput, name: str = "") -> np.ndarray:
    """Return a C-contiguous ``uint8 [H, W, 3]`` RGB array from a path, encoded bytes or an array.

    Arrays are taken as RGB (or RGBA / gray); file and byte inputs are decoded with OpenCV.
    Raises :class:`cranio.ImageError` with the reason when the input cannot be used.
    """
    if isinstance(src, np.ndarray):
        return from_array(src, name or "array")
    if isinstance(src, (bytes, bytearray, memoryview)):
        return decode_bytes(bytes(src), name or "<bytes>")
    if isinstance(src, (str, os.PathLike)):
        return read_file(src)
    raise ImageError(f"unsupported image input of type {type(src).__name__}: give a file path, encoded bytes "
                     "or an HxWx3 uint8 RGB numpy array")


def read_file(path: Union[str, os.PathLike]) -> np.ndarray:
    # Regular files only, at most MAX_INPUT_BYTES (a FIFO or /dev/zero is refused before any read);
    # decoding from memory also copes with non-ASCII paths, unlike cv2.imread on Windows.
    from .fsio import display
    data = read_regular_file(path, MAX_INPUT_BYTES, ImageError)
    return decode_bytes(data, display(path))


def header_size(data: bytes) -> Optional[Tuple[int, int]]:
    """(width, height) from the header of a PNG, JPEG, BMP, WebP, TIFF, PNM, JPEG 2000, GIF or Sun raster
    file, without decoding; None when the format is not one of these or the header cannot be parsed
    (OpenCV then decides, under OPENCV_IO_MAX_IMAGE_PIXELS when cranio was imported before cv2)."""
    try:
        if data[:8] == b"\x89PNG\r\n\x1a\n" and data[12:16] == b"IHDR":
            return struct.unpack(">II", data[16:24])
        if data[:2] == b"\xff\xd8":
            return _jpeg_size(data)
        if data[:2] == b"BM" and len(data) >= 26:
            w, h = struct.unpack("<ii", data[18:26]) if struct.unpack("<I", data[14:18])[0] >= 40 \
                else struct.unpack("<HH", data[18:22])
            return abs(w), abs(h)
        if data[:4] == b"RIFF" and data[8:12] == b"WEBP":
            kind = data[12:16]
            if kind == b"VP8X":
                return 1 + int.from_bytes(data[24:27], "little"), 1 + int.from_bytes(data[27:30], "little")
            if kind == b"VP8L":
                b = int.from_bytes(data[21:25], "little")
                return 1 + (b & 0x3FFF), 1 + ((b >> 14) & 0x3FFF)
            if kind == b"VP8 ":
                w, h = struct.unpack("<HH", data[26:30])
                return w & 0x3FFF, h & 0x3FFF
            return None
        if data[:4] in (b"II*\x00", b"MM\x00*"):
            return _tiff_size(data)
        if data[:1] == b"P" and data[1:2] in b"123456" and len(data) > 2:
            return _pnm_size(data)
        if data[:6] in (b"GIF87a", b"GIF89a"):
            return struct.unpack("<HH", data[6:10])
        if data[:4] == b"\x59\xa6\x6a\x95":  # Sun raster
            return struct.unpack(">II", data[4:12])
        if data[4:8] == b"jP  " or data[:4] == b"\xff\x4f\xff\x51":
            i = data.find(b"ihdr")
            if i >= 0:
                h, w = struct.unpack(">II", data[i + 4:i + 12])
                return w, h
            if data[:4] == b"\xff\x4f\xff\x51":  # raw codestream: SIZ marker segment
                xs, ys, xo, yo = struct.unpack(">IIII", data[8:24])
                return xs - xo, ys - yo
    except struct.error:
        return None
    return None


def _jpeg_size(data: bytes) -> Optional[Tuple[int, int]]:
    i, n = 2, len(data)
    while i + 4 <= n:
        if data[i] != 0xFF:
            return None
        m = data[i + 1]
        if m == 0xFF:  # fill byte
            i += 1
            continue
        if m in (0x01, 0xD8) or 0xD0 <= m <= 0xD7:
            i += 2
            continue
        seg = struct.unpack(">H", data[i + 2:i + 4])[0]
        if 0xC0 <= m <= 0xCF and m not in (0xC4, 0xC8, 0xCC):  # start of frame
            h, w = struct.unpack(">HH", data[i + 5:i + 9])
            return w, h
        if m == 0xDA or seg < 2:
            return None
        i += 2 + seg
    return None


def _tiff_size(data: bytes) -> Optional[Tuple[int, int]]:
    e = "<" if data[:2] == b"II" else ">"
    off = struct.unpack(e + "I", data[4:8])[0]
    count = struct.unpack(e + "H", data[off:off + 2])[0]
    dims = {}
    for k in range(min(count, 4096)):
        tag, typ, _, val = struct.unpack(e + "HHI4s", data[off + 2 + 12 * k:off + 14 + 12 * k])
        if tag in (256, 257):
            dims[tag] = struct.unpack(e + "H", val[:2])[0] if typ == 3 else struct.unpack(e + "I", val)[0]
    return (dims[256], dims[257]) if len(dims) == 2 else None


def _pnm_size(data: bytes) -> Optional[Tuple[int, int]]:
    tokens, i, head = [], 2, data[:1024]
    while len(tokens) < 2 and i < len(head):
        c = head[i:i + 1]
        if c == b"#":
            j = head.find(b"\n", i)
            i = len(head) if j < 0 else j + 1
        elif c.isspace():
            i += 1
        else:
            j = i
            while j < len(head) and head[j:j + 1].isdigit():
                j += 1
            if j == i:
                return None
            tokens.append(int(head[i:j]))
            i = j
    return (tokens[0], tokens[1]) if len(tokens) == 2 else None


def _jpeg_truncated(data: bytes) -> bool:
    # Some libjpeg builds return a grey-filled partial image for a cut-off JPEG with only a warning.
    # A complete JPEG has an EOI marker after its last start-of-scan (entropy data byte-stuffs 0xFF,
    # so neither marker can occur inside it); a thumbnail's EOI in APP1 comes before the main scan.
    sos = data.rfind(b"\xff\xda")
    return sos < 0 or data.find(b"\xff\xd9", sos + 2) < 0


def decode_bytes(data: bytes, name: str = "<bytes>") -> np.ndarray:
    if len(data) == 0:
        raise ImageError(f"{name}: file is empty (0 bytes)")
    is_jpeg = data[:3] == b"\xff\xd8\xff"
    if is_jpeg and _jpeg_truncated(data):
        raise ImageError(f"{name}: truncated JPEG (no end-of-image marker after the last scan)")
    size = header_size(data)
    if size is not None and size[0] * size[1] > MAX_PIXELS:  # refuse before a single pixel is decoded
        raise ImageError(f"{name}: {size[0]}x{size[1]} is more than {MAX_PIXELS} pixels")
    buf = np.frombuffer(data, dtype=np.uint8)
    try:
        img = cv2.imdecode(buf, _DECODE_FLAGS)
    except cv2.error as e:
        if "CV_IO_MAX_IMAGE_PIXELS" in str(e):  # OpenCV's own header check (formats header_size does not read)
            raise ImageError(f"{name}: image is more than {MAX_PIXELS} pixels (refused from its header)") from None
        raise ImageError(f"{name}: cannot decode image ({str(e).strip().splitlines()[-1]})") from None
    if img is None or img.size == 0:
        head = data[:8]
        known = (head.startswith(b"\x89PNG") or is_jpeg or head[:4] in (b"RIFF", b"II*\x00", b"MM\x00*")
                 or head[:2] == b"BM")
        why = "truncated or corrupt image data" if known else "not an image file (format not recognised)"
        raise ImageError(f"{name}: {why}")
    # OpenCV hands out BGR(A) order; the contract's rules are applied on the decoded samples.
    if img.ndim == 3 and img.shape[2] >= 3:
        img = img[:, :, 2::-1]
    return _to_rgb8(img, name)


def from_array(a: np.ndarray, name: str = "array") -> np.ndarray:
    """Check and convert a caller's array: HxW gray, HxWx1, HxWx3 RGB or HxWx4 RGBA; uint8 or uint16."""
    if not isinstance(a, np.ndarray):
        raise ImageError(f"{name}: expected a numpy array, got {type(a).__name__}")
    if a.dtype.kind == "f":
        nan = " and contains NaN/inf values" if not np.isfinite(a).all() else ""
        raise ImageError(f"{name}: float arrays are not accepted (dtype {a.dtype}{nan}); the scale is ambiguous. "
                         "Convert explicitly to uint8 RGB, e.g. (np.clip(a, 0, 1) * 255 + 0.5).astype(np.uint8)")
    if a.dtype not in (np.uint8, np.uint16):
        raise ImageError(f"{name}: dtype {a.dtype} not supported; expected uint8 (or uint16) RGB")
    if a.ndim == 3 and a.shape[0] in (1, 3, 4) and a.shape[2] not in (1, 3, 4):
        raise ImageError(f"{name}: shape {list(a.shape)} looks channels-first (CHW); expected HxWx3 (HWC) RGB")
    if a.ndim not in (2, 3) or (a.ndim == 3 and a.shape[2] not in (1, 3, 4)):
        raise ImageError(f"{name}: shape {list(a.shape)} not supported; expected HxWx3 RGB "
                         "(or HxW gray, HxWx4 RGBA)")
    return _to_rgb8(a, name)


def _to_rgb8(img: np.ndarray, name: str) -> np.ndarray:
    if img.ndim < 2 or img.shape[0] == 0 or img.shape[1] == 0:
        raise ImageError(f"{name}: image has no pixels (shape {list(img.shape)})")
    if img.shape[0] * img.shape[1] > MAX_PIXELS:
        raise ImageError(f"{name}: {img.shape[1]}x{img.shape[0]} is more than {MAX_PIXELS} pixels")
    if img.dtype == np.uint16:
        img = (img >> 8).astype(np.uint8)  # contract: 16-bit -> v >> 8
    elif img.dtype != np.uint8:
        raise ImageError(f"{name}: decoded sample type {img.dtype} not supported (8- or 16-bit images only)")
    if img.ndim == 2:
        img = img[:, :, None]
    c = img.shape[2]
    if c == 1:
        img = np.repeat(img, 3, axis=2)  # gray -> replicate
    elif c == 4:
        img = img[:, :, :3]  # RGBA -> drop alpha, no blending
    elif c != 3:
        raise ImageError(f"{name}: {c} channels not supported")
    return np.ascontiguousarray(img)


def downscale_factor(height: int, width: int) -> int:
    """Contract: k = ceil(max(H, W) / 2048) when max(H, W) > 2048, else 1."""
    m = max(height, width)
    return 1 if m <= MAX_SIDE else int(math.ceil(m / MAX_SIDE))


def downscale(img: np.ndarray, k: int) -> np.ndarray:
    """Integer k x k block mean with round-half-up, remainder rows/cols dropped (contract, "Huge images")."""
    if k == 1:
        return img
    h, w = img.shape[0] // k, img.shape[1] // k
    if h == 0 or w == 0:
        raise ImageError(f"image {img.shape[1]}x{img.shape[0]} too thin to downscale by {k}")
    if k == 2 or k % 2 == 1:
        # OpenCV's integer-factor area resize is the same block mean: for k = 2 it rounds (sum + 2) >> 2,
        # for odd k the mean is never a tie, so its round-to-nearest equals round-half-up (bit-exact, tested
        # against the block-sum rule in tests/test_runtime_image.py). 15x faster at 4000x3000. Even
        # k >= 4 has ties that OpenCV rounds to even, so those stay on the numpy path.
        return cv2.resize(img[:h * k, :w * k], (w, h), interpolation=cv2.INTER_AREA)
    return _downscale_numpy(img, k)


def _downscale_numpy(img: np.ndarray, k: int) -> np.ndarray:
    h, w = img.shape[0] // k, img.shape[1] // k
    out = np.empty((h, w, 3), np.uint8)
    kk = k * k
    acc_t = np.uint16 if kk * 255 <= 0xFFFF else np.uint32
    # Row strips keep the accumulator small (memory stays bounded for huge inputs); the k x k block sum is
    # k strided row adds then k strided column adds, which numpy vectorises well.
    step = max(1, (1 << 21) // max(1, w))
    for r0 in range(0, h, step):
        r1 = min(h, r0 + step)
        src = img[r0 * k:r1 * k]
        rows = src[0::k][: r1 - r0].astype(acc_t)
        for i in range(1, k):
            rows += src[i::k][: r1 - r0]
        s = rows[:, 0::k][:, :w].copy()
        for j in range(1, k):
            s += rows[:, j::k][:, :w]
        out[r0:r1] = (s.astype(np.uint32) + kk // 2) // kk
    return out


def prepare(img: np.ndarray) -> Tuple[np.ndarray, int]:
    """The graph input for an RGB image and the factor k to map image-space outputs back."""
    k = downscale_factor(img.shape[0], img.shape[1])
    return downscale(img, k), k
