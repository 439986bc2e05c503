"""Fit the face model to a 3D face scan (any topology, any rigid placement).

Runtime code: numpy and OpenCV only (exact nearest neighbours with cv2.flann's single k-d tree).

Model (docs/contract.md): ``V0 = mean + shape·shape_basis + expression·expression_basis``, then
``V_i = lerp(V0_i, Rot(axis, jaw)(V0_i - hinge) + hinge, jaw_weights_i)``; the scan is
``scan = scale · R · V + t`` (R head -> scan, scale = scan units per mm, fixed by the units). For a
fixed jaw angle V is *linear* in (shape, expression), which keeps every step cheap:

1. global placement without any assumption on how the scan is placed: area-weighted principal
   frames with all 24 proper signed axis permutations, spread rotations, and (for scans much larger
   than the face) normal-aligned starts at spread-out scan points; each gets a short trimmed ICP,
   the best are refined at several jaw openings, and three distinct hypotheses get a short full fit;
2. iterate: (a) closest points on the scan surface for the model's vertices and triangle
   centroids (point-to-triangle when faces are given, with that triangle's normal; pairs farther
   than an adaptive threshold or landing on the scan's open boundary are dropped), (b) one
   Gauss-Newton step of regularised least squares on point-to-plane residuals (plus a small
   point-to-point term) jointly over rotation, translation, jaw angle and the linear
   shape/expression coefficients (Gaussian prior, coefficients ~N(0,1)). Point-to-plane converges
   in tens of iterations where alternating point-to-point fits slide along the surface for
   hundreds.
"""
from __future__ import annotations

import cv2
import numpy as np

_MODEL_KEYS = ("mean", "shape_basis", "expression_basis", "jaw_weights", "jaw_hinge")


# ----------------------------------------------------------------------------- geometry helpers

def rotation_matrix(axis_angle) -> np.ndarray:
    """Rodrigues: axis-angle [3] (rad) -> [3,3]."""
    r = np.asarray(axis_angle, np.float64)
    t = np.linalg.norm(r)
    if t < 1e-12:
        return np.eye(3)
    k = r / t
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(t) * kx + (1 - np.cos(t)) * (kx @ kx)


def rotation_vector(rot: np.ndarray) -> np.ndarray:
    """[3,3] rotation -> axis-angle [3] (inverse of rotation_matrix, stable near 0 and pi)."""
    rot = np.asarray(rot, np.float64)
    c = np.clip((np.trace(rot) - 1) / 2, -1.0, 1.0)
    t = np.arccos(c)
    if t < 1e-7:
        return np.array([rot[2, 1] - rot[1, 2], rot[0, 2] - rot[2, 0], rot[1, 0] - rot[0, 1]]) / 2
    if np.pi - t < 1e-4:
        # near pi: axis from the symmetric part (R + I)/2 = k k^T
        m = (rot + np.eye(3)) / 2
        k = m[np.argmax(np.diag(m))]
        k = k / np.linalg.norm(k)
        return k * t
    w = np.array([rot[2, 1] - rot[1, 2], rot[0, 2] - rot[2, 0], rot[1, 0] - rot[0, 1]])
    return w / (2 * np.sin(t)) * t


def similarity_procrustes(src: np.ndarray, dst: np.ndarray, weights=None, with_scale=True):
    """Weighted Umeyama: (scale, R, t) minimising sum w |scale R src + t - dst|^2 (proper R)."""
    src, dst = np.asarray(src, np.float64), np.asarray(dst, np.float64)
    w = np.ones(len(src)) if weights is None else np.asarray(weights, np.float64)
    if w.sum() <= 0 or (w > 0).sum() < 3:
        raise ValueError("similarity_procrustes: need at least 3 points with positive weight")
    w = w / w.sum()
    ms, md = w @ src, w @ dst
    a, b = src - ms, dst - md
    cov = (b * w[:, None]).T @ a
    u, sv, vt = np.linalg.svd(cov)
    d = np.ones(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        d[2] = -1
    rot = u @ np.diag(d) @ vt
    var_s = (w * (a * a).sum(1)).sum()
    scale = float((sv * d).sum() / var_s) if with_scale else 1.0
    return scale, rot, md - scale * rot @ ms


def _skew_batch(x: np.ndarray) -> np.ndarray:
    """[P,3] -> [P,3,3] cross-product matrices."""
    o = np.zeros(len(x))
    return np.stack([o, -x[:, 2], x[:, 1], x[:, 2], o, -x[:, 0], -x[:, 1], x[:, 0], o], 1).reshape(-1, 3, 3)


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(a.T @ b) - 1) / 2, -1.0, 1.0))))


class NearestNeighbours:
    """Exact k-nearest-neighbour search over a fixed point set (OpenCV FLANN single k-d tree with
    unlimited checks, which is exact and deterministic); distances recomputed in float64."""

    def __init__(self, points: np.ndarray):
        self.points = np.ascontiguousarray(points, np.float64)
        self._pts32 = np.ascontiguousarray(self.points, np.float32)
        self._index = cv2.flann_Index(self._pts32, dict(algorithm=4, leaf_max_size=10))

    def query(self, queries: np.ndarray, k: int = 1):
        """(indices [Q,k], squared distances [Q,k]) sorted by distance."""
        q = np.asarray(queries, np.float64)
        k = min(k, len(self.points))
        idx, _ = self._index.knnSearch(np.ascontiguousarray(q, np.float32), k, params=dict(checks=-1))
        idx = idx.astype(np.int64).reshape(len(q), k)
        d2 = ((self.points[idx] - q[:, None, :]) ** 2).sum(-1)
        o = np.argsort(d2, axis=1, kind="stable")
        return np.take_along_axis(idx, o, 1), np.take_along_axis(d2, o, 1)


def closest_point_on_triangles(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Closest points on triangles (a, b, c) to points p (all [..., 3]); Ericson's region tests."""
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = (ab * ap).sum(-1), (ac * ap).sum(-1)
    bp = p - b
    d3, d4 = (ab * bp).sum(-1), (ac * bp).sum(-1)
    cp = p - c
    d5, d6 = (ab * cp).sum(-1), (ac * cp).sum(-1)
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2
    denom = va + vb + vc
    denom = np.where(np.abs(denom) < 1e-30, 1e-30, denom)
    v, w = vb / denom, vc / denom
    out = a + ab * v[..., None] + ac * w[..., None]                        # interior
    eps = 1e-30

    def put(mask, val):
        nonlocal out
        out = np.where(mask[..., None], val, out)

    # edges (assigned before vertices so vertex regions win)
    m_bc = (va <= 0) & ((d4 - d3) >= 0) & ((d5 - d6) >= 0)
    t_bc = (d4 - d3) / np.maximum((d4 - d3) + (d5 - d6), eps)
    put(m_bc, b + (c - b) * t_bc[..., None])
    m_ac = (vb <= 0) & (d2 >= 0) & (d6 <= 0)
    put(m_ac, a + ac * (d2 / np.maximum(d2 - d6, eps))[..., None])
    m_ab = (vc <= 0) & (d1 >= 0) & (d3 <= 0)
    put(m_ab, a + ab * (d1 / np.maximum(d1 - d3, eps))[..., None])
    put((d6 >= 0) & (d5 <= d6), c)
    put((d3 >= 0) & (d4 <= d3), b)
    put((d1 <= 0) & (d2 <= 0), a)
    return out


class ScanSurface:
    """A scan as a closest-point oracle: triangles when given (point-to-surface), else points."""

    def __init__(self, vertices, faces=None, k_vertices: int = 3):
        v = np.asarray(vertices, np.float64)
        if v.ndim != 2 or v.shape[1] != 3:
            raise ValueError(f"scan vertices must be [M,3], got {v.shape}")
        if len(v) < 10:
            raise ValueError(f"scan has only {len(v)} vertices; need at least 10")
        if not np.isfinite(v).all():
            raise ValueError("scan vertices contain NaN or inf")
        self.vertices = v
        self.k = k_vertices
        self.faces = None
        self.boundary = np.zeros(len(v), bool)
        self._ids = None                           # NN index row -> vertex id (meshes: used ones)
        if faces is None:
            self.nn = NearestNeighbours(v)
            self._point_cloud_geometry()
        else:
            f = np.asarray(faces)
            if f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
                raise ValueError(f"scan faces must be [F,3], got {f.shape}")
            if not np.issubdtype(f.dtype, np.integer) or f.min() < 0 or f.max() >= len(v):
                raise ValueError(f"scan faces must be integer indices in [0, {len(v)})")
            f = f.astype(np.int64)
            self.faces = f
            # vertices no triangle uses cannot carry a closest point: keep them out of the index
            self._ids = np.unique(f)
            self.nn = NearestNeighbours(v[self._ids])
            # vertex -> incident faces, padded with -1
            order = np.argsort(f.ravel(), kind="stable")
            vert = f.ravel()[order]
            face = order // 3
            counts = np.bincount(vert, minlength=len(v))
            self.vf = -np.ones((len(v), max(int(counts.max()), 1)), np.int64)
            start = np.r_[0, np.cumsum(counts)[:-1]]
            slot = np.arange(len(vert)) - start[vert]
            self.vf[vert, slot] = face
            # open-boundary vertices: on an edge used by exactly one triangle
            e = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
            key = e[:, 0] * len(v) + e[:, 1]
            uniq, cnt = np.unique(key, return_counts=True)
            be = uniq[cnt == 1]
            self.boundary[be // len(v)] = True
            self.boundary[be % len(v)] = True

    def closest(self, points: np.ndarray, with_face: bool = False):
        """(closest points [P,3], distances [P], on_boundary [P], unit normals [P,3]) and, with
        `with_face` (meshes only), the index of the triangle holding each closest point.

        With faces: exact closest point over the triangles around the k nearest scan vertices, and
        that triangle's normal. Without: the nearest scan point and a local-PCA normal there."""
        p = np.asarray(points, np.float64)
        idx, d2 = self.nn.query(p, self.k if self.faces is not None else 1)
        if self._ids is not None:
            idx = self._ids[idx]
        if self.faces is None:
            j = idx[:, 0]
            return self.vertices[j], np.sqrt(d2[:, 0]), self.boundary[j], self.point_normals()[j]
        cand = self.vf[idx].reshape(len(p), -1)                            # [P, k*deg], -1 padded
        owner, slot = np.nonzero(cand >= 0)                                 # flat, no padding work
        face = cand[owner, slot]
        tri = self.vertices[self.faces[face]]                               # [C, 3, 3]
        q = closest_point_on_triangles(p[owner], tri[:, 0], tri[:, 1], tri[:, 2])
        dist2 = ((q - p[owner]) ** 2).sum(-1)
        # per point, the candidate with the smallest distance (owner is sorted ascending)
        order = np.lexsort((dist2, owner))
        first = np.r_[0, np.nonzero(np.diff(owner[order]))[0] + 1]
        pick = order[first]
        best, dist = q[pick], np.sqrt(dist2[pick])
        # a closest point on the open boundary means the scan does not cover that model part
        on_b = self.boundary[idx[:, 0]] & (dist > 1e-9)
        if with_face:
            return best, dist, on_b, self.face_normals[face[pick]], face[pick]
        return best, dist, on_b, self.face_normals[face[pick]]


    @property
    def used_vertices(self) -> np.ndarray:
        """Vertices that can carry a closest point (for meshes: those some triangle uses)."""
        return self.vertices if self._ids is None else self.vertices[self._ids]

    @property
    def face_normals(self) -> np.ndarray:
        if not hasattr(self, "_fn"):
            t = self.vertices[self.faces]
            n = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
            self._fn = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-30)
        return self._fn

    def point_normals(self) -> np.ndarray:
        return self._pn

    def _point_cloud_geometry(self, k: int = 16):
        """Unoriented normals (smallest principal axis of each k-neighbourhood) and open-boundary
        points of a point cloud: where the neighbours' centroid sits off the point within the
        tangent plane by more than 0.35 of the mean neighbour distance (0 inside a uniform patch,
        ~0.6 on the straight edge of one)."""
        idx, d2 = self.nn.query(self.vertices, k)
        nbp = self.vertices[idx]
        cen = nbp.mean(1)
        nb = nbp - cen[:, None]
        self._pn = np.linalg.eigh(np.einsum("nki,nkj->nij", nb, nb))[1][:, :, 0]
        off = cen - self.vertices
        off_t = off - (off * self._pn).sum(1, keepdims=True) * self._pn
        spread = np.sqrt(d2[:, 1:]).mean(1)
        self.boundary = np.linalg.norm(off_t, axis=1) > 0.35 * np.maximum(spread, 1e-12)


# ----------------------------------------------------------------------------- face model helpers

def check_face_model(model: dict) -> dict:
    missing = [k for k in _MODEL_KEYS if k not in model]
    if missing:
        raise ValueError(f"face model arrays missing: {missing}")
    m = {k: np.asarray(model[k], np.float64) for k in _MODEL_KEYS}
    v = m["mean"].shape[0]
    if m["mean"].shape != (v, 3) or m["shape_basis"].shape[1:] != (v, 3) \
            or m["expression_basis"].shape[1:] != (v, 3) or m["jaw_weights"].shape != (v,) \
            or m["jaw_hinge"].shape != (2, 3):
        raise ValueError("face model arrays have inconsistent shapes: mean [V,3], shape_basis [K,V,3], "
                         "expression_basis [E,V,3], jaw_weights [V], jaw_hinge [2,3]")
    for k, a in m.items():
        if not np.isfinite(a).all():
            raise ValueError(f"face model array {k} contains NaN or inf")
    if "faces" in model:
        m["faces"] = np.asarray(model["faces"], np.int64)
    return m


def _jaw_affine(m: dict, jaw: float):
    """Per-vertex (M_i [V,3,3], c_i [V,3]) with V_i = M_i V0_i + c_i for a fixed jaw angle."""
    h, ax = m["jaw_hinge"][0], m["jaw_hinge"][1]
    rj = rotation_matrix(ax * jaw)
    w = m["jaw_weights"][:, None, None]
    mats = np.eye(3)[None] + w * (rj - np.eye(3))[None]
    offs = (m["jaw_weights"][:, None]) * ((np.eye(3) - rj) @ h)[None]
    return mats, offs


def decode_face(model: dict, shape=None, expression=None, jaw: float = 0.0) -> np.ndarray:
    """Face vertices [V,3] (mm, head frame) from parameters; the contract's decoder math."""
    m = check_face_model(model)
    k, e = m["shape_basis"].shape[0], m["expression_basis"].shape[0]
    s = np.zeros(k) if shape is None else np.asarray(shape, np.float64).reshape(k)
    x = np.zeros(e) if expression is None else np.asarray(expression, np.float64).reshape(e)
    v0 = m["mean"] + np.tensordot(s, m["shape_basis"], 1) + np.tensordot(x, m["expression_basis"], 1)
    mats, offs = _jaw_affine(m, float(np.asarray(jaw).reshape(-1)[0]))
    return np.einsum("vij,vj->vi", mats, v0) + offs


def _sample_matrix(n_vertices: int, faces) -> np.ndarray:
    """Linear map vertices -> samples (vertices, then triangle centroids): [P, V]."""
    rows = [np.eye(n_vertices)]
    if faces is not None:
        b = np.zeros((len(faces), n_vertices))
        np.add.at(b, (np.repeat(np.arange(len(faces)), 3), np.asarray(faces).ravel()), 1.0 / 3.0)
        rows.append(b)
    return np.concatenate(rows, 0)


def _uniform_rotations(n: int, seed: int = 0) -> np.ndarray:
    """n rotations spread over SO(3): quaternions from a fixed-seed uniform draw, repelled apart."""
    rng = np.random.default_rng(seed)
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    for _ in range(50):                                   # a few repulsion steps on S^3 / +-q
        g = q @ q.T
        s = np.sign(g)
        s[s == 0] = 1
        diff = q[:, None, :] - (s[..., None] * q[None, :, :])
        d2 = (diff ** 2).sum(-1) + np.eye(n)
        force = (diff / d2[..., None] ** 2).sum(1)
        q = q + 0.002 * force
        q /= np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1)], 1)


def _signed_permutations() -> list[np.ndarray]:
    out = []
    for perm in ((0, 1, 2), (0, 2, 1), (1, 0, 2), (1, 2, 0), (2, 0, 1), (2, 1, 0)):
        for sx in (1, -1):
            for sy in (1, -1):
                for sz in (1, -1):
                    p = np.zeros((3, 3))
                    p[0, perm[0]], p[1, perm[1]], p[2, perm[2]] = sx, sy, sz
                    if np.linalg.det(p) > 0:
                        out.append(p)
    return out


def _trimmed_icp(src, nn: NearestNeighbours, rot, t, scale, iters, keep=0.8, with_scale=False):
    """Point-to-point trimmed ICP of src onto nn's points; returns (scale, R, t, trimmed mean mm)."""
    for _ in range(iters):
        idx, d2 = nn.query(scale * src @ rot.T + t)
        d = np.sqrt(d2[:, 0])
        w = (d <= np.quantile(d, keep)).astype(np.float64)
        scale, rot, t = similarity_procrustes(src, nn.points[idx[:, 0]], w, with_scale)
    d = np.sqrt(nn.query(scale * src @ rot.T + t)[1][:, 0])
    return scale, rot, t, float(np.sort(d)[: max(1, int(keep * len(d)))].mean())


def _principal_frame(points: np.ndarray, faces=None):
    """(centroid, proper principal axes [3,3] as columns) of a surface: area-weighted over the
    triangles when faces are given (so vertex density does not tilt the axes), else of the points."""
    if faces is None:
        c = points.mean(0)
        cov = np.cov((points - c).T)
    else:
        tri = points[np.asarray(faces)]
        cen = tri.mean(1)
        area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
        wgt = area / max(area.sum(), 1e-30)
        c = wgt @ cen
        d = cen - c
        cov = (d * wgt[:, None]).T @ d
    axes = np.linalg.eigh(cov)[1]
    axes[:, 0] *= np.sign(np.linalg.det(axes))             # proper, so candidates are rotations
    return c, axes


def farthest_points(points: np.ndarray, n: int, seed: int = 0) -> np.ndarray:
    """Indices of n points spread over the set (greedy farthest-point sampling)."""
    rng = np.random.default_rng(seed)
    idx = [int(rng.integers(len(points)))]
    d = ((points - points[idx[0]]) ** 2).sum(1)
    for _ in range(1, min(n, len(points))):
        idx.append(int(np.argmax(d)))
        d = np.minimum(d, ((points - points[idx[-1]]) ** 2).sum(1))
    return np.array(idx)


def anchor_candidates(model_points, model_faces, surface: "ScanSurface", n_anchors: int = 32,
                      n_roll: int = 12, seed: int = 0) -> list:
    """Starts for scans that hold much more than the face (a whole head, shoulders): at each of
    n_anchors spread-out scan points, put the model's mid-face point (its surface point on the
    centroid's forward ray) there with the model's forward axis along the scan normal (both
    signs: normals of scans are not reliably oriented) at n_roll roll angles."""
    v = np.asarray(model_points, np.float64)
    c, _ = _principal_frame(v, model_faces)
    if model_faces is not None:
        tri = v[np.asarray(model_faces)]
        fwd = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]).sum(0)
    else:
        fwd = np.array([0.0, 0.0, 1.0])
    fwd /= np.linalg.norm(fwd)
    off = v - c
    ray = np.linalg.norm(off - (off @ fwd)[:, None] * fwd, axis=1) - 0.05 * (off @ fwd)
    mid = v[np.argmin(ray)]                                     # mid-face point (near the nose)
    # an orthonormal frame whose third axis is the model's forward direction
    a = np.cross(fwd, [1.0, 0, 0] if abs(fwd[0]) < 0.9 else [0, 1.0, 0])
    a /= np.linalg.norm(a)
    fm = np.stack([a, np.cross(fwd, a), fwd], 1)
    used = surface.used_vertices
    anchors = used[farthest_points(used, n_anchors, seed)]
    _, _, _, normals = surface.closest(anchors)
    out = []
    for p, n in zip(anchors, normals):
        for sgn in (1.0, -1.0):
            z = sgn * n
            x = np.cross(z, [1.0, 0, 0] if abs(z[0]) < 0.9 else [0, 1.0, 0])
            x /= np.linalg.norm(x)
            for k in range(n_roll):
                ang = 2 * np.pi * k / n_roll
                xr = np.cos(ang) * x + np.sin(ang) * np.cross(z, x)
                fs = np.stack([xr, np.cross(z, xr), z], 1)
                rot = fs @ fm.T
                out.append((rot, p - rot @ mid))
    return out


def initial_alignment(model_points, scan_points: np.ndarray, with_scale: bool = False,
                      n_random: int = 40, iters: int = 8, keep: float = 0.7, seed: int = 0,
                      model_frame=None, scan_frame=None, return_all: bool = False,
                      extra_candidates=()):
    """Robust similarity head -> scan without any placement prior.

    `model_points` is [V,3] or a list of variants [[V,3], ...] (e.g. the mean face with the jaw at
    several openings). Candidates: the 24 proper signed axis permutations between the model's and the
    scan's PCA frames (one is right when the scan is mostly face) plus `n_random` rotations spread
    over SO(3) (for scans with more than the face); each runs a short trimmed ICP with the first
    variant, the best 6 a longer one with every variant, and the lowest trimmed mean distance wins.
    model_frame / scan_frame: (centroid, axes) from _principal_frame (area-weighted when the
    surfaces have faces); default: from the points. extra_candidates: more (R, t) starts, e.g.
    from :func:`anchor_candidates` for scans with much more than the face.
    Returns (scale, R [3,3], t, score mm, variant index)."""
    variants = [np.asarray(model_points, np.float64)] if np.ndim(model_points) == 2 else \
        [np.asarray(v, np.float64) for v in model_points]
    src = variants[0]
    dst = np.asarray(scan_points, np.float64)
    nn = NearestNeighbours(dst)
    cs, es = model_frame if model_frame is not None else _principal_frame(src)
    cd, ed = scan_frame if scan_frame is not None else _principal_frame(dst)
    cands = [ed @ p @ es.T for p in _signed_permutations()] + list(_uniform_rotations(n_random, seed))
    scale0 = 1.0
    if with_scale:
        scale0 = float(np.sqrt(((dst - cd) ** 2).sum(1).mean() / ((src - cs) ** 2).sum(1).mean()))
    results = [_trimmed_icp(src, nn, r, cd - scale0 * r @ cs, scale0, iters, keep, with_scale) for r in cands]
    results += [_trimmed_icp(src, nn, r, t, scale0, iters, keep, with_scale) for r, t in extra_candidates]
    # refine the best few longer, with each model variant: a near miss can overtake
    best = sorted(results, key=lambda r: r[3])[:6]
    refined = [(*_trimmed_icp(v, nn, r[1], r[2], r[0], 3 * iters, keep, with_scale), i)
               for r in best for i, v in enumerate(variants)]
    refined.sort(key=lambda r: r[3])
    return refined if return_all else refined[0]


class _LinearFace:
    """Face samples as an affine function of (shape, expression) for a given jaw angle.

    With W = diag(jaw_weights), samples S = B V and V = V0 + W (V0 - h)(Rj - I)^T, so
    S(c) = B V0 + (B W) V0 (Rj - I)^T - (B W 1) h^T (Rj - I)^T, and V0 is affine in c; the four
    products B·basis, BW·basis, B·mean, BW·mean are precomputed and each jaw angle costs 3x3 work."""

    def __init__(self, m: dict, bsamp: np.ndarray, basis: np.ndarray):
        bw = bsamp * m["jaw_weights"][None, :]
        self.b_basis = np.matmul(bsamp[None], basis)            # [B,P,3]
        self.bw_basis = np.matmul(bw[None], basis)               # [B,P,3]
        self.b_mean = bsamp @ m["mean"]                           # [P,3]
        self.bw_mean = bw @ m["mean"]
        self.bw_one = bw.sum(1)                                   # [P]
        self.hinge, self.axis = m["jaw_hinge"][0], m["jaw_hinge"][1]

    def design(self, jaw: float):
        """(A [P*3, B], b [P*3]) with samples = (A c + b).reshape(P, 3)."""
        d = (rotation_matrix(self.axis * jaw) - np.eye(3)).T
        a = self.b_basis + self.bw_basis @ d                      # [B,P,3]
        b = self.b_mean + self.bw_mean @ d - self.bw_one[:, None] * (self.hinge @ d)[None, :]
        return a.reshape(len(a), -1).T, b.reshape(-1)


# ----------------------------------------------------------------------------- the fit

UNITS_MM = {"mm": 1.0, "cm": 10.0, "m": 1000.0, "in": 25.4}


def scan_units_to_mm(scan_vertices, units="mm") -> float:
    """Millimetres per scan unit. `units`: "mm", "cm", "m", "in", a number, or "auto" (a face or
    head scan spans 0.1-0.7 m, so its bounding-box diagonal tells metres, centimetres and
    millimetres apart; inches are never guessed)."""
    if isinstance(units, (int, float)) and not isinstance(units, bool):
        if not np.isfinite(units) or units <= 0:
            raise ValueError(f"units factor must be a positive number of mm per scan unit, got {units}")
        return float(units)
    if units != "auto":
        if units not in UNITS_MM:
            raise ValueError(f"units must be one of {sorted(UNITS_MM)}, 'auto' or a number; got {units!r}")
        return UNITS_MM[units]
    v = np.asarray(scan_vertices, np.float64)
    diag = float(np.linalg.norm(np.nanmax(v, 0) - np.nanmin(v, 0)))
    # face/head scans: 0.08-1 m across -> metres < 3, centimetres 3..80, millimetres 80..3000
    for name, lo, hi in (("m", 0.04, 3.0), ("cm", 3.0, 80.0), ("mm", 80.0, 3000.0)):
        if lo <= diag < hi:
            return UNITS_MM[name]
    raise ValueError(f"cannot tell the scan's units from its bounding-box diagonal {diag:.4g}")


def fit_face_to_scan(scan_vertices, scan_faces, face_model: dict, *, units="mm",
                     iterations: int = 40, shape_prior: float = 1.0, expression_prior: float = 1.0,
                     noise_mm: float = 1.0, fit_expression: bool = True, fit_jaw: bool = True,
                     jaw_range=(-0.1, 0.6), init=None, max_init_points: int = 4000,
                     point_weight: float = 0.1, tol: float = 1e-3, shape_limit: float = 4.0,
                     expression_range=(-1.0, 1.5), hypotheses: int = 3, seed: int = 0) -> dict:
    """Fit shape, expression, jaw and a similarity (head -> scan) to a face scan in mm.

    scan_vertices [M,3] mm, scan_faces [F,3] or None (point cloud); face_model: dict with mean,
    shape_basis, expression_basis, jaw_weights, jaw_hinge (optionally faces, used for extra
    samples at triangle centroids). ``units`` of the scan (see scan_units_to_mm); the fit runs in mm
    and ``scale`` = scan units per mm is fixed by them, not fitted: a free global scale is
    confounded with identity size (the shape basis carries size), and fitted freely it shrinks the
    face onto a patch of the scan. ``init`` = optional (rotation [3,3], translation [3] in scan
    units) head -> scan to skip the global search. Priors: shape ~ N(0, shape_prior^2), expression ~
    N(0, expression_prior^2); ``noise_mm`` is the assumed scan noise (weights data vs prior).

    Returns dict(shape [K], expression [E], jaw [1], rotation [3,3] head->scan, translation [3]
    (scan units), scale float (scan units per mm: scan = scale R X_head + t), residual_mm (mean model-to-scan distance over inlier samples), inlier_fraction,
    vertices [V,3] the fitted face in the scan frame and units, init_score_mm)."""
    m = check_face_model(face_model)
    sv = np.asarray(scan_vertices, np.float64)
    if sv.ndim != 2 or sv.shape[1] != 3:
        raise ValueError(f"scan vertices must be [M,3], got {sv.shape}")
    if not np.isfinite(sv).all():
        raise ValueError("scan vertices contain NaN or inf")
    mm = scan_units_to_mm(sv, units)
    surf = ScanSurface(sv * mm, scan_faces)
    ext = np.linalg.norm(np.ptp(surf.used_vertices, axis=0))
    if not (40.0 <= ext <= 3000.0):
        raise ValueError(f"scan bounding-box diagonal is {ext:.4g} mm: does not look like a face scan in "
                         f"millimetres (units={units!r}; pass the right units, e.g. units='m' or 'auto')")
    with_scale = False
    nv = m["mean"].shape[0]
    k, e = m["shape_basis"].shape[0], m["expression_basis"].shape[0]
    bsamp = _sample_matrix(nv, m.get("faces"))                              # [P, V]
    basis = np.concatenate([m["shape_basis"], m["expression_basis"]], 0)    # [K+E, V, 3]
    lin = _LinearFace(m, bsamp, basis)
    prior = np.r_[np.full(k, shape_prior), np.full(e, expression_prior)]
    active = np.r_[np.ones(k, bool), np.full(e, bool(fit_expression))]

    ia = np.nonzero(active)[0]
    lo_c = np.r_[np.full(k, -shape_limit), np.full(e, expression_range[0])]
    hi_c = np.r_[np.full(k, shape_limit), np.full(e, expression_range[1])]
    n_pose = 6 + int(fit_jaw)
    prior_a = prior[ia]
    eps_jaw = 1e-3
    scale = 1.0

    def refine(rot, t, jaw, coef, first, last):
        """Gauss-Newton on point-to-plane residuals (plus a small point-to-point term that keeps
        flat regions from sliding) over pose, jaw and the linear coefficients, correspondences
        recomputed every iteration, Gaussian prior on the coefficients."""
        coef = coef.copy()
        for it in range(first, last):
            a, b = lin.design(jaw)
            a3 = a.reshape(-1, 3, len(basis))                               # [P,3,B]
            samp = (a @ coef + b).reshape(-1, 3)                            # head frame
            moved = scale * samp @ rot.T + t
            q, dist, on_b, nrm = surf.closest(moved)
            thr = max(3.0 * np.median(dist), 2.0 * noise_mm if it > 3 else 10.0)
            w = ((dist <= thr) & ~on_b).astype(np.float64) / noise_mm ** 2
            if (w > 0).sum() < 10:
                raise RuntimeError("scan fit lost the face: fewer than 10 model samples near the scan")
            # Jacobian of the moved points [P,3,n] wrt (omega, dt, [djaw], dc), rotation updated
            # on the right: moved = s R (x + omega x x) + t
            cols = [-scale * np.einsum("ij,pjk->pik", rot, _skew_batch(samp)),
                    np.broadcast_to(np.eye(3), (len(samp), 3, 3))]
            if fit_jaw:
                ap, bp = lin.design(jaw + eps_jaw)
                am, bm = lin.design(jaw - eps_jaw)
                dsj = ((ap @ coef + bp) - (am @ coef + bm)).reshape(-1, 3) / (2 * eps_jaw)
                cols.append(scale * (dsj @ rot.T)[:, :, None])
            cols.append(scale * np.einsum("ij,pjb->pib", rot, a3[:, :, ia]))
            jac = np.concatenate(cols, axis=2)                              # [P,3,n]
            res = moved - q                                                  # [P,3]
            jp = np.einsum("pi,pin->pn", nrm, jac)                           # point-to-plane rows
            rp = (nrm * res).sum(1)
            jw = jac * w[:, None, None]
            h = (jp * w[:, None]).T @ jp + point_weight * np.einsum("pin,pim->nm", jw, jac)
            g = (jp * w[:, None]).T @ rp + point_weight * np.einsum("pin,pi->n", jw, res)
            # coarse to fine: a stiff prior for the first iterations lets pose and jaw settle
            # before the coefficients can bend the face into a wrong local fit
            pa = prior_a * min(1.0, 0.1 + it / 10.0)
            h[n_pose:, n_pose:] += np.diag(1.0 / pa ** 2)
            g[n_pose:] += coef[ia] / pa ** 2
            h += 1e-6 * np.diag(np.diag(h)) + 1e-9 * np.eye(len(h))
            step = -np.linalg.solve(h, g)
            rot = rot @ rotation_matrix(step[:3])
            t = t + step[3:6]
            o = 6
            if fit_jaw:
                jaw, o = float(np.clip(jaw + step[o], *jaw_range)), o + 1
            # keep coefficients in the range the model was built for (identity within +-4 SD,
            # designed expressions between -1 and 1.5 of their full action)
            coef[ia] = np.clip(coef[ia] + step[o:], lo_c[ia], hi_c[ia])
            if np.abs(step).max() < tol:
                break
        return rot, t, jaw, coef

    def score(rot, t, jaw, coef):
        """Trimmed mean distance (best 80%) of the model samples that land inside the scan."""
        a, b = lin.design(jaw)
        _, dist, on_b, _ = surf.closest(scale * (a @ coef + b).reshape(-1, 3) @ rot.T + t)
        d = np.sort(dist[~on_b]) if (~on_b).sum() >= 10 else np.sort(dist)
        return float(d[: max(1, int(0.8 * len(d)))].mean())

    # 1. global placement, 2. refinement
    rng = np.random.default_rng(seed)
    pts = surf.used_vertices
    if len(pts) > max_init_points:
        pts = pts[np.sort(rng.choice(len(pts), max_init_points, replace=False))]
    zero = np.zeros(k + e)
    # the jaw angle has its own local minima, so every hypothesis starts from several openings
    jaws = [0.0] + ([0.15, 0.3, 0.45] if fit_jaw else [])
    jaws = [j for j in jaws if jaw_range[0] <= j <= jaw_range[1]] or [0.0]
    variants = [decode_face(m, None, None, j) for j in jaws]
    if init is None:
        # a scan much larger than the face (head, shoulders) also gets normal-aligned anchor starts
        model_diag = np.linalg.norm(np.ptp(m["mean"], axis=0))
        extra = anchor_candidates(variants[0], m.get("faces"), surf, seed=seed) \
            if ext > 1.4 * model_diag else []
        cands = initial_alignment(
            variants, pts, with_scale, seed=seed, model_frame=_principal_frame(variants[0], m.get("faces")),
            scan_frame=_principal_frame(surf.vertices, surf.faces), return_all=True, extra_candidates=extra)
        # several hypotheses (distinct rotations) get a short refinement; the best one continues
        hyps = []
        for c in cands:
            if all(_angle_deg(c[1], h[1]) > 10.0 for h in hyps):
                hyps.append(c)
            if len(hyps) == hypotheses:
                break
    else:
        rot, t = np.asarray(init[0], np.float64), np.asarray(init[1], np.float64)
        if rot.shape != (3, 3) or t.shape != (3,) or abs(np.linalg.det(rot) - 1) > 1e-3:
            raise ValueError("init must be (rotation [3,3], translation [3]) head -> scan")
        nn = NearestNeighbours(pts)
        hyps = [(*_trimmed_icp(v, nn, rot, t * mm, 1.0, 10, 0.8, with_scale), i) for i, v in enumerate(variants)]
    short = min(12, iterations)
    tried = [refine(h[1], h[2], jaws[h[4]], zero, 0, short) for h in hyps]
    scores = [score(*x) for x in tried]
    best = int(np.argmin(scores))
    init_score = hyps[best][3]
    rot, t, jaw, coef = refine(*tried[best], short, iterations)

    a, b = lin.design(jaw)
    samp = (a @ coef + b).reshape(-1, 3)
    _, dist, on_b, _ = surf.closest(scale * samp @ rot.T + t)
    inl = (dist <= max(3.0 * np.median(dist), 2.0 * noise_mm)) & ~on_b
    verts = decode_face(m, coef[:k], coef[k:], jaw)
    return {
        "shape": coef[:k].astype(np.float32),
        "expression": coef[k:].astype(np.float32),
        "jaw": np.array([jaw], np.float32),
        "rotation": rot,
        "translation": t / mm,
        "scale": float(scale / mm),
        "residual_mm": float(dist[inl].mean()) if inl.any() else float("nan"),
        "inlier_fraction": float(inl.mean()),
        "vertices": (scale * verts @ rot.T + t) / mm,
        "init_score_mm": float(init_score),
    }
