"""Overlay: the photo with each predicted skull projected through its fitted weak-perspective pose.

Filled mode paints triangles far-to-near (painter's algorithm on the projected depth; MediaPipe z is
smaller nearer the camera) with Lambert-like shading from the projected normal, then blends the skull
layer over the photo. Wireframe mode draws the triangle edges. Landmarks can be drawn as dots.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Sequence, Union

import cv2
import numpy as np

from .face import Face
from .mesh import PART_COLOURS


def render_overlay(image_rgb: np.ndarray, faces: Sequence[Face], mode: str = "fill", alpha: float = 0.65,
                   draw_landmarks: bool = True, draw_boxes: bool = True) -> np.ndarray:
    """Return a new uint8 RGB image (same size as ``image_rgb``) with the skulls drawn on it."""
    if mode not in ("fill", "wireframe"):
        raise ValueError(f"overlay mode must be 'fill' or 'wireframe', got {mode!r}")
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
        labels = face.skull.face_parts()
        names = face.skull.part_names
        layer = out.copy()
        if mode == "fill":
            mask = np.zeros((h, w), np.uint8)   # the skull's silhouette
            pts = p[tri]  # [F, 3, 3]
            order = np.argsort(-pts[:, :, 2].mean(axis=1), kind="stable")  # far first
            e1, e2 = pts[:, 1] - pts[:, 0], pts[:, 2] - pts[:, 0]
            n = np.cross(e1, e2)
            shade = np.abs(n[:, 2]) / np.maximum(np.linalg.norm(n, axis=1), 1e-9)
            shade = 0.2 + 0.8 * shade ** 1.5  # headlight; the power darkens grazing faces so the form reads
            xy = np.round(pts[:, :, :2] * 16).astype(np.int32)  # 4 fractional bits for sub-pixel accuracy
            colours = np.array([PART_COLOURS.get(names[l] if l < len(names) else "", (0.9, 0.9, 0.9))
                                for l in range(max(len(names), int(labels.max(initial=0)) + 1))])
            for i in order:
                c = colours[labels[i]] * shade[i] * 255.0
                cv2.fillConvexPoly(layer, xy[i], (float(c[2]), float(c[1]), float(c[0])), lineType=cv2.LINE_AA, shift=4)
                # triangle by triangle: one fillPoly over all of them fills even-odd, so overlapping
                # triangles would cancel and the silhouette get holes (and outlines inside the skull)
                cv2.fillConvexPoly(mask, xy[i], 255, lineType=cv2.LINE_8, shift=4)
        else:
            xy = np.round(p[:, :2] * 16).astype(np.int32)
            edges = np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]])
            edges = np.unique(np.sort(edges, axis=1), axis=0)
            polys = [xy[e] for e in edges]
            cv2.polylines(layer, polys, False, (220, 230, 240), 1, cv2.LINE_AA, shift=4)
        out = cv2.addWeighted(layer, alpha, out, 1.0 - alpha, 0.0)
        if mode == "fill":
            # a dark silhouette line keeps the skull legible over skin of a similar colour
            contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
            cv2.drawContours(out, contours, -1, (60, 50, 40), thick, cv2.LINE_AA)
        if draw_landmarks and face.landmarks is not None:
            for x, y in np.round(face.landmarks[:, :2] * 4).astype(np.int32):
                cv2.circle(out, (int(x), int(y)), 4 * thick, (60, 200, 60), -1, cv2.LINE_AA, shift=2)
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
    p.write_bytes(buf.tobytes())
    return p
