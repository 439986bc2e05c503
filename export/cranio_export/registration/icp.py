"""Rigid / similarity ICP of a source mesh onto a target surface (any topology, any placement).

Correspondences are exact closest points on the target's triangles (``cranio.scan_fit.ScanSurface``,
shared with the runtime scan fit); each step solves weighted Umeyama (rotation, translation, and
optionally one scale) on the pairs kept by trimming. Without an initial pose the global search of
``cranio.scan_fit.initial_alignment`` is used (PCA frames x 24 axis permutations + spread rotations,
each scored by a short trimmed ICP), so the result does not depend on how the target was placed.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cranio.scan_fit import ScanSurface, _principal_frame, initial_alignment, similarity_procrustes


@dataclass
class RigidResult:
    rotation: np.ndarray        # [3,3] source -> target
    translation: np.ndarray     # [3]
    scale: float
    rms: float                  # RMS closest-point distance of the kept pairs (target units)
    mean_distance: float        # mean distance of all source vertices to the target surface
    iterations: int

    def apply(self, points: np.ndarray) -> np.ndarray:
        return self.scale * np.asarray(points, np.float64) @ self.rotation.T + self.translation

    def inverse_apply(self, points: np.ndarray) -> np.ndarray:
        return ((np.asarray(points, np.float64) - self.translation) @ self.rotation) / self.scale


def _check_mesh(v, f, what):
    v = np.asarray(v, np.float64)
    if v.ndim != 2 or v.shape[1] != 3 or len(v) < 4:
        raise ValueError(f"{what} vertices must be [N>=4,3], got {v.shape}")
    if not np.isfinite(v).all():
        raise ValueError(f"{what} vertices contain NaN or inf")
    if f is not None:
        f = np.asarray(f)
        if f.ndim != 2 or f.shape[1] != 3 or not np.issubdtype(f.dtype, np.integer) \
                or f.min() < 0 or f.max() >= len(v):
            raise ValueError(f"{what} faces must be integer [F,3] indices into its {len(v)} vertices")
    return v, f


def rigid_icp(source_vertices, target_vertices, target_faces=None, *, source_faces=None,
              init: tuple[np.ndarray, np.ndarray] | None = None, with_scale: bool = False,
              iterations: int = 100, keep: float = 0.9, tol: float = 1e-5, seed: int = 0,
              target_surface: ScanSurface | None = None) -> RigidResult:
    """Align source onto target: minimise trimmed sum |s R x + t - closest_target(x)|^2."""
    src, source_faces = _check_mesh(source_vertices, source_faces, "source")
    tgt, target_faces = _check_mesh(target_vertices, target_faces, "target")
    if not 0.3 <= keep <= 1.0:
        raise ValueError(f"keep (trimmed fraction) must be in [0.3, 1], got {keep}")
    surf = target_surface or ScanSurface(tgt, target_faces)
    if init is None:
        rng = np.random.default_rng(seed)
        pts = tgt if len(tgt) <= 4000 else tgt[np.sort(rng.choice(len(tgt), 4000, replace=False))]
        sub = src if len(src) <= 2000 else src[np.sort(rng.choice(len(src), 2000, replace=False))]
        scale, rot, t, _, _ = initial_alignment(
            sub, pts, with_scale, seed=seed, keep=min(keep, 0.8),
            model_frame=_principal_frame(src, source_faces), scan_frame=_principal_frame(tgt, target_faces))
    else:
        rot, t = np.asarray(init[0], np.float64), np.asarray(init[1], np.float64)
        scale = float(init[2]) if len(init) > 2 else 1.0
    # Stop when the pose stops moving (largest source point displacement below tol x the source's
    # RMS radius), not when the error merely changes little: trimmed ICP can creep along a shallow
    # valley for many steps with a near-constant error, and an error-plateau test stops it there.
    radius = float(np.sqrt(((src - src.mean(0)) ** 2).sum(1).mean()))
    it = 0
    for it in range(1, iterations + 1):
        moved = scale * src @ rot.T + t
        q, d, on_b, _ = surf.closest(moved)
        ok = ~on_b if (~on_b).sum() >= 3 else np.ones(len(d), bool)
        thr = np.quantile(d[ok], keep)
        w = (ok & (d <= thr)).astype(np.float64)
        scale, rot, t = similarity_procrustes(src, q, w, with_scale)
        err = float(np.sqrt((w * d ** 2).sum() / w.sum()))
        if np.abs(scale * src @ rot.T + t - moved).max() < tol * radius:
            break
    q, d, on_b, _ = surf.closest(scale * src @ rot.T + t)
    return RigidResult(rot, t, float(scale), err, float(d.mean()), it)
