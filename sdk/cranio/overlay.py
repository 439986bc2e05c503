"""Overlay: the photo with each predicted skull projected through its fitted weak-perspective pose.

Filled mode (the default) is a z-buffer at the pixel centres (the nearest triangle wins; MediaPipe z is
smaller nearer the camera; on equal depth the lower triangle index), each triangle Lambert-shaded flat
by a light from above-left of the camera and tinted by its part, blended semi-transparently over the
photo, with a dark silhouette line. Wireframe mode draws the triangle edges. Landmarks can be drawn as
dots. :func:`render_view` draws the skull alone from a standard view (front, side).

The C++ CLI (cpp_runtime/tools/overlay.cc) makes the same float64 operations in the same order and the
same integer blending, so the two runtimes' pictures are equal pixel for pixel.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Optional, Sequence, Union

import cv2
import numpy as np

from .face import Face, rotation_matrix
from .fsio import write_file
from .mesh import PART_COLOURS, Mesh

#: light direction (towards the light) in the camera frame: above-left of the camera (u right, v down, z away)
_LIGHT = (-0.3, -0.45, -1.0)
_AMBIENT, _DIFFUSE = 0.3, 0.7
#: silhouette line colour (RGB)
_OUTLINE = (40, 50, 60)
#: landmark dots: radius in quarter pixels per line thickness, and opacity out of 255 -- small and
#: half-transparent, so the bone stays visible under the 468 dots of a face
_LANDMARK_RADIUS, _LANDMARK_ALPHA = 3, 128
#: uncertainty mode: a triangle's mean per-vertex SD (mm) from _SD_RAMP_MM[0] (blue) via yellow to [1] (red)
_SD_RAMP_MM = (1.0, 3.0)
_SD_COLOURS = ((0.23, 0.42, 0.85), (0.98, 0.85, 0.30), (0.86, 0.18, 0.15))
VIEWS = ("front", "side")


def rasterize(points: np.ndarray, tri: np.ndarray, height: int, width: int, window=None) -> np.ndarray:
    """Index of the nearest triangle at each pixel centre, int32 [height, width] (-1: none); with ``window``
    = (x0, y0, x1, y1) (inclusive pixel bounds inside the image) only that part, [y1 - y0 + 1, x1 - x0 + 1].

    ``points``: float32 [V, 3] (u, v px, z depth, smaller = nearer); ``tri``: [F, 3] vertex indices.
    A pixel (x, y) is covered when its centre (x + 0.5, y + 0.5) has all three barycentric weights
    >= 0; of the covering triangles the one with the smallest interpolated depth wins, the lower index
    on a tie -- what a sequential z-buffer with a strict ``<`` test gives (overlay.cc does that).
    """
    p = np.asarray(points, np.float32).astype(np.float64)
    t = np.asarray(tri, np.int64).reshape(-1, 3)
    wx0, wy0, wx1, wy1 = window if window is not None else (0, 0, width - 1, height - 1)
    height, width = max(0, wy1 - wy0 + 1), max(0, wx1 - wx0 + 1)  # from here on: the window's size
    ids = np.full(height * width, -1, np.int32)
    if len(t) == 0 or height == 0 or width == 0:
        return ids.reshape(height, width)
    a, b, c = p[t[:, 0]], p[t[:, 1]], p[t[:, 2]]
    area = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    lo = np.minimum(np.minimum(a, b), c)
    hi = np.maximum(np.maximum(a, b), c)
    with np.errstate(invalid="ignore"):
        ok = np.isfinite(a).all(1) & np.isfinite(b).all(1) & np.isfinite(c).all(1) & (area != 0.0)
        x0 = np.maximum(np.ceil(lo[:, 0] - 0.5), float(wx0))
        x1 = np.minimum(np.floor(hi[:, 0] - 0.5), float(wx1))
        y0 = np.maximum(np.ceil(lo[:, 1] - 0.5), float(wy0))
        y1 = np.minimum(np.floor(hi[:, 1] - 0.5), float(wy1))
        ok &= (x0 <= x1) & (y0 <= y1)
    sel = np.nonzero(ok)[0]
    if len(sel) == 0:
        return ids.reshape(height, width)
    x0i, y0i = x0[sel].astype(np.int64), y0[sel].astype(np.int64)
    bw, bh = x1[sel].astype(np.int64) - x0i + 1, y1[sel].astype(np.int64) - y0i + 1
    pix_l, z_l, f_l = [], [], []
    # triangles grouped by bounding-box size, so each group's pixels are one [n, bh, bw] array
    keys = bh * (width + 1) + bw
    order = np.argsort(keys, kind="stable")
    bounds = np.flatnonzero(np.diff(keys[order])) + 1
    for grp in np.split(order, bounds):
        gh, gw = int(bh[grp[0]]), int(bw[grp[0]])
        f = sel[grp]
        X = x0i[grp][:, None, None] + np.arange(gw)[None, None, :]
        Y = y0i[grp][:, None, None] + np.arange(gh)[None, :, None]
        px, py = X + 0.5, Y + 0.5
        A, B, C = (v[f][:, :, None, None] for v in (a, b, c))  # [n, 3, 1, 1]
        ar = area[f][:, None, None]
        w0 = ((C[:, 0] - B[:, 0]) * (py - B[:, 1]) - (C[:, 1] - B[:, 1]) * (px - B[:, 0])) / ar
        w1 = ((A[:, 0] - C[:, 0]) * (py - C[:, 1]) - (A[:, 1] - C[:, 1]) * (px - C[:, 0])) / ar
        w2 = ((B[:, 0] - A[:, 0]) * (py - A[:, 1]) - (B[:, 1] - A[:, 1]) * (px - A[:, 0])) / ar
        inside = (w0 >= 0.0) & (w1 >= 0.0) & (w2 >= 0.0)
        z = w0 * A[:, 2] + w1 * B[:, 2] + w2 * C[:, 2]
        n, yy, xx = np.nonzero(inside)
        pix_l.append((Y[n, yy, 0] - wy0) * width + (X[n, 0, xx] - wx0))
        z_l.append(z[n, yy, xx])
        f_l.append(f[n])
    pix, z, f = np.concatenate(pix_l), np.concatenate(z_l), np.concatenate(f_l)
    if len(pix) == 0:
        return ids.reshape(height, width)
    o = np.lexsort((f, z, pix))  # by pixel, then depth, then triangle index
    first = np.ones(len(o), bool)
    first[1:] = pix[o][1:] != pix[o][:-1]
    ids[pix[o][first]] = f[o][first].astype(np.int32)
    return ids.reshape(height, width)


def _sd_colours(sd: np.ndarray, t: np.ndarray) -> np.ndarray:
    """float64 [F, 3] base colour per triangle from the mean SD of its vertices (uncertainty mode)."""
    s = np.asarray(sd, np.float32).astype(np.float64)
    m = ((s[t[:, 0]] + s[t[:, 1]]) + s[t[:, 2]]) / 3.0
    u = np.minimum(np.maximum((m - _SD_RAMP_MM[0]) / (_SD_RAMP_MM[1] - _SD_RAMP_MM[0]), 0.0), 1.0) * 2.0
    c0, c1, c2 = (np.array(c, np.float64) for c in _SD_COLOURS)
    low = c0[None] + u[:, None] * (c1 - c0)[None]
    high = c1[None] + (u[:, None] - 1.0) * (c2 - c1)[None]
    return np.where(u[:, None] <= 1.0, low, high)


def _shaded_colours(points: np.ndarray, tri: np.ndarray, labels: np.ndarray, names: Sequence[str],
                    sd: Optional[np.ndarray] = None) -> np.ndarray:
    """uint8 [F, 3] RGB per triangle: its part's colour (or, with ``sd``, its SD's ramp colour) times
    ambient + diffuse * |cos| to the light."""
    p = np.asarray(points, np.float32).astype(np.float64)
    t = np.asarray(tri, np.int64).reshape(-1, 3)
    a, b, c = p[t[:, 0]], p[t[:, 1]], p[t[:, 2]]
    e1, e2 = b - a, c - a
    n0 = e1[:, 1] * e2[:, 2] - e1[:, 2] * e2[:, 1]
    n1 = e1[:, 2] * e2[:, 0] - e1[:, 0] * e2[:, 2]
    n2 = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
    ln = np.sqrt((_LIGHT[0] * _LIGHT[0] + _LIGHT[1] * _LIGHT[1]) + _LIGHT[2] * _LIGHT[2])
    l0, l1, l2 = _LIGHT[0] / ln, _LIGHT[1] / ln, _LIGHT[2] / ln
    nl = (n0 * l0 + n1 * l1) + n2 * l2
    nn = np.sqrt((n0 * n0 + n1 * n1) + n2 * n2)
    with np.errstate(invalid="ignore", divide="ignore"):
        cos = np.where(nn > 0.0, np.abs(nl) / np.where(nn > 0.0, nn, 1.0), 0.0)  # both sides lit: winding-free
    shade = _AMBIENT + _DIFFUSE * cos
    table = np.array([PART_COLOURS.get(names[l] if l < len(names) else "", (0.9, 0.9, 0.9))
                      for l in range(max(len(names), int(labels.max(initial=0)) + 1))], np.float64)
    base = table[labels] if sd is None else _sd_colours(sd, t)
    col = np.floor(base * shade[:, None] * 255.0 + 0.5)
    return np.clip(col, 0, 255).astype(np.uint8)


def _outline(mask: np.ndarray, thick: int) -> np.ndarray:
    """Pixels of ``mask`` within ``thick`` 4-neighbour steps of its outside (the image border counts as outside)."""
    inner = mask.copy()
    for _ in range(thick):
        pad = np.pad(inner, 1, constant_values=False)
        inner = inner & pad[:-2, 1:-1] & pad[2:, 1:-1] & pad[1:-1, :-2] & pad[1:-1, 2:]
    return mask & ~inner


def _draw_skull(rgb: np.ndarray, points: np.ndarray, mesh: Mesh, alpha: float, thick: int,
                by_sd: bool = False) -> np.ndarray:
    """The z-buffered, shaded skull blended at ``alpha`` over ``rgb`` (uint8 [H, W, 3], RGB), outlined."""
    h, w = rgb.shape[:2]
    window = _window(points, h, w)
    if window is None:
        return rgb
    x0, y0, x1, y1 = window
    ids = rasterize(points, mesh.faces, h, w, window)
    mask = ids >= 0
    if not mask.any():
        return rgb
    colours = _shaded_colours(points, mesh.faces, mesh.face_parts().astype(np.int64), mesh.part_names,
                              mesh.sd_mm if by_sd else None)
    out = rgb.copy()
    sub = out[y0:y1 + 1, x0:x1 + 1]  # a view: buffers stay the size of the skull, not of the photo
    a = int(round(alpha * 255))
    layer = colours[ids[mask]].astype(np.int32)
    sub[mask] = ((a * layer + (255 - a) * sub[mask].astype(np.int32) + 127) // 255).astype(np.uint8)
    # the window holds every pixel the skull can cover, so its border is outside the skull like the image's
    sub[_outline(mask, thick)] = _OUTLINE
    return out


def _window(points: np.ndarray, h: int, w: int):
    """Inclusive pixel bounds (x0, y0, x1, y1) of the pixel centres inside the finite points' box, clipped
    to the image, or None when empty."""
    p = np.asarray(points, np.float32).astype(np.float64)
    p = p[np.isfinite(p).all(axis=1)]
    if len(p) == 0:
        return None
    x0 = max(np.ceil(p[:, 0].min() - 0.5), 0.0)
    x1 = min(np.floor(p[:, 0].max() - 0.5), float(w - 1))
    y0 = max(np.ceil(p[:, 1].min() - 0.5), 0.0)
    y1 = min(np.floor(p[:, 1].max() - 0.5), float(h - 1))
    if not (x0 <= x1 and y0 <= y1):
        return None
    return int(x0), int(y0), int(x1), int(y1)


def render_view(mesh: Mesh, view: str = "front", size: int = 512, background=(255, 255, 255)) -> np.ndarray:
    """The skull alone, orthographic, from the front (facing it) or the side (the subject's left), filling
    90 % of a ``size`` x ``size`` uint8 RGB image; shaded and outlined as in the overlay, opaque."""
    if view not in VIEWS:
        raise ValueError(f"view must be one of {VIEWS}, got {view!r}")
    if isinstance(size, bool) or not isinstance(size, int) or not 16 <= size <= 8192:
        raise ValueError(f"view size must be an integer in [16, 8192], got {size!r}")
    v = np.asarray(mesh.vertices, np.float32).astype(np.float64)
    # head frame: +x subject's left, +y up, +z anterior -> image u right, v down, depth away from the viewer
    if view == "front":
        u, vv, z = v[:, 0], -v[:, 1], -v[:, 2]
    else:
        u, vv, z = -v[:, 2], -v[:, 1], -v[:, 0]
    img = np.empty((size, size, 3), np.uint8)
    img[:] = background
    if len(v) == 0:
        return img
    umin, umax, vmin, vmax = u.min(), u.max(), vv.min(), vv.max()
    extent = max(umax - umin, vmax - vmin)
    scale = (0.9 * size) / extent if extent > 0 else 1.0
    half = 0.5 * size
    pts = np.stack([(u - 0.5 * (umin + umax)) * scale + half, (vv - 0.5 * (vmin + vmax)) * scale + half,
                    z * scale], axis=1).astype(np.float32)
    thick = max(1, int(round(size / 800)))
    return _draw_skull(img, pts, mesh, 1.0, thick)


def skull_in_head_frame(face: Face) -> Mesh:
    """The face's skull in the head frame (mm): ``face.skull`` for photos; for scans, whose skull lies in the
    scan's frame (``p = scale * R @ X + translation``), ``X = R^T (p - translation) / scale``, so the standard
    views of :func:`render_view` face the skull whatever the scan's axes. Column by column in float64 (no
    matrix product, whose summation order depends on the BLAS), as overlay.cc SkullInHeadFrame."""
    if face.skull_frame == "head":
        return face.skull
    fp = face.face_params
    r = rotation_matrix(np.asarray(fp["rotation"], np.float32))
    t = np.asarray(fp["translation"], np.float32).astype(np.float64).reshape(3)
    s = float(np.asarray(fp["scale"], np.float32).reshape(-1)[0])
    d = np.asarray(face.skull.vertices, np.float32).astype(np.float64) - t
    head = np.stack([((d[:, 0] * r[0, j] + d[:, 1] * r[1, j]) + d[:, 2] * r[2, j]) / s for j in range(3)], axis=1)
    return Mesh(head.astype(np.float32), face.skull.faces, face.skull.parts, face.skull.part_names)


def render_overlay(image_rgb: np.ndarray, faces: Sequence[Face], mode: str = "fill", alpha: float = 0.65,
                   draw_landmarks: bool = True, draw_boxes: bool = True) -> np.ndarray:
    """Return a new uint8 RGB image (same size as ``image_rgb``) with the skulls drawn on it."""
    if mode not in ("fill", "wireframe", "uncertainty"):
        raise ValueError(f"overlay mode must be 'fill', 'wireframe' or 'uncertainty', got {mode!r}")
    if not 0.0 <= alpha <= 1.0:
        raise ValueError(f"overlay alpha must be in [0, 1], got {alpha!r}")
    base = np.ascontiguousarray(image_rgb[:, :, ::-1])  # work in BGR for OpenCV drawing
    out = base.copy()
    h, w = base.shape[:2]
    thick = max(1, int(round(max(h, w) / 800)))
    for face in faces:
        if face.pose is None:
            continue
        p = face.skull_in_image()
        tri = face.skull.faces.astype(np.int64)
        if mode != "wireframe":  # uncertainty: filled, coloured by the SD (part colours where a skull has none)
            # in RGB (the rasteriser's order), back to BGR for OpenCV's landmark and box drawing
            out = np.ascontiguousarray(_draw_skull(out[:, :, ::-1], p, face.skull, alpha, thick,
                                                   mode == "uncertainty")[:, :, ::-1])
        else:
            layer = out.copy()
            xy = np.round(p[:, :2] * 16).astype(np.int32)
            edges = np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]])
            edges = np.unique(np.sort(edges, axis=1), axis=0)
            polys = [xy[e] for e in edges]
            cv2.polylines(layer, polys, False, (220, 230, 240), 1, cv2.LINE_AA, shift=4)
            out = cv2.addWeighted(layer, alpha, out, 1.0 - alpha, 0.0)
        if draw_landmarks and face.landmarks is not None:
            layer = out.copy()
            for x, y in np.round(face.landmarks[:, :2] * 4).astype(np.int32):
                cv2.circle(layer, (int(x), int(y)), _LANDMARK_RADIUS * thick, (60, 200, 60), -1, cv2.LINE_AA, shift=2)
            m = (layer != out).any(axis=2)  # integer blend (as the skull's), elsewhere it is the identity
            out[m] = ((_LANDMARK_ALPHA * layer[m].astype(np.int32) + (255 - _LANDMARK_ALPHA) * out[m].astype(np.int32)
                       + 127) // 255).astype(np.uint8)
        if draw_boxes and face.box is not None:
            b = np.round(face.box * 4).astype(np.int32)
            cv2.rectangle(out, (int(b[0]), int(b[1])), (int(b[2]), int(b[3])), (40, 160, 255), thick, cv2.LINE_AA,
                          shift=2)
    return np.ascontiguousarray(out[:, :, ::-1])


def save_overlay(path: Union[str, os.PathLike], image_rgb: np.ndarray, faces: Sequence[Face], **kw) -> Path:
    """Render and write a PNG."""
    img = render_overlay(image_rgb, faces, **kw)
    ok, buf = cv2.imencode(".png", img[:, :, ::-1])
    if not ok:
        raise OSError(f"{path}: PNG encoding failed")
    p = Path(path)
    write_file(p, buf.tobytes())      # exclusive no-follow temporary + rename, as every cranio output
    return p
