"""Point-to-surface queries on triangle meshes (vectorised numpy, KD-tree candidate triangles)."""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree


def vertex_triangles(faces: np.ndarray, n_vertices: int) -> np.ndarray:
    """[V, m] triangle ids incident to each vertex, padded with -1."""
    f = np.asarray(faces)
    vt = np.concatenate([f[:, 0], f[:, 1], f[:, 2]])
    tid = np.tile(np.arange(len(f)), 3)
    order = np.argsort(vt, kind="stable")
    vt, tid = vt[order], tid[order]
    counts = np.bincount(vt, minlength=n_vertices)
    m = counts.max()
    out = np.full((n_vertices, m), -1, np.int64)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    col = np.arange(len(vt)) - starts[vt]
    out[vt, col] = tid
    return out


def boundary_vertices(faces: np.ndarray, n: int) -> np.ndarray:
    """[n] bool: vertices on an open border (an edge used by one triangle only)."""
    e = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    u, c = np.unique(e, axis=0, return_counts=True)
    b = np.zeros(n, bool)
    b[u[c == 1].ravel()] = True
    return b


def wound_anterior(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Triangles of a face mask [F,3] int64, wound so that its vertex normals point anterior (+z in
    the head frame) on average, i.e. out of the head."""
    f = np.asarray(faces, np.int64)
    if vertex_normals(np.asarray(vertices, np.float64), f)[np.unique(f), 2].mean() < 0:
        f = f[:, ::-1]
    return np.ascontiguousarray(f)


def face_normals(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


def vertex_normals(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """Area-weighted vertex normals [V,3]."""
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    out = np.zeros_like(v, dtype=np.float64)
    for k in range(3):
        np.add.at(out, f[:, k], n)
    return out / np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-12)


def closest_on_triangles(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray):
    """Closest points on triangles (a,b,c) to points p (all [..,3]); returns (points, barycentric [..,3]).

    Ericson, Real-Time Collision Detection, 5.1.5 (region tests), vectorised.
    """
    ab, ac, ap = b - a, c - a, p - a
    d1 = (ab * ap).sum(-1)
    d2 = (ac * ap).sum(-1)
    bp = p - b
    d3 = (ab * bp).sum(-1)
    d4 = (ac * bp).sum(-1)
    cp = p - c
    d5 = (ab * cp).sum(-1)
    d6 = (ac * cp).sum(-1)
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2
    denom = va + vb + vc
    denom = np.where(np.abs(denom) < 1e-18, 1e-18, denom)
    v = vb / denom
    w = vc / denom
    bary = np.stack([1 - v - w, v, w], -1)
    # edge and vertex regions (later assignments take precedence in this order)
    def setb(mask, val):
        bary[mask] = val[mask] if val.ndim == bary.ndim else val

    t_bc = (d4 - d3) / np.where(np.abs((d4 - d3) + (d5 - d6)) < 1e-18, 1e-18, (d4 - d3) + (d5 - d6))
    m = (va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0)
    setb(m, np.stack([np.zeros_like(t_bc), 1 - t_bc, t_bc], -1))
    t_ac = d2 / np.where(np.abs(d2 - d6) < 1e-18, 1e-18, d2 - d6)
    m = (vb <= 0) & (d2 >= 0) & (d6 <= 0)
    setb(m, np.stack([1 - t_ac, np.zeros_like(t_ac), t_ac], -1))
    t_ab = d1 / np.where(np.abs(d1 - d3) < 1e-18, 1e-18, d1 - d3)
    m = (vc <= 0) & (d1 >= 0) & (d3 <= 0)
    setb(m, np.stack([1 - t_ab, t_ab, np.zeros_like(t_ab)], -1))
    one = np.ones_like(d1)
    zero = np.zeros_like(d1)
    setb((d6 >= 0) & (d5 <= d6), np.stack([zero, zero, one], -1))
    setb((d3 >= 0) & (d4 <= d3), np.stack([zero, one, zero], -1))
    setb((d1 <= 0) & (d2 <= 0), np.stack([one, zero, zero], -1))
    q = bary[..., :1] * a + bary[..., 1:2] * b + bary[..., 2:] * c
    return q, bary


class SurfaceQuery:
    """Closest points on one triangle mesh for many query points.

    Candidates: the triangles incident to the k nearest mesh vertices of each query. Exact when
    the closest triangle touches one of those vertices; otherwise the distance found is an
    overestimate (tests: >= 90 % exact and < 1 mm off on the coarse test template; on the full
    template with its ~4-6 mm isotropic triangles misses are rarer).
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, k: int = 8, vt: np.ndarray | None = None,
                 vn: np.ndarray | None = None):
        self.v = np.asarray(vertices, np.float64)
        self.f = np.asarray(faces, np.int64)
        self.k = k
        self.tree = cKDTree(self.v)
        self.vt = vertex_triangles(self.f, len(self.v)) if vt is None else vt
        self.vn = vertex_normals(self.v, self.f) if vn is None else vn

    def closest(self, p: np.ndarray):
        """(closest points [N,3], distance [N], triangle id [N], barycentric [N,3], signed distance [N]).

        The sign is positive outside (along the interpolated vertex normal at the closest point).
        """
        p = np.asarray(p, np.float64)
        n = len(p)
        _, nn = self.tree.query(p, k=self.k)
        # flat (query, triangle) candidate pairs, padding dropped (duplicates are harmless)
        cand = self.vt[nn].reshape(n, -1)
        qi = np.repeat(np.arange(n), cand.shape[1])
        ti = cand.ravel()
        ok = ti >= 0
        qi, ti = qi[ok], ti[ok]
        tri = self.f[ti]
        q, bary = closest_on_triangles(p[qi], self.v[tri[:, 0]], self.v[tri[:, 1]], self.v[tri[:, 2]])
        d = np.linalg.norm(q - p[qi], axis=1)
        # per query: the candidate with the smallest distance
        order = np.lexsort((d, qi))
        first = order[np.concatenate([[0], np.nonzero(np.diff(qi[order]))[0] + 1])]
        qb, bb, tb, dist = q[first], bary[first], ti[first], d[first]
        nrm = (bb[:, :, None] * self.vn[self.f[tb]]).sum(1)
        sign = np.sign(((p - qb) * nrm).sum(-1))
        return qb, dist, tb, bb, sign * dist

    def inside(self, p: np.ndarray) -> np.ndarray:
        """Exact inside test [N] bool: generalised winding number > 1/2 (libigl's, via gpytoolbox).

        The interpolated-normal sign of :meth:`closest` errs at rims and holes (nasal aperture, orbit
        margins, tooth crowns) in both directions, and ray parity is wrong where the closed shells
        overlap (teeth in their sockets, the template's crossing thin plates); the winding number is
        right for both."""
        import gpytoolbox

        return gpytoolbox.winding_number(np.asarray(p, np.float64), self.v, self.f) > 0.5

    def signed_distance(self, p: np.ndarray) -> np.ndarray:
        """Distance to the surface, negative inside (:meth:`inside`)."""
        d = self.closest(p)[1]
        return np.where(self.inside(p), -d, d)

