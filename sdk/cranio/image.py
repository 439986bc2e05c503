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
from pathlib import Path
from typing import Tuple, Union

import cv2
import numpy as np

from .errors import ImageError

#: above this longest side the integer block downscale of the contract applies
MAX_SIDE = 2048
#: refuse to decode more pixels than this (a decompression bomb would otherwise exhaust memory)
MAX_PIXELS = 1 << 28  # 268 Mpx, e.g. 16384 x 16384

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
    p = Path(path)
    if not p.exists():
        raise ImageError(f"{p}: file not found")
    if p.is_dir():
        raise ImageError(f"{p}: is a directory, not an image file")
    try:
        data = p.read_bytes()  # np.fromfile/imdecode also copes with non-ASCII paths, unlike cv2.imread on Windows
    except OSError as e:
        raise ImageError(f"{p}: cannot read file ({e.strerror or e})") from None
    return decode_bytes(data, str(p))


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
    buf = np.frombuffer(data, dtype=np.uint8)
    try:
        img = cv2.imdecode(buf, _DECODE_FLAGS)
    except cv2.error as e:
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
