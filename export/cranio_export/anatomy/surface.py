"""Point-to-surface queries on triangle meshes (vectorised numpy, KD-tree candidate triangles)."""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from cranio.mesh import vertex_normals
# boundary_vertices is re-exported: skin, validate and clearance import it from here
from cranio.scan_fit import boundary_vertices, closest_point_on_triangles  # noqa: F401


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


def wound_anterior(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Triangles of a face mask [F,3] int64, wound so that its vertex normals point anterior (+z in
    the head frame) on average, i.e. out of the head."""
    f = np.asarray(faces, np.int64)
    if vertex_normals(np.asarray(vertices, np.float64), f)[np.unique(f), 2].mean() < 0:
        f = f[:, ::-1]
    return np.ascontiguousarray(f)


def _closest_barycentric(p: np.ndarray, vertices: np.ndarray, faces: np.ndarray, owner: np.ndarray,
                         face: np.ndarray):
    """cranio.scan_fit.closest_on_candidates (same arguments; returns pick, points, distances,
    barycentrics) with the export side's own arithmetic, which the population's skin clearing, and so
    the shipped face model, were built with: each point as the barycentric combination b0*a + b1*b + b2*c
    (the scan fit forms a + ab*v + ac*w), ranked by np.linalg.norm distance (not squared), ties to the
    earlier pair. The two differ by rounding only (~1e-15 mm), but the clearing pushes all three corners
    of the winning skin triangle, so a shared-edge tie that goes the other way moves a face by up to
    ~1 mm: 71d28f3 moved the face model's mean by 1.14 mm so (tests/test_face_model_repro.py)."""
    tri = vertices[faces[face]]                                         # [C, 3, 3]
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    bary = closest_point_on_triangles(p[owner], a, b, c, barycentric=True)[1]
    q = bary[:, :1] * a + bary[:, 1:2] * b + bary[:, 2:] * c
    d = np.linalg.norm(q - p[owner], axis=1)
    start = np.r_[0, np.nonzero(np.diff(owner))[0] + 1]                # owner sorted: one run per query
    best = np.minimum.reduceat(d, start)
    hit = np.nonzero(d == np.repeat(best, np.diff(np.r_[start, len(owner)])))[0]
    pick = hit[np.r_[0, np.nonzero(np.diff(owner[hit]))[0] + 1]]      # each run's first pair reaching it
    return pick, q[pick], d[pick], bary[pick]


class SurfaceQuery:
    """Closest points on one triangle mesh for many query points: the export side's one surface query
    (anatomy build, validation, skin clearance, skull metrics).

    Candidates: the triangles incident to the k nearest used mesh vertices of each query, and with
    ``centroid_k`` also the triangles with the ``centroid_k`` nearest centroids (catches large triangles whose
    corners are all far from the query). Exact when the closest triangle is a candidate; otherwise the
    distance found is an overestimate (tests: >= 90 % exact and < 1 mm off on the coarse test template,
    > 97 % exact with centroids on a decimated sphere; on the full template with its ~4-6 mm isotropic
    triangles misses are rarer). ``vt`` (vertex_triangles of the topology) can be passed to reuse it across
    meshes of one topology; ``vn`` (vertex normals, only the signed distance needs them) is computed on first use.
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, k: int = 8, vt: np.ndarray | None = None,
                 vn: np.ndarray | None = None, centroid_k: int = 0):
        self.v = np.asarray(vertices, np.float64)
        self.f = np.asarray(faces, np.int64)
        if self.f.ndim != 2 or self.f.shape[1] != 3 or len(self.f) == 0:
            raise ValueError(f"SurfaceQuery: faces must be [F,3] and non-empty, got {self.f.shape}")
        if self.f.min() < 0 or self.f.max() >= len(self.v):
            raise ValueError("SurfaceQuery: face index out of range")
        self.used = np.unique(self.f)  # vertices of at least one triangle: the only useful neighbours
        self.k = min(k, len(self.used))
        self.centroid_k = min(centroid_k, len(self.f))
        self.tree = cKDTree(self.v[self.used])
        self.vt = vertex_triangles(self.f, len(self.v)) if vt is None else vt
        self._vn = vn

    @property
    def vn(self) -> np.ndarray:
        if self._vn is None:
            self._vn = vertex_normals(self.v, self.f)
        return self._vn

    def closest(self, p: np.ndarray, signed: bool = True):
        """(closest points [N,3], distance [N], triangle id [N], barycentric [N,3], signed distance [N]).

        The sign is positive outside (along the interpolated vertex normal at the closest point); with
        ``signed=False`` the last item is None and no normals are needed.
        """
        p = np.asarray(p, np.float64)
        n = len(p)
        _, nn = self.tree.query(p, k=self.k)
        # flat (query, triangle) candidate pairs, padding dropped (duplicates are harmless)
        cand = self.vt[self.used[np.asarray(nn).reshape(n, self.k)]].reshape(n, -1)
        if self.centroid_k:
            _, nc = cKDTree(self.v[self.f].mean(1)).query(p, k=self.centroid_k)
            cand = np.concatenate([cand, np.asarray(nc).reshape(n, self.centroid_k)], axis=1)
        qi = np.repeat(np.arange(n), cand.shape[1])
        ti = cand.ravel()
        ok = ti >= 0
        qi, ti = qi[ok], ti[ok]
        pick, qb, dist, bb = _closest_barycentric(p, self.v, self.f, qi, ti)
        tb = ti[pick]
        if not signed:
            return qb, dist, tb, bb, None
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

