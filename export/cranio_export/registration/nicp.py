"""Optimal-step non-rigid ICP (Amberg, Romdhani & Vetter, CVPR 2007).

Every template vertex i gets its own affine map X_i (4x3). For a decreasing sequence of stiffness
values alpha the method repeatedly (a) finds closest points U on the target for the deformed
template, (b) solves the sparse linear least-squares problem

    min_X || alpha (M (x) G) X ||^2 + || W (D X - U) ||^2 + beta^2 || D_L X - U_L ||^2

(M: edge-vertex incidence, G = diag(1, 1, 1, gamma) weighs rotation/skew against translation,
D: the template vertices in homogeneous form, W: per-vertex weights, zero for pairs that land on
the target's open boundary, are too far, or whose normals disagree; D_L, U_L optional landmarks)
until X stops changing (RMS vertex step below ``eps`` of the template's RMS radius), then lowers
alpha. Coordinates are normalised internally (template centred, unit RMS radius) so one stiffness
schedule fits meshes of any size.

The normal equations are symmetric positive definite with the 4 unknowns of a vertex coupled only
to its mesh neighbours, so SuperLU runs in symmetric mode on a minimum-degree ordering of A + A^T
(COLAMD, scipy's default, orders for unsymmetric LU and fills in an order of magnitude more on
skull meshes). ``NICPResult.iterations`` records per stage the inner iterations, whether the step
criterion was met, the last step, the RMS residual of the kept pairs, the kept share, the factor's
fill-in and the time.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import splu

from cranio.mesh import vertex_normals
from cranio.scan_fit import ScanSurface

DEFAULT_STIFFNESS = (50.0, 20.0, 10.0, 5.0, 2.0, 1.0, 0.5, 0.25)


@dataclass
class NICPResult:
    vertices: np.ndarray                 # [N,3] registered template, target frame
    distance: np.ndarray                 # [N] final distance of each vertex to the target surface
    weight: np.ndarray                   # [N] final correspondence weight (0 = rejected)
    iterations: list = field(default_factory=list)   # one dict per stage (see the module docstring)


def _edges(f: np.ndarray) -> np.ndarray:
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    return np.unique(np.sort(e, axis=1), axis=0)


def _winding_consistent(f: np.ndarray) -> bool:
    """Every edge traversed at most once in each direction (neighbouring triangles agree on orientation)."""
    he = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    he = he[he[:, 0] != he[:, 1]]
    return len(np.unique(he, axis=0)) == len(he)


def nicp(template_vertices, template_faces, target_vertices, target_faces=None, *,
         stiffness=DEFAULT_STIFFNESS, gamma: float = 1.0, max_inner: int = 10, eps: float = 1e-3,
         landmarks: tuple[np.ndarray, np.ndarray] | None = None, landmark_weight: float = 1.0,
         normal_threshold_deg: float | None = 60.0, distance_threshold: float | None = None,
         target_surface: ScanSurface | None = None) -> NICPResult:
    """Deform template (already rigidly aligned to the target) onto the target surface.

    landmarks: (template vertex ids [L], target points [L,3]); their weight beta decays with alpha
    (beta = landmark_weight * alpha / alpha_0) as in the paper. distance_threshold (target units)
    rejects far pairs; default 3x the median distance of the current stage. normal_threshold_deg:
    reject pairs whose template and target normals differ by more (None: no normal test, e.g. for
    point clouds). A target whose triangles are not consistently wound (CT surfaces often are not)
    is compared by the normals' lines (|cos|), so its random orientation rejects nothing."""
    tv = np.asarray(template_vertices, np.float64)
    tf = np.asarray(template_faces, np.int64)
    if tv.ndim != 2 or tv.shape[1] != 3 or tf.ndim != 2 or tf.shape[1] != 3:
        raise ValueError(f"template must be vertices [N,3] and faces [F,3], got {tv.shape}, {tf.shape}")
    if tf.min() < 0 or tf.max() >= len(tv):
        raise ValueError("template faces index outside its vertices")
    if not np.isfinite(tv).all():
        raise ValueError("template vertices contain NaN or inf")
    if len(stiffness) == 0 or any(a <= 0 for a in stiffness):
        raise ValueError("stiffness must be a non-empty sequence of positive numbers")
    surf = target_surface or ScanSurface(target_vertices, target_faces)

    # normalise: template centred, unit RMS radius (the target follows the same map)
    c = tv.mean(0)
    r = float(np.sqrt(((tv - c) ** 2).sum(1).mean()))
    to_n = lambda x: (np.asarray(x, np.float64) - c) / r          # noqa: E731
    from_n = lambda x: x * r + c                                    # noqa: E731
    v = to_n(tv)
    n = len(v)
    e = _edges(tf)
    m = len(e)
    inc = sp.coo_matrix((np.r_[np.ones(m), -np.ones(m)], (np.r_[np.arange(m), np.arange(m)],
                                                          np.r_[e[:, 0], e[:, 1]])), shape=(m, n))
    mg = sp.kron(inc, sp.diags([1.0, 1.0, 1.0, gamma])).tocsr()
    mgtmg = (mg.T @ mg).tocsc()
    vh = np.c_[v, np.ones(n)]
    rows = np.repeat(np.arange(n), 4)
    cols = (4 * np.arange(n)[:, None] + np.arange(4)).ravel()
    d = sp.csr_matrix((vh.ravel(), (rows, cols)), shape=(n, 4 * n))
    x = np.tile(np.vstack([np.eye(3), np.zeros((1, 3))]), (n, 1))      # identity affines
    if landmarks is not None:
        lm_idx = np.asarray(landmarks[0], np.int64)
        lm_pts = to_n(landmarks[1])
        if lm_pts.shape != (len(lm_idx), 3):
            raise ValueError("landmarks must be (template ids [L], target points [L,3])")
        dl = d[lm_idx]
    cos_thr = None if normal_threshold_deg is None else np.cos(np.radians(normal_threshold_deg))
    signed = target_faces is not None and _winding_consistent(np.asarray(target_faces, np.int64))
    log = []
    w = np.ones(n)
    dist = np.zeros(n)
    for alpha in stiffness:
        t_stage = time.perf_counter()
        inner, step, fill, converged = 0, np.inf, 0, False
        for inner in range(1, max_inner + 1):
            cur = d @ x                                                     # [n,3] normalised
            q, dist, on_b, tn = surf.closest(from_n(cur))
            q = to_n(q)
            dist = dist / r
            thr = (distance_threshold / r) if distance_threshold else max(3.0 * np.median(dist), 1e-9)
            ok = ~on_b & (dist <= thr)
            if cos_thr is not None:
                vn = vertex_normals(cur, tf)
                c_n = (vn * tn).sum(1)
                ok &= (c_n if signed else np.abs(c_n)) >= cos_thr
            w = ok.astype(np.float64)
            wd = sp.diags(w) @ d
            lhs = alpha ** 2 * mgtmg + (wd.T @ wd)
            rhs = wd.T @ (w[:, None] * q)
            if landmarks is not None:
                beta = landmark_weight * alpha / stiffness[0]
                lhs = lhs + beta ** 2 * (dl.T @ dl)
                rhs = rhs + beta ** 2 * (dl.T @ lm_pts)
            lu = splu((lhs + 1e-10 * sp.identity(4 * n)).tocsc(), permc_spec="MMD_AT_PLUS_A",
                      diag_pivot_thresh=0.0, options={"SymmetricMode": True})
            fill = int(lu.L.nnz + lu.U.nnz)
            x_new = lu.solve(np.ascontiguousarray(np.asarray(rhs, np.float64)))
            step = float(np.sqrt(((d @ (x_new - x)) ** 2).sum(1).mean()))   # RMS vertex move
            x = x_new
            if step < eps:
                converged = True
                break
        kept = w > 0
        res = float(np.sqrt((dist[kept] ** 2).mean()) * r) if kept.any() else float("nan")
        log.append({"alpha": float(alpha), "iterations": inner, "converged": converged, "step": step * r,
                    "rms_residual": res, "kept": float(kept.mean()), "fill_nnz": fill,
                    "seconds": round(time.perf_counter() - t_stage, 3)})
    out = from_n(d @ x)
    _, dist, _, _ = surf.closest(out)
    return NICPResult(out, dist, w, log)
