"""Fit the face model to a 3D face or head scan (any topology, any rigid placement, mm/cm/m).

Runtime code: numpy and OpenCV only (exact nearest neighbours with cv2.flann's single k-d tree).

Model (docs/contract.md): ``V0 = mean + shape·shape_basis + expression·expression_basis``, then
``V_i = lerp(V0_i, Rot(axis, jaw)(V0_i - hinge) + hinge, jaw_weights_i)``; the scan is
``scan = R · V / mm_per_unit + t``. For a fixed jaw angle V is *linear* in (shape, expression).

The fit (fit_face_to_scan) runs in steps, each a function here and in cpp_runtime/src/scan_fit.cc:

1. check_scan_spread: collinear / planar point sets are no face (NoFaceFound);
2. pose_search: the *mean* face (no shape freedom, so a wrong pose cannot fit well) placed rigidly
   over a fixed, deterministic candidate table: 64 Fibonacci forward directions plus the scan's six
   principal directions, 12 rolls each, the nose tip on the scan's most extreme point along the
   forward direction; ranked by a robust residual (every 3rd pose point, nose/eye region weighted
   up); the best 24 get a rigid ICP and are re-scored against the surface. A best residual over NO_FACE_POSE_MM: no face;
3. MapFit: Gauss-Newton on the posterior (point-to-plane data term + Gaussian prior on the
   coefficients) over pose, jaw, shape and expression, model-to-scan pairs only (scalp and neck do
   not pull the mask); its closest points are tracked between steps (TrackedClosest: the same points
   as a fresh search, bit for bit, re-searching only the samples whose nearest scan vertices may
   have changed);
4. score_fit: a fit still far from the scan (overall or around nose and eyes) is no face, and so is
   a poor rigid placement (over NO_FACE_POSE_SOFT_MM) that only an implausible shape can close; the
   shape's Mahalanobis distance against its chi-square 99.9 % limit gives ``plausible``.

No random draws anywhere: the same scan gives the same fit.
"""
from __future__ import annotations

import cv2
import numpy as np

from .face import rotation_matrix  # the runtime's one Rodrigues map

_MODEL_KEYS = ("mean", "shape_basis", "expression_basis", "jaw_weights", "jaw_hinge")


# ----------------------------------------------------------------------------- geometry helpers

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


class NearestNeighbours:
    """Exact k-nearest-neighbour search over a fixed point set (OpenCV FLANN single k-d tree with
    unlimited checks, which is exact and deterministic); distances recomputed in float64."""

    def __init__(self, points: np.ndarray):
        self.points = np.ascontiguousarray(points, np.float64)
        self._pts32 = np.ascontiguousarray(self.points, np.float32)
        # leaves of 32 points: exact either way; the tree builds faster and answers 10-20 % faster than with 10
        self._index = cv2.flann_Index(self._pts32, dict(algorithm=4, leaf_max_size=32))

    def query(self, queries: np.ndarray, k: int = 1):
        """(indices [Q,k], squared distances [Q,k]) sorted by distance."""
        q = np.asarray(queries, np.float64)
        k = min(k, len(self.points))
        idx, _ = self._index.knnSearch(np.ascontiguousarray(q, np.float32), k, params=dict(checks=-1))
        idx = idx.astype(np.int64).reshape(len(q), k)
        d2 = ((self.points[idx] - q[:, None, :]) ** 2).sum(-1)
        o = np.argsort(d2, axis=1, kind="stable")
        return np.take_along_axis(idx, o, 1), np.take_along_axis(d2, o, 1)


def closest_point_on_triangles(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray,
                               barycentric: bool = False):
    """Closest points on triangles (a, b, c) to points p (all [..., 3], broadcast); Ericson's region
    tests. With `barycentric`, also their barycentric coordinates [..., 3] (the export side interpolates
    with them); the points are the same either way (the C++ scan fit mirrors this arithmetic)."""
    ab, ac, ap = b - a, c - a, p - a

    def dot(x, y):                 # = (x * y).sum(-1), same summation order, without the slow reduce
        return x[..., 0] * y[..., 0] + x[..., 1] * y[..., 1] + x[..., 2] * y[..., 2]

    d1, d2 = dot(ab, ap), dot(ac, ap)
    bp = p - b
    d3, d4 = dot(ab, bp), dot(ac, bp)
    cp = p - c
    d5, d6 = dot(ab, cp), dot(ac, cp)
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2
    denom = va + vb + vc
    denom = np.where(np.abs(denom) < 1e-30, 1e-30, denom)
    v, w = vb / denom, vc / denom
    out = a + ab * v[..., None] + ac * w[..., None]                        # interior
    bary = np.stack([1 - v - w, v, w], -1) if barycentric else None
    eps = 1e-30

    def put(mask, val, bval):                  # bval: a thunk, so the scan fit pays nothing for it
        nonlocal out, bary
        if out.ndim == 2 and not barycentric:  # the scan fit's flat case: assign the masked rows only
            out[mask] = val[mask] if np.ndim(val) == 2 else val
            return
        out = np.where(mask[..., None], val, out)
        if barycentric:
            bary = np.where(mask[..., None], bval(), bary)

    # edges (assigned before vertices so vertex regions win)
    m_bc = (va <= 0) & ((d4 - d3) >= 0) & ((d5 - d6) >= 0)
    t_bc = (d4 - d3) / np.maximum((d4 - d3) + (d5 - d6), eps)
    put(m_bc, b + (c - b) * t_bc[..., None], lambda: np.stack([np.zeros_like(t_bc), 1 - t_bc, t_bc], -1))
    m_ac = (vb <= 0) & (d2 >= 0) & (d6 <= 0)
    t_ac = d2 / np.maximum(d2 - d6, eps)
    put(m_ac, a + ac * t_ac[..., None], lambda: np.stack([1 - t_ac, np.zeros_like(t_ac), t_ac], -1))
    m_ab = (vc <= 0) & (d1 >= 0) & (d3 <= 0)
    t_ab = d1 / np.maximum(d1 - d3, eps)
    put(m_ab, a + ab * t_ab[..., None], lambda: np.stack([1 - t_ab, t_ab, np.zeros_like(t_ab)], -1))
    put((d6 >= 0) & (d5 <= d6), c, lambda: np.array([0.0, 0.0, 1.0]))
    put((d3 >= 0) & (d4 <= d3), b, lambda: np.array([0.0, 1.0, 0.0]))
    put((d1 <= 0) & (d2 <= 0), a, lambda: np.array([1.0, 0.0, 0.0]))
    return (out, bary) if barycentric else out


def _closest_on_triangles_t(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """closest_point_on_triangles for coordinate-major arrays (p, a, b, c [3,C], contiguous rows; returns [3,C]):
    the same arithmetic in the same order, so the same points bit for bit, at a fraction of the cost (each
    region's formula evaluated on its own candidates only; the scan fit's hot loop)."""
    ab, ac = b - a, c - a
    ap = p - a
    d1 = ab[0] * ap[0] + ab[1] * ap[1] + ab[2] * ap[2]
    d2 = ac[0] * ap[0] + ac[1] * ap[1] + ac[2] * ap[2]
    bp = p - b
    d3 = ab[0] * bp[0] + ab[1] * bp[1] + ab[2] * bp[2]
    d4 = ac[0] * bp[0] + ac[1] * bp[1] + ac[2] * bp[2]
    cp = p - c
    d5 = ab[0] * cp[0] + ab[1] * cp[1] + ab[2] * cp[2]
    d6 = ac[0] * cp[0] + ac[1] * cp[1] + ac[2] * cp[2]
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2
    denom = va + vb + vc
    denom[np.abs(denom) < 1e-30] = 1e-30
    out = a + ab * (vb / denom) + ac * (vc / denom)                    # interior
    eps = 1e-30
    # edges, then vertices, in closest_point_on_triangles' precedence (a later region overwrites)
    e43, e56 = d4 - d3, d5 - d6
    i = np.flatnonzero((va <= 0) & (e43 >= 0) & (e56 >= 0))
    if len(i):
        bi = b[:, i]
        out[:, i] = bi + (c[:, i] - bi) * (e43[i] / np.maximum(e43[i] + e56[i], eps))
    i = np.flatnonzero((vb <= 0) & (d2 >= 0) & (d6 <= 0))
    if len(i):
        out[:, i] = a[:, i] + ac[:, i] * (d2[i] / np.maximum(d2[i] - d6[i], eps))
    i = np.flatnonzero((vc <= 0) & (d1 >= 0) & (d3 <= 0))
    if len(i):
        out[:, i] = a[:, i] + ab[:, i] * (d1[i] / np.maximum(d1[i] - d3[i], eps))
    for m, x in (((d6 >= 0) & (d5 <= d6), c), ((d3 >= 0) & (d4 <= d3), b), ((d1 <= 0) & (d2 <= 0), a)):
        i = np.flatnonzero(m)
        if len(i):
            out[:, i] = x[:, i]
    return out


def _sq_dist_t(q: np.ndarray, p: np.ndarray) -> np.ndarray:
    """|q - p|^2 per column of [3,C] arrays (summed x, y, z in that order, as the row-major code does)."""
    d = q - p
    return d[0] * d[0] + d[1] * d[1] + d[2] * d[2]


def closest_on_candidates(p: np.ndarray, vertices: np.ndarray, faces: np.ndarray, owner: np.ndarray,
                          face: np.ndarray, barycentric: bool = False):
    """Closest surface point per query over candidate (query, triangle) pairs: owner [C] the query row
    of each pair, sorted ascending and covering every row of p; face [C] its triangle. Returns (pick [P]
    the winning pair of each row, points [P,3], distances [P]) and, with `barycentric`, the points'
    barycentrics [P,3]. Ties go to the earlier pair. The one candidate search of ScanSurface and the
    export side's one surface query (anatomy.surface.SurfaceQuery)."""
    tri = vertices[faces[face]]                                         # [C, 3, 3]
    r = closest_point_on_triangles(p[owner], tri[:, 0], tri[:, 1], tri[:, 2], barycentric)
    q, bary = r if barycentric else (r, None)
    dq = q - p[owner]
    dist2 = dq[:, 0] * dq[:, 0] + dq[:, 1] * dq[:, 1] + dq[:, 2] * dq[:, 2]   # = (dq ** 2).sum(-1)
    # per point, the first candidate with the smallest distance (owner is sorted ascending, so each
    # point's candidates are one run: a segmented minimum, then the run's first pair reaching it)
    start = np.r_[0, np.nonzero(np.diff(owner))[0] + 1]
    best = np.minimum.reduceat(dist2, start)
    hit = np.nonzero(dist2 == np.repeat(best, np.diff(np.r_[start, len(owner)])))[0]
    pick = hit[np.r_[0, np.nonzero(np.diff(owner[hit]))[0] + 1]]
    out = pick, q[pick], np.sqrt(dist2[pick])
    return out + (bary[pick],) if barycentric else out


def boundary_vertices(faces: np.ndarray, n: int) -> np.ndarray:
    """[n] bool: open-boundary vertices, on an edge used by exactly one triangle."""
    f = np.asarray(faces, np.int64)
    a, b = f.T.ravel(), f[:, [1, 2, 0]].T.ravel()                      # the edges (0,1), (1,2), (2,0)
    key = np.sort(np.minimum(a, b) * n + np.maximum(a, b))
    single = np.ones(len(key), bool)                                    # keys that occur once
    same = key[1:] == key[:-1]
    single[1:] &= ~same
    single[:-1] &= ~same
    be = key[single]
    b = np.zeros(n, bool)
    b[be // n] = True
    b[be % n] = True
    return b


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
        self._bnd = np.zeros(len(v), bool)         # open-boundary vertices (meshes: found when first asked)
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
            used = np.zeros(len(v), bool)
            used[f.ravel()] = True
            self._ids = np.nonzero(used)[0]                               # = np.unique(f), without the sort
            self.nn = NearestNeighbours(v[self._ids])
            # coordinate-major copies for the candidate tests' gathers (np.take along rows)
            self._vt = np.ascontiguousarray(v.T)
            self._ft = np.ascontiguousarray(f.T)
            # vertex -> incident faces, padded with -1 (each vertex's in ascending face order)
            flat = f.ravel()
            # as compressed rows: vertex i's triangles are _vf_face[_vf_start[i]:][:_vf_count[i]], ascending: the
            # corners sorted by (vertex, triangle, corner), one sort of unique keys (= a stable argsort of flat)
            sb = int(len(f) - 1).bit_length() + 2
            if int(len(v) - 1).bit_length() + sb <= 62:
                tc = ((np.arange(len(f), dtype=np.int64) << 2)[:, None] | np.arange(3)).ravel()
                self._vf_face = (np.sort((flat << sb) | tc) & ((1 << sb) - 1)) >> 2
            else:
                self._vf_face = np.argsort(flat, kind="stable") // 3
            self._vf_count = np.bincount(flat, minlength=len(v))
            self._vf_start = np.r_[0, np.cumsum(self._vf_count)[:-1]]
            # boundary vertices: per vertex when first asked (the fit asks for a few thousand of them), or all at once
            # (boundary_vertices) for meshes with degenerate triangles
            self._bnd = None
            self._bknown = np.zeros(len(v), bool)
            self._bval = np.zeros(len(v), bool)
            self._degenerate = bool(((f[:, 0] == f[:, 1]) | (f[:, 1] == f[:, 2]) | (f[:, 0] == f[:, 2])).any())

    @property
    def vf(self) -> np.ndarray:
        """[M, max degree] vertex -> incident triangles (ascending), padded with -1."""
        if getattr(self, "_vf", None) is None:
            vert = np.repeat(np.arange(len(self.vertices)), self._vf_count)
            self._vf = -np.ones((len(self.vertices), max(int(self._vf_count.max()), 1)), np.int64)
            self._vf[vert, np.arange(len(vert)) - self._vf_start[vert]] = self._vf_face
        return self._vf

    def _incident(self, verts: np.ndarray):
        """The triangles around each of verts [N] (each vertex's ascending, vertex after vertex): (triangles [T],
        how many per vertex [N])."""
        lens = self._vf_count[verts]
        ends = np.cumsum(lens)
        pos = np.arange(int(ends[-1]) if len(ends) else 0) + np.repeat(self._vf_start[verts] - (ends - lens), lens)
        return self._vf_face[pos], lens

    @property
    def boundary(self) -> np.ndarray:
        """[M] bool: open-boundary vertices (meshes: on an edge used by exactly one triangle, boundary_vertices)."""
        if self._bnd is None:
            self._bnd = boundary_vertices(self.faces, len(self.vertices))
        return self._bnd

    @boundary.setter
    def boundary(self, value: np.ndarray) -> None:
        self._bnd = value

    def _boundary_of(self, verts: np.ndarray) -> np.ndarray:
        """boundary[verts], finding only the vertices not asked before: vertex v is on the open boundary when one of
        its neighbours w occurs once among the other two vertices of v's triangles (edge v-w in one triangle)."""
        if self._bnd is not None or self._degenerate:
            return self.boundary[verts]
        need = np.unique(verts[~self._bknown[verts]])
        if len(need):
            fl, lens = self._incident(need)
            grp = np.repeat(np.arange(len(need)), lens)
            tri = np.take(self.faces, fl, axis=0)                               # [T,3]
            vv = need[grp]
            o1 = np.where(tri[:, 0] == vv, tri[:, 1], tri[:, 0])                # the other two vertices
            o2 = np.where(tri[:, 2] == vv, tri[:, 1], tri[:, 2])
            key = np.sort(np.r_[grp * len(self.vertices) + o1, grp * len(self.vertices) + o2])
            once = np.ones(len(key), bool)
            same = key[1:] == key[:-1]
            once[1:] &= ~same
            once[:-1] &= ~same
            b = np.zeros(len(need), bool)
            b[key[once] // len(self.vertices)] = True
            self._bval[need] = b
            self._bknown[need] = True
        return self._bval[verts]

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
        owner, face = self.candidates(idx)
        pick, best, dist = self._closest_on(p, owner, face)
        # a closest point on the open boundary means the scan does not cover that model part
        on_b = self._boundary_of(idx[:, 0]) & (dist > 1e-9)
        if with_face:
            return best, dist, on_b, self._normals_of(face[pick]), face[pick]
        return best, dist, on_b, self._normals_of(face[pick])

    def candidates(self, idx: np.ndarray):
        """Candidate (row, triangle) pairs: the triangles around the scan vertices idx [P,k] (nearest first),
        each once per row at its first occurrence (the nearest vertex's triangles first, each vertex's in
        ascending index; equal distances go to the earlier pair). Returns (owner [C] ascending, face [C])."""
        face, lens = self._incident(idx.ravel())
        row = np.repeat(np.arange(len(idx)), lens.reshape(idx.shape).sum(1))
        # neighbouring vertices share triangles: test each triangle once per row, at its first
        # occurrence (the same pairs win as without the repeats: ties go to the earlier pair)
        first = np.unique(row * len(self.faces) + face, return_index=True)[1]   # first occurrences (stable)
        first.sort()
        return row[first], face[first]

    def _closest_on(self, p: np.ndarray, owner: np.ndarray, face: np.ndarray):
        """closest_on_candidates(p, vertices, faces, owner, face) for this mesh, the same numbers, coordinate-major."""
        pt = np.take(np.ascontiguousarray(p.T), owner, axis=1)
        ft = np.take(self._ft, face, axis=1)
        qt = _closest_on_triangles_t(pt, *(np.take(self._vt, ft[j], axis=1) for j in range(3)))
        dist2 = _sq_dist_t(qt, pt)
        start = np.r_[0, np.nonzero(np.diff(owner))[0] + 1]
        best = np.minimum.reduceat(dist2, start)
        hit = np.nonzero(dist2 == np.repeat(best, np.diff(np.r_[start, len(owner)])))[0]
        pick = hit[np.r_[0, np.nonzero(np.diff(owner[hit]))[0] + 1]]
        return pick, np.ascontiguousarray(np.take(qt, pick, axis=1).T), np.sqrt(dist2[pick])

    @property
    def used_vertices(self) -> np.ndarray:
        """Vertices that can carry a closest point (for meshes: those some triangle uses)."""
        return self.vertices if self._ids is None else self.nn.points          # nn.points = vertices[_ids]

    @property
    def face_normals(self) -> np.ndarray:
        if not hasattr(self, "_fn"):
            self._fn = self._normals_of(None)
        return self._fn

    def _normals_of(self, faces) -> np.ndarray:
        """Unit normals [k,3] of the triangles `faces` (None: all), as face_normals has them (the fit needs a few)."""
        if hasattr(self, "_fn") and faces is not None:
            return np.take(self._fn, faces, axis=0)
        ft = self._ft if faces is None else np.take(self._ft, faces, axis=1)
        a, b, c = (np.take(self._vt, ft[j], axis=1) for j in range(3))
        u, w = b - a, c - a
        # = np.cross(u, w) and np.linalg.norm, in their arithmetic order
        n = np.stack([u[1] * w[2] - u[2] * w[1], u[2] * w[0] - u[0] * w[2], u[0] * w[1] - u[1] * w[0]])
        ln = np.sqrt(n[0] * n[0] + n[1] * n[1] + n[2] * n[2])
        return np.ascontiguousarray((n / np.maximum(ln, 1e-30)).T)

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


class TrackedClosest:
    """ScanSurface.closest (meshes) for model samples that move a little at a time (the MAP fit's steps),
    with the same results, exactly. A sample searched at p0 keeps its 4 nearest scan vertices, the distance
    d5 of its 5th, and only the candidate triangles that can still hold its closest point; at p it is searched
    afresh unless it moved less than TRACK_SLACK_MM and its 3 nearest vertices provably stay the same set: the
    farthest of the kept three, at p, is nearer than the kept 4th and than d5 - |p - p0| (no vertex outside the
    kept 4 can be nearer than that), each with TRACK_MARGIN_MM to spare for the k-d tree's float32 distances.
    With the same 3 vertices the candidate triangles are the same, and one farther than best + 2 TRACK_SLACK_MM
    from p0 cannot be the closest (the winner is within best + |p - p0| of p). Equal distances go where
    ScanSurface.closest sends them: to the triangle of the nearest of the three vertices (now), then the lowest
    triangle index."""

    def __init__(self, surf: ScanSurface):
        if surf.faces is None or len(surf.nn.points) < 5:
            raise ValueError("TrackedClosest needs a mesh of at least 5 used vertices (else use ScanSurface.closest)")
        self.surf = surf
        self.p0 = self.d5 = self.nn4 = self.owner = self.face = self.inc = None
        self.refreshed = 0                                  # rows searched afresh (for benchmarks)

    def _refresh(self, p: np.ndarray, rows: np.ndarray) -> None:
        """Search rows afresh at p; their kept candidates' closest points at p are kept for this step's closest()
        (self._new: positions in the candidate arrays, points [3,C], squared distances)."""
        s = self.surf
        pr = p[rows]
        idx, d2 = s.nn.query(pr, 5)
        nn4 = np.take(s._ids, idx[:, :4])
        nn3 = nn4[:, :3]
        owner, face = s.candidates(nn3)
        prt = np.take(np.ascontiguousarray(pr.T), owner, axis=1)
        ft = np.take(s._ft, face, axis=1)
        qt = _closest_on_triangles_t(prt, *(np.take(s._vt, ft[j], axis=1) for j in range(3)))
        dq2 = _sq_dist_t(qt, prt)
        dist = np.sqrt(dq2)
        start = np.r_[0, np.nonzero(np.diff(owner))[0] + 1]
        best = np.minimum.reduceat(dist, start)
        keep = np.flatnonzero(dist <= (best + (2.0 * TRACK_SLACK_MM + 1e-9))[owner])
        owner, face, ft = owner[keep], face[keep], ft[:, keep]
        no3 = np.take(nn3, owner, axis=0)
        inc = (ft[0][:, None] == no3) | (ft[1][:, None] == no3) | (ft[2][:, None] == no3)   # [C,3] which of the three it touches
        owner = rows[owner]
        new_q, new_d2 = np.take(qt, keep, axis=1), dq2[keep]
        if self.p0 is None:
            self.p0, self.d5, self.nn4 = pr.copy(), np.sqrt(d2[:, 4]), nn4
            self.owner, self.face, self.inc = owner, face, inc
            self._new = (np.arange(len(owner)), new_q, new_d2)
        else:
            self.p0[rows], self.d5[rows], self.nn4[rows] = pr, np.sqrt(d2[:, 4]), nn4
            stay = np.ones(len(p), bool)
            stay[rows] = False
            old = np.flatnonzero(stay[self.owner])
            o = np.r_[self.owner[old], owner]
            order = np.argsort(o, kind="stable")                           # rows ascending
            self.owner = o[order]
            self.face = np.r_[self.face[old], face][order]
            self.inc = np.concatenate([self.inc[old], inc])[order]
            self._new = (np.flatnonzero(order >= len(old)), new_q, new_d2)   # the new ones keep their order
        self.refreshed += len(rows)

    def _kept_distances(self, p: np.ndarray) -> np.ndarray:
        dv = np.take(self.surf.vertices, self.nn4, axis=0) - p[:, None, :]
        return (dv ** 2).sum(-1)                                            # [P,4] squared

    def closest(self, points: np.ndarray):
        """As ScanSurface.closest(points) for a mesh: (points [P,3], distances [P], on_boundary [P], normals [P,3])."""
        p = np.asarray(points, np.float64)
        self._new = None
        if self.p0 is None or len(self.p0) != len(p):
            self.p0 = None
            self._refresh(p, np.arange(len(p)))
            d2 = self._kept_distances(p)
        else:
            dp = p - self.p0
            moved = np.sqrt(dp[:, 0] * dp[:, 0] + dp[:, 1] * dp[:, 1] + dp[:, 2] * dp[:, 2])
            d2 = self._kept_distances(p)
            c = np.sqrt(d2)
            c3 = c[:, :3].max(1)
            ok = (moved < TRACK_SLACK_MM) & (c3 < c[:, 3] - TRACK_MARGIN_MM) & (c3 < self.d5 - moved - TRACK_MARGIN_MM)
            stale = np.nonzero(~ok)[0]
            if len(stale):
                self._refresh(p, stale)
                dv = np.take(self.surf.vertices, self.nn4[stale], axis=0) - p[stale][:, None, :]
                d2[stale] = (dv ** 2).sum(-1)
        s = self.surf
        first = self.nn4[np.arange(len(p)), np.argmin(d2[:, :3], axis=1)]   # the nearest of the three now
        owner, face = self.owner, self.face
        # closest points on the candidates: those of rows just searched afresh are known (the same arithmetic at
        # the same p), the rest are computed here
        n = len(owner)
        pos, nq, nd2 = self._new if self._new is not None else (np.zeros(0, np.int64), np.zeros((3, 0)), np.zeros(0))
        if len(pos) == n:
            qt, dist2 = nq, nd2
        else:
            rest = np.ones(n, bool)
            rest[pos] = False
            ri = np.flatnonzero(rest)
            pt = np.take(np.ascontiguousarray(p.T), owner[ri], axis=1)
            ft = np.take(s._ft, face[ri], axis=1)
            q_r = _closest_on_triangles_t(pt, *(np.take(s._vt, ft[j], axis=1) for j in range(3)))
            qt, dist2 = np.empty((3, n)), np.empty(n)
            qt[:, ri], dist2[ri] = q_r, _sq_dist_t(q_r, pt)
            qt[:, pos], dist2[pos] = nq, nd2
        self._new = None
        start = np.r_[0, np.nonzero(np.diff(owner))[0] + 1]
        best = np.minimum.reduceat(dist2, start)
        pick = np.flatnonzero(dist2 == best[owner])
        if len(pick) > len(p):
            # equal distances: the candidate ScanSurface.candidates lists first wins, i.e. the lowest (rank of the
            # nearest of the three vertices it touches, as NearestNeighbours.query orders them now, triangle index)
            tie = np.zeros(len(p), bool)
            tie[owner[pick[np.nonzero(np.diff(owner[pick]) == 0)[0]]]] = True
            rows = np.flatnonzero(tie)
            rank = np.argsort(np.argsort(d2[rows, :3], axis=1, kind="stable"), axis=1)
            at = np.full(len(p), -1)
            at[rows] = np.arange(len(rows))
            cand = pick[tie[owner[pick]]]
            key = np.where(self.inc[cand], rank[at[owner[cand]]], 3).min(1) * len(s.faces) + face[cand]
            win = np.minimum.reduceat(key, np.r_[0, np.nonzero(np.diff(owner[cand]))[0] + 1])
            keep = np.ones(len(pick), bool)
            keep[np.flatnonzero(tie[owner[pick]])] = key == np.repeat(win, np.bincount(owner[cand])[rows])
            pick = pick[keep]                                               # one per row (faces unique per row)
        dist = np.sqrt(dist2[pick])
        on_b = s._boundary_of(first) & (dist > 1e-9)
        return np.ascontiguousarray(np.take(qt, pick, axis=1).T), dist, on_b, s._normals_of(face[pick])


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


# ----------------------------------------------------------------------------- registration helpers
# (used by the export side, cranio_export.registration; the scan fit does not use them)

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
    """Face samples (vertices, then triangle centroids) as an affine function of (shape, expression)
    for a given jaw angle.

    With W = diag(jaw_weights), samples S = B V and V = V0 + W (V0 - h)(Rj - I)^T, so
    S(c) = B V0 + (B W) V0 (Rj - I)^T - (B W 1) h^T (Rj - I)^T, and V0 is affine in c; the four
    products B·basis, BW·basis, B·mean, BW·mean are precomputed (B by indexing: centroids are the
    mean of three vertices) and each jaw angle costs 3x3 work."""

    def __init__(self, m: dict, basis: np.ndarray):
        w = m["jaw_weights"]
        f = m.get("faces")

        def samp(x):                                              # [..., V, 3] -> [..., P, 3]
            return x if f is None else np.concatenate([x, x[..., f, :].mean(-2)], -2)

        # [P,3,B]: the design's layout (Jacobian rows gathered by sample)
        self.b_t = np.ascontiguousarray(samp(basis).transpose(1, 2, 0))
        self.bw_t = np.ascontiguousarray(samp(basis * w[None, :, None]).transpose(1, 2, 0))
        self.jaw_rows = np.nonzero(np.abs(self.bw_t).sum((1, 2)) > 0)[0]    # samples the jaw moves
        self.bw_j = np.ascontiguousarray(self.bw_t[self.jaw_rows])           # [J,3,B]
        self.b_mean = samp(m["mean"])                             # [P,3]
        self.bw_mean = samp(m["mean"] * w[:, None])
        self.bw_one = samp(np.repeat(w[:, None], 3, 1))[:, 0]    # [P]
        self.hinge, self.axis = m["jaw_hinge"][0], m["jaw_hinge"][1]
        self._gram = None

    def gram(self, jaw: float) -> np.ndarray:
        """[B,B] sum over all samples of A_p^T A_p (A_p = design3's [3,B] block of sample p) at this jaw angle,
        from Gram matrices of the basis precomputed once: with A_p[r] = B_p[r] + sum_c d[c,r] BW_p[c],
        sum_p A_p^T A_p = G + T + T^T + sum_cc' (d d^T)[c,c'] K_cc', T = sum_rc d[c,r] M_rc,
        G = sum_pr B_p[r]^T B_p[r], M_rc = sum_p B_p[r]^T BW_p[c], K_cc' = sum_p BW_p[c]^T BW_p[c']."""
        if self._gram is None:
            nb = self.b_t.shape[2]
            b2 = self.b_t.reshape(-1, nb)
            bj = self.b_t[self.jaw_rows]
            mm = np.stack([np.stack([bj[:, r].T @ self.bw_j[:, c] for c in range(3)]) for r in range(3)])
            kk = np.stack([np.stack([self.bw_j[:, c].T @ self.bw_j[:, c2] for c2 in range(3)]) for c in range(3)])
            self._gram = (b2.T @ b2, mm, kk)
        g, mm, kk = self._gram
        d = (rotation_matrix(self.axis * jaw) - np.eye(3)).T
        tt = np.tensordot(d.T, mm, 2)
        return g + tt + tt.T + np.tensordot(d @ d.T, kk, 2)

    def jaw_difference(self, jaw1: float, jaw0: float, coef) -> np.ndarray:
        """S(jaw1) - S(jaw0) [P,3] at coefficients coef: only the jaw-weighted part moves,
        (BW c + BW mean - BW 1 h^T)(D1 - D0); O(P B) instead of two designs."""
        dd = (rotation_matrix(self.axis * jaw1) - rotation_matrix(self.axis * jaw0)).T
        j = self.jaw_rows                                          # elsewhere BW is 0: no motion
        x = self.bw_j @ np.asarray(coef, np.float64) + self.bw_mean[j] - self.bw_one[j, None] * self.hinge[None, :]
        out = np.zeros_like(self.b_mean)
        out[j] = x[:, 0:1] * dd[0] + x[:, 1:2] * dd[1] + x[:, 2:3] * dd[2]
        return out

    def design3(self, jaw: float, reuse: bool = False):
        """(A [P,3,B], b [P,3]) with samples = A @ c + b. With `reuse`, A is an array of this object's that the
        next such call overwrites (only its jaw-moved rows change: no copy of the whole design per step)."""
        d = (rotation_matrix(self.axis * jaw) - np.eye(3)).T
        # A[:, r] = B[:, r] + sum_c BW[:, c] d[c, r], over the jaw-weighted samples only (BW is 0 elsewhere)
        if reuse:
            if getattr(self, "_a3", None) is None:
                self._a3, self._b_j = self.b_t.copy(), self.b_t[self.jaw_rows]
            a = self._a3
            a[self.jaw_rows] = self._b_j + np.matmul(d.T, self.bw_j)
        else:
            a = self.b_t.copy()
            a[self.jaw_rows] += np.matmul(d.T, self.bw_j)
        b = self.b_mean + self.bw_mean @ d - self.bw_one[:, None] * (self.hinge @ d)[None, :]
        return a, b

    def design(self, jaw: float):
        """(A [P*3, B], b [P*3]) with samples = (A c + b).reshape(P, 3)."""
        a, b = self.design3(jaw)
        return a.reshape(-1, a.shape[2]), b.reshape(-1)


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



# ----------------------------------------------------------------------------- the fit, in steps
# (cpp_runtime/src/scan_fit.cc implements the same steps with the same constants; both are written
# plainly for their language: the agreement is numerical, see docs/runtime_cpp.md "Scan fit")

NO_FACE = "no face found in scan"


class NoFaceFound(ValueError):
    """The scan holds no face: degenerate point set, or no placement of the face model fits it."""

    def __init__(self, reason: str):
        super().__init__(f"{NO_FACE}: {reason}")
        self.reason = reason


# pose search: forward directions (Fibonacci sphere + the scan's principal axes, both signs) x rolls
POSE_DIRECTIONS = 64
POSE_ROLLS = 12
POSE_MODEL_POINTS = 160          # mean-face vertices scored per candidate (a fixed stride)
POSE_COARSE_STRIDE = 3          # of those, every 3rd ranks the candidates before ICP
POSE_VOXEL_MM = 4.0              # the coarse ranking queries one scan point per 4 mm voxel (far fewer, same ranking)
POSE_KEEP = 24                   # candidates that get a rigid ICP (8 are enough for faces, but on a sphere the
                                 # principal axes are arbitrary and Python and C++ would rank different 8)
POSE_ICP_ITERS = 8
FEATURE_RADIUS_MM = 45.0         # around the nose tip: nose, eye sockets, mouth (weight 3 in the score)
FEATURE_WEIGHT = 3.0
SCORE_CAP_MM = 10.0              # robust residual: distances truncated here (scalp, neck, clutter)
# refusal: a face fitted by the model (MAP) sits within a millimetre or two of a face scan; random points,
# spheres, boxes, hands leave several millimetres around the nose and eyes (benchmarks/results/scan_fit.md)
NO_FACE_POSE_MM = 3.5            # robust residual of the best rigid mean-face placement
# ... or a placement over NO_FACE_POSE_SOFT_MM that the fit can only close with an implausible shape (beyond the
# chi(K) 99.9 % limit): a box corner (3.6 mm, Mahalanobis 14) or a sphere (4.7, 21) against faces (1.0-2.1, 4-6)
NO_FACE_POSE_SOFT_MM = 2.8
NO_FACE_FIT_MM = 2.5             # robust residual of the final fit
NO_FACE_FEATURE_MM = 2.5         # median distance of the nose/eye samples after the fit
MIN_SPREAD_MM = (20.0, 8.0)      # second / third principal standard deviation of a face scan
# MAP fit: Gauss-Newton steps and the steps over which the prior relaxes from stiff (0.1) to its value
# (fewer, e.g. 24 / 6, leave the jaw of a low-poly head half-open: 13 mm p95 face error instead of 4.2)
MAP_ITERATIONS = 40
MAP_PRIOR_RAMP = 10.0
PLAUSIBLE_Z = 3.090232306167813  # 99.9 % one-sided normal quantile
# the MAP fit's closest points (TrackedClosest): a sample is searched afresh once it moved this far, or when its
# three nearest scan vertices could have changed (TRACK_MARGIN_MM: room for the k-d tree's float32 distances)
TRACK_SLACK_MM = 0.1
TRACK_MARGIN_MM = 1e-4


def fibonacci_directions(n: int) -> np.ndarray:
    """n unit vectors spread evenly over the sphere (golden-angle spiral): a fixed table."""
    i = np.arange(n, dtype=np.float64) + 0.5
    z = 1.0 - 2.0 * i / n
    r = np.sqrt(np.maximum(0.0, 1.0 - z * z))
    phi = np.pi * (3.0 - np.sqrt(5.0)) * i
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], 1)


def shape_plausibility(shape, z: float = PLAUSIBLE_Z):
    """(Mahalanobis distance of the shape coefficients, its limit): coefficients are in prior standard
    deviations, so the squared distance is chi-square with K degrees of freedom; the limit is its
    99.9 % quantile (Wilson-Hilferty), about 9.5 for K = 53."""
    s = np.asarray(shape, np.float64).ravel()
    k = float(len(s))
    q = k * (1.0 - 2.0 / (9.0 * k) + z * np.sqrt(2.0 / (9.0 * k))) ** 3
    return float(np.sqrt(s @ s)), float(np.sqrt(q))


def check_scan_spread(points: np.ndarray) -> None:
    """Refuse point sets no face scan can be: nearly collinear or nearly planar (principal spreads)."""
    c = points - points.mean(0)
    sd = np.sqrt(np.maximum(np.linalg.eigvalsh(c.T @ c / len(c)), 0.0))[::-1]
    if sd[1] < MIN_SPREAD_MM[0]:
        raise NoFaceFound(f"the points are nearly collinear (spread {sd[0]:.3g} x {sd[1]:.3g} x {sd[2]:.3g} mm, "
                          f"a face needs >= {MIN_SPREAD_MM[0]:g} mm across its second axis)")
    if sd[2] < MIN_SPREAD_MM[1]:
        raise NoFaceFound(f"the points are nearly planar (spread {sd[0]:.3g} x {sd[1]:.3g} x {sd[2]:.3g} mm, "
                          f"a face is >= {MIN_SPREAD_MM[1]:g} mm deep)")


def robust_score(dist: np.ndarray, weights: np.ndarray) -> float:
    """Weighted mean of distances truncated at SCORE_CAP_MM (a model sample off the scan costs the cap)."""
    return float((weights * np.minimum(dist, SCORE_CAP_MM)).sum() / weights.sum())


class PoseModel:
    """What the pose search needs of the face model: a fixed stride of mean-face vertices, their
    weights (nose/eye region heavier), the nose tip, the model's forward (+z) and up (+y) axes."""

    def __init__(self, m: dict):
        mean = m["mean"]
        step = max(1, len(mean) // POSE_MODEL_POINTS)
        self.points = mean[::step]
        self.nose = mean[int(np.argmax(mean[:, 2]))]           # head frame: +z forward, +y up
        near = np.linalg.norm(self.points - self.nose, axis=1) <= FEATURE_RADIUS_MM
        self.weights = np.where(near, FEATURE_WEIGHT, 1.0)


def voxel_subset(points: np.ndarray, size: float) -> np.ndarray:
    """Indices (ascending) of the first point in each occupied cube of side `size` (grid from the points'
    minimum): a fixed, deterministic thinning of a dense scan."""
    key = np.floor((points - points.min(0)) / size).astype(np.int64)
    dims = key.max(0) + 1
    flat = (key[:, 0] * dims[1] + key[:, 1]) * dims[2] + key[:, 2]
    cells = int(np.prod(dims))
    if cells > 4 * len(points) + 1_000_000:
        return np.sort(np.unique(flat, return_index=True)[1])
    first = np.full(cells, len(points), np.int64)                       # each cell's lowest point index, no sort
    np.minimum.at(first, flat, np.arange(len(points)))
    return np.sort(first[first < len(points)])


def near_points(points: np.ndarray, queries: np.ndarray, radius: float, max_cells: int = 4_000_000) -> np.ndarray:
    """Indices of the queries that may have a point within `radius` (all that do, and some that do not): those
    whose cell of a `radius` grid over the points has an occupied cell among its 27 neighbours. Every query
    when the grid would exceed max_cells."""
    lo = points.min(0) - radius
    dims = np.floor((points.max(0) + radius - lo) / radius).astype(np.int64) + 1
    if np.prod(dims) > max_cells:
        return np.arange(len(queries))
    occ = np.zeros(dims + 2, bool)                                      # one empty cell of padding all round
    cell = np.floor((points - lo) / radius).astype(np.int64) + 1
    occ[cell[:, 0], cell[:, 1], cell[:, 2]] = True
    grown = occ.copy()                                                  # dilate by one cell (27-neighbourhood)
    for ax in range(3):
        g = grown.copy()
        sl = [slice(None)] * 3
        sl[ax] = slice(1, None)
        lo_sl = [slice(None)] * 3
        lo_sl[ax] = slice(None, -1)
        g[tuple(sl)] |= grown[tuple(lo_sl)]
        g[tuple(lo_sl)] |= grown[tuple(sl)]
        grown = g
    q = np.floor((queries - lo) / radius).astype(np.int64) + 1
    inside = ((q >= 0) & (q < dims + 2)).all(1)
    hit = np.zeros(len(queries), bool)
    qi = q[inside]
    hit[np.nonzero(inside)[0]] = grown[qi[:, 0], qi[:, 1], qi[:, 2]]
    return np.nonzero(hit)[0]


def _argmax_projection(dirs: np.ndarray, points: np.ndarray, chunk: int = 4096) -> np.ndarray:
    """np.argmax(dirs @ points.T, axis=1) (the first point of largest projection per direction), in chunks of
    points that stay in cache (the whole [D,M] product is memory-bound on a dense scan)."""
    best_v = np.full(len(dirs), -np.inf)
    best_i = np.zeros(len(dirs), np.int64)
    rows = np.arange(len(dirs))
    for j in range(0, len(points), chunk):
        x = dirs @ points[j:j + chunk].T
        a = np.argmax(x, axis=1)
        v = x[rows, a]
        up = v > best_v                                     # strictly: ties stay with the earlier point
        best_v[up], best_i[up] = v[up], a[up] + j
    return best_i


def pose_candidates(points: np.ndarray, pm: PoseModel):
    """Deterministic (R, t) head -> scan starts: for each forward direction f (Fibonacci table plus the
    scan's principal axes, both signs) and each of POSE_ROLLS up directions around it, the model's
    nose tip on the scan's most extreme point along f (a nose tip is the most anterior point of a face).
    Returns (rotations [C,3,3], translations [C,3]), direction-major, roll-minor."""
    c = points - points.mean(0)
    axes = np.linalg.eigh(c.T @ c)[1]
    dirs = np.concatenate([fibonacci_directions(POSE_DIRECTIONS), axes.T, -axes.T], 0)
    support = points[_argmax_projection(dirs, points)]              # [D,3]
    a = axes[:, np.argmin(np.abs(dirs @ axes), axis=1)].T          # [D,3] the principal axis most across f
    u0 = a - (a * dirs).sum(1, keepdims=True) * dirs
    u0 /= np.linalg.norm(u0, axis=1, keepdims=True)
    w0 = np.cross(dirs, u0)
    ang = 2.0 * np.pi * np.arange(POSE_ROLLS) / POSE_ROLLS
    up = np.cos(ang)[None, :, None] * u0[:, None] + np.sin(ang)[None, :, None] * w0[:, None]   # [D,R,3]
    f = np.broadcast_to(dirs[:, None], up.shape)
    rots = np.stack([np.cross(up, f), up, f], -1).reshape(-1, 3, 3)   # columns: head x, y, z in the scan
    ts = np.repeat(support, POSE_ROLLS, 0) - rots @ pm.nose
    return rots, ts


def rigid_icp(pm: PoseModel, nn: NearestNeighbours, rot, t, iters: int):
    """Weighted point-to-point ICP of the mean face onto the scan points; pairs beyond
    max(2.5 x median, 3 mm) are dropped each iteration. Returns (R, t)."""
    r, tt = rigid_icp_batch(pm, nn, np.asarray(rot, np.float64)[None], np.asarray(t, np.float64)[None], iters)
    return r[0], tt[0]


def rigid_icp_batch(pm: PoseModel, nn: NearestNeighbours, rots: np.ndarray, ts: np.ndarray, iters: int):
    """rigid_icp for C starts at once (rotations [C,3,3], translations [C,3]; one k-d tree query per
    iteration for all of them): each start's iterations are its own, and a start whose pairs fall below 3
    stops there. Returns (rotations [C,3,3], translations [C,3])."""
    src = pm.points
    rots, ts = rots.copy(), ts.copy()
    c, n = len(rots), len(src)
    live = np.ones(c, bool)
    for _ in range(iters):
        idx, d2 = nn.query((np.einsum("cij,pj->cpi", rots, src) + ts[:, None, :]).reshape(-1, 3))
        d = np.sqrt(d2[:, 0]).reshape(c, n)
        w = pm.weights * (d <= np.maximum(2.5 * np.median(d, axis=1), 3.0)[:, None])
        live &= (w > 0).sum(1) >= 3
        if not live.any():
            break
        dst = nn.points[idx[:, 0]].reshape(c, n, 3)
        # weighted Umeyama without scale per start (similarity_procrustes, batched)
        wn = w / np.where(live, w.sum(1), 1.0)[:, None]
        ms = wn @ src
        md = np.einsum("cn,cnk->ck", wn, dst)
        cov = np.einsum("cni,cnj->cij", (dst - md[:, None]) * wn[:, :, None], src[None] - ms[:, None])
        u, _, vt = np.linalg.svd(cov)
        sgn = np.where(np.linalg.det(u) * np.linalg.det(vt) < 0, -1.0, 1.0)
        u[:, :, 2] *= sgn[:, None]
        rot = u @ vt
        rots[live] = rot[live]
        ts[live] = (md - np.einsum("cij,cj->ci", rot, ms))[live]
    return rots, ts


def pose_search(surf: ScanSurface, pm: PoseModel):
    """Global rigid placement of the mean face, not fooled by shape freedom (there is none here):
    every candidate scored by the robust residual against a voxel thinning of the scan's points, the POSE_KEEP best get a
    rigid ICP and are re-scored against the surface. Returns (R, t, score mm), lowest score first
    (ties: the earlier candidate)."""
    nn = surf.nn
    rots, ts = pose_candidates(surf.used_vertices, pm)                   # [C,3,3], [C,3]
    # coarse scores on every POSE_COARSE_STRIDE-th pose point: most candidates are far off and cheap to rank
    pts, wts = pm.points[::POSE_COARSE_STRIDE], pm.weights[::POSE_COARSE_STRIDE]
    # against a voxel thinning of the scan: a query far from the surface (most candidates) costs a
    # dense k-d tree dearly, and the ranking needs no sub-voxel distances
    used = surf.used_vertices
    coarse_nn = NearestNeighbours(used[voxel_subset(used, POSE_VOXEL_MM)])
    moved = (np.einsum("cij,pj->cpi", rots, pts) + ts[:, None, :]).reshape(-1, 3)   # one k-d tree query for all
    d = np.full(len(moved), SCORE_CAP_MM)
    near = near_points(coarse_nn.points, moved, SCORE_CAP_MM)           # the rest are capped anyway
    d[near] = np.sqrt(coarse_nn.query(moved[near])[1][:, 0])
    coarse = (np.minimum(d.reshape(len(rots), -1), SCORE_CAP_MM) * wts).sum(1) / wts.sum()
    keep = np.argsort(coarse, kind="stable")[:POSE_KEEP]
    rs, tt = rigid_icp_batch(pm, nn, rots[keep], ts[keep], POSE_ICP_ITERS)
    # the kept starts re-scored against the surface, in one closest-point query (rows are independent)
    d = surf.closest((np.einsum("cij,pj->cpi", rs, pm.points) + tt[:, None, :]).reshape(-1, 3))[1]
    d = d.reshape(len(keep), -1)
    best = sorted((robust_score(d[j], pm.weights), int(i), rs[j], tt[j]) for j, i in enumerate(keep))
    return best[0][2], best[0][3], best[0][0]


class MapFit:
    """Shape, expression, jaw and pose by Gauss-Newton on the posterior: point-to-plane residuals (plus
    a small point-to-point term) of the model's samples against the scan, and the Gaussian prior of the
    coefficients (their squared Mahalanobis distance). Only model-to-scan pairs count, so scalp, ears
    and neck of a head scan never pull the mask; pairs farther than an adaptive threshold or landing
    on the scan's open boundary are dropped. The data term is normalised to `effective_samples`
    independent observations (neighbouring samples of one surface are not independent), so the prior
    keeps its weight whatever the model's sampling density."""

    def __init__(self, m: dict, surf: ScanSurface, *, shape_prior=1.0, expression_prior=1.0, noise_mm=1.0,
                 fit_expression=True, fit_jaw=True, jaw_range=(-0.1, 0.6), point_weight=0.1, tol=1e-3,
                 shape_limit=4.0, expression_range=(-1.0, 1.5), effective_samples=400.0):
        self.m, self.surf = m, surf
        self.k, self.e = m["shape_basis"].shape[0], m["expression_basis"].shape[0]
        basis = np.concatenate([m["shape_basis"], m["expression_basis"]], 0)
        self.nb = len(basis)
        self.lin = _LinearFace(m, basis)
        active = np.r_[np.ones(self.k, bool), np.full(self.e, bool(fit_expression))]
        self.ia = np.nonzero(active)[0]
        prior = np.r_[np.full(self.k, shape_prior), np.full(self.e, expression_prior)]
        self.prior_a = prior[self.ia]
        self.lo = np.r_[np.full(self.k, -shape_limit), np.full(self.e, expression_range[0])][self.ia]
        self.hi = np.r_[np.full(self.k, shape_limit), np.full(self.e, expression_range[1])][self.ia]
        self.fit_jaw, self.jaw_range = fit_jaw, jaw_range
        self.noise_mm, self.point_weight, self.tol = noise_mm, point_weight, tol
        self.effective_samples = effective_samples
        self.n_pose = 6 + int(fit_jaw)
        # meshes: the steps' closest points tracked between steps (exactly ScanSurface.closest, cheaper)
        self.tracker = TrackedClosest(surf) if surf.faces is not None and len(surf.nn.points) >= 5 else None
        self.closest = self.tracker.closest if self.tracker is not None else surf.closest

    def samples(self, jaw, coef):
        a, b = self.lin.design(jaw)
        return (a @ coef + b).reshape(-1, 3)

    def step(self, rot, t, jaw, coef, it):
        """One Gauss-Newton step; returns the new state and the largest parameter change."""
        a3, b3 = self.lin.design3(jaw, reuse=True)                          # [P,3,B], [P,3]
        samp = a3 @ coef + b3                                               # head frame
        moved = samp @ rot.T + t
        q, dist, on_b, nrm = self.closest(moved)
        thr = max(3.0 * np.median(dist), 2.0 * self.noise_mm if it > 3 else 10.0)
        inl = (dist <= thr) & ~on_b
        u = np.nonzero(inl)[0]
        if len(u) < 10:
            raise NoFaceFound("the face model lost the scan (fewer than 10 model samples near it)")
        wv = min(1.0, self.effective_samples / len(u)) / self.noise_mm ** 2
        # Jacobian of the moved points wrt (omega, dt, [djaw], dc), moved = R (x + omega x x) + t: R J with
        # J = [-[x]_x, R^T, dS/djaw, A] in the head frame. |R v| = |v|, and a point-to-plane row is
        # n^T R J = (R^T n)^T J, so the normal equations need no rotated Jacobian. The pose columns (jp6) and the
        # coefficient columns (A) are kept apart: the point-to-point term's A^T A block is the whole model's
        # (from precomputed Gram matrices, _LinearFace.gram) less that of the samples left out.
        x = samp[u]
        npo = self.n_pose
        n = npo + len(self.ia)
        jpo = np.zeros((len(u), 3, npo))
        jpo[:, 0, 1], jpo[:, 0, 2] = x[:, 2], -x[:, 1]
        jpo[:, 1, 0], jpo[:, 1, 2] = -x[:, 2], x[:, 0]
        jpo[:, 2, 0], jpo[:, 2, 1] = x[:, 1], -x[:, 0]
        jpo[:, :, 3:6] = rot.T
        if self.fit_jaw:
            eps = 1e-3
            jpo[:, :, 6] = self.lin.jaw_difference(jaw + eps, jaw - eps, coef)[u] / (2 * eps)
        full = len(self.ia) == self.nb
        aa = a3 if full else a3[:, :, self.ia]
        au = np.take(aa, u, axis=0)                                         # [U,3,B]
        res = moved[u] - q[u]
        nh = nrm[u] @ rot                                                   # R^T n, as rows
        rh = res @ rot                                                      # R^T res
        jp = np.empty((len(u), n))                                          # point-to-plane rows
        jp[:, :npo] = np.einsum("pk,pki->pi", nh, jpo)
        jp[:, npo:] = np.einsum("pk,pkb->pb", nh, au)
        rp = nh[:, 0] * rh[:, 0] + nh[:, 1] * rh[:, 1] + nh[:, 2] * rh[:, 2]
        j2, a2, r2 = jpo.reshape(-1, npo), au.reshape(-1, len(self.ia)), rh.reshape(-1)
        out = np.nonzero(~inl)[0]
        ao = np.take(aa, out, axis=0).reshape(-1, len(self.ia))
        gram = self.lin.gram(jaw)
        h2 = np.empty((n, n))
        h2[:npo, :npo] = j2.T @ j2
        h2[:npo, npo:] = j2.T @ a2
        h2[npo:, :npo] = h2[:npo, npo:].T
        h2[npo:, npo:] = (gram if full else gram[np.ix_(self.ia, self.ia)]) - ao.T @ ao
        h = wv * (jp.T @ jp + self.point_weight * h2)
        g = wv * (jp.T @ rp + self.point_weight * np.r_[j2.T @ r2, a2.T @ r2])
        # coarse to fine: a stiff prior for the first iterations lets pose and jaw settle first
        pa = self.prior_a * min(1.0, 0.1 + it / MAP_PRIOR_RAMP)
        n = self.n_pose
        h[n:, n:] += np.diag(1.0 / pa ** 2)
        g[n:] += coef[self.ia] / pa ** 2
        h += 1e-6 * np.diag(np.diag(h)) + 1e-9 * np.eye(len(h))
        st = -np.linalg.solve(h, g)
        rot = rot @ rotation_matrix(st[:3])
        t = t + st[3:6]
        if self.fit_jaw:
            jaw = float(np.clip(jaw + st[6], *self.jaw_range))
        coef = coef.copy()
        # the range the model was built for: identity within +-4 SD, expressions -1 .. 1.5
        coef[self.ia] = np.clip(coef[self.ia] + st[n:], self.lo, self.hi)
        return rot, t, jaw, coef, float(np.abs(st).max())

    def run(self, rot, t, jaw, coef, iterations):
        for it in range(iterations):
            rot, t, jaw, coef, change = self.step(rot, t, jaw, coef, it)
            if change < self.tol:
                break
        return rot, t, jaw, coef


def score_fit(fit: MapFit, pm_weights_full: np.ndarray, rot, t, jaw, coef) -> dict:
    """Final residuals of the fitted face: robust score (as the pose search's), inliers, feature
    (nose/eyes) median distance, mean inlier distance."""
    samp = fit.samples(jaw, coef) @ rot.T + t
    _, dist, on_b, _ = fit.closest(samp)                 # = fit.surf.closest(samp), from the steps' tracked search
    inl = (dist <= max(3.0 * np.median(dist), 2.0 * fit.noise_mm)) & ~on_b
    feat = pm_weights_full > 1.0
    return {"score_mm": robust_score(dist, pm_weights_full), "inliers": inl,
            "residual_mm": float(dist[inl].mean()) if inl.any() else float("nan"),
            "feature_mm": float(np.median(dist[feat])), "inlier_fraction": float(inl.mean())}


def _sample_weights(m: dict, nose: np.ndarray) -> np.ndarray:
    """Score weights of the fit's samples (vertices, then triangle centroids) on the mean face."""
    s = _LinearFace(m, m["shape_basis"][:0]).b_mean
    return np.where(np.linalg.norm(s - nose, axis=1) <= FEATURE_RADIUS_MM, FEATURE_WEIGHT, 1.0)


def fit_face_to_scan(scan_vertices, scan_faces, face_model: dict, *, units="mm", iterations: int = MAP_ITERATIONS,
                     init=None, **options) -> dict:
    """Fit shape, expression, jaw and a rigid placement (head -> scan) to a face or head scan.

    scan_vertices [M,3] in `units` (see scan_units_to_mm), scan_faces [F,3] or None (point cloud);
    face_model: dict with mean, shape_basis, expression_basis, jaw_weights, jaw_hinge (optionally
    faces: extra samples at triangle centroids). Steps: (1) refuse degenerate point sets;
    (2) pose_search: the mean face placed rigidly over a fixed candidate table; (3) MapFit from that
    pose; (4) score_fit: refuse when no face fits, judge the shape's plausibility. The scale is fixed
    by the units (a free scale is confounded with face size). ``init`` = (rotation [3,3], translation
    [3] scan units) head -> scan skips the pose search. `options` go to MapFit.

    Raises NoFaceFound (a ValueError) with the reason when the scan holds no face. Returns dict(shape
    [K], expression [E], jaw [1], rotation [3,3], translation [3] scan units, scale (scan units per
    mm), residual_mm, inlier_fraction, vertices [V,3] in the scan frame and units, pose_score_mm,
    score_mm, feature_mm, mahalanobis, mahalanobis_limit, plausible)."""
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
    check_scan_spread(surf.used_vertices)
    pm = PoseModel(m)
    if init is None:
        rot, t, pose_score = pose_search(surf, pm)
        if pose_score > NO_FACE_POSE_MM:
            raise NoFaceFound(f"the best placement of the mean face leaves a robust residual of {pose_score:.3g} mm "
                              f"(a face scan leaves < {NO_FACE_POSE_MM:g} mm)")
    else:
        rot, t = np.asarray(init[0], np.float64), np.asarray(init[1], np.float64) * mm
        if rot.shape != (3, 3) or t.shape != (3,) or abs(np.linalg.det(rot) - 1) > 1e-3:
            raise ValueError("init must be (rotation [3,3], translation [3]) head -> scan")
        rot, t = rigid_icp(pm, surf.nn, rot, t, POSE_ICP_ITERS)
        pose_score = robust_score(surf.closest(pm.points @ rot.T + t)[1], pm.weights)
    fit = MapFit(m, surf, **options)
    rot, t, jaw, coef = fit.run(rot, t, 0.0, np.zeros(fit.nb), iterations)
    sc = score_fit(fit, _sample_weights(m, pm.nose), rot, t, jaw, coef)
    if sc["score_mm"] > NO_FACE_FIT_MM or sc["feature_mm"] > NO_FACE_FEATURE_MM:
        raise NoFaceFound(f"the fitted face model stays {sc['score_mm']:.3g} mm from the scan ({sc['feature_mm']:.3g} mm "
                          f"around the nose and eyes; a face scan: < {NO_FACE_FIT_MM:g} and < {NO_FACE_FEATURE_MM:g} mm)")
    k = fit.k
    dist, limit = shape_plausibility(coef[:k])
    if pose_score > NO_FACE_POSE_SOFT_MM and dist > limit:
        raise NoFaceFound(f"the best placement of the mean face leaves a robust residual of {pose_score:.3g} mm (a face "
                          f"scan leaves < {NO_FACE_POSE_SOFT_MM:g} mm) and fitting the scan takes an implausible shape "
                          f"(Mahalanobis distance {dist:.3g}, limit {limit:.3g})")
    verts = decode_face(m, coef[:k], coef[k:], jaw)
    return {
        "shape": coef[:k].astype(np.float32),
        "expression": coef[k:].astype(np.float32),
        "jaw": np.array([jaw], np.float32),
        "rotation": rot,
        "translation": t / mm,
        "scale": float(1.0 / mm),
        "residual_mm": sc["residual_mm"],
        "inlier_fraction": sc["inlier_fraction"],
        "vertices": (verts @ rot.T + t) / mm,
        "pose_score_mm": float(pose_score),
        "score_mm": sc["score_mm"],
        "feature_mm": sc["feature_mm"],
        "mahalanobis": dist,
        "mahalanobis_limit": limit,
        "plausible": bool(dist <= limit),
    }
