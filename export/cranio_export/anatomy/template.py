"""Skull template: the BodyParts3D skull merged into one labelled, remeshed mesh in the head frame.

Steps (each deterministic):

1. Read the 21 cranial bones, the mandible and the 28 teeth (hyoid and nasal cartilages are left
   out: they are not skull). Move them from the BodyParts3D body frame (+x left, +y posterior,
   +z up) into a provisional head-like frame (+x left, +y up, +z anterior, x = 0 on the model's
   midsagittal plane x_body = -0.7 mm).
2. Union the bones of each part with manifold3d (the cranial bones overlap at the sutures).
3. Locate landmarks (landmarks.py) on the source bones and fix the head frame from porion L/R
   and left orbitale (contract.md); move everything into it.
4. Clean the topology of each part (:func:`solid_surface`): the cranium's union is one closed
   shell of genus ~1100 (sub-millimetre tunnels where bones overlap at the sutures) plus ~1270
   inward-facing void shells; remeshed at a 5 mm edge those collapse into degenerate triangles and
   skull-spanning slivers. So the union is voxelised (exact ray parity), enclosed voids are
   filled, gaps below one voxel are closed morphologically, debris is dropped, and marching
   cubes gives a closed, outward-wound 2-manifold within ~half a voxel of the bone.
5. Insert each landmark as a vertex of its part, then remesh the part isotropically (Botsch-Kobbelt,
   gpytoolbox, which keeps the topology of its input) to a target edge length with the landmark
   vertices held fixed, so every landmark is exactly a template vertex and the head frame holds
   exactly on the template. :func:`mesh_report` checks every part: no degenerate faces, consistent
   outward winding, closed, no edge longer than 3x the target.

The template is derived from BodyParts3D and carries its CC BY-SA 2.1 JP licence.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .sources import BODYPARTS3D_CREDIT, BODYPARTS3D_LICENSE, bodyparts3d_mesh, bodyparts3d_parts

PART_NAMES = ("cranium", "mandible", "upper_teeth", "lower_teeth")
PART_ID = {n: i for i, n in enumerate(PART_NAMES)}
EXCLUDED_GROUPS = ("hyoid", "nasal_cartilage")
# Target edge length (mm) of the isotropic remeshing, per part: ~13k vertices in all, so the skull
# decoder's 50 components x V x 3 keep the mobile bundle under 8 MiB. Teeth are finer than bone so
# each tooth keeps its crown and root shape.
EDGE_LENGTH = {"cranium": 4.7, "mandible": 3.1, "upper_teeth": 2.6, "lower_teeth": 2.6}
# Voxel pitch (mm) and morphological closing (voxels) of the topology clean-up, per part.
VOXEL_PITCH = {"cranium": 0.6, "mandible": 0.5, "upper_teeth": 0.3, "lower_teeth": 0.3}
CLOSE_VOXELS = {"cranium": 1, "mandible": 1, "upper_teeth": 0, "lower_teeth": 0}
SEPARATE_SHELLS = ("upper_teeth", "lower_teeth")   # parts kept as one closed shell per source bone
MIN_SHELL_MM3 = 5.0      # closed pieces smaller than this are debris of the union, not bone
MAX_EDGE_RATIO = 3.0     # no template edge longer than this times its part's target
MIDSAGITTAL_X_BODY = -0.7   # mm, from the BodyParts3D README (left/right parts mirror about it)
_BODY_CENTRE = np.array([0.0, -100.0, 1540.0])  # rough head centre in the body frame (mm)


def body_to_provisional(v: np.ndarray) -> np.ndarray:
    """BodyParts3D body frame (x left, y posterior, z up) -> provisional frame (x left, y up, z anterior).

    Axis permutation (x, y, z) -> (x, z, -y) is a proper rotation (det +1), so handedness is kept.
    """
    v = np.asarray(v, np.float64)
    return np.stack([v[:, 0] - MIDSAGITTAL_X_BODY, v[:, 2] - _BODY_CENTRE[2], -(v[:, 1] - _BODY_CENTRE[1])],
                    axis=1)


@dataclass
class Bone:
    name: str
    fma: int
    group: str
    side: str
    vertices: np.ndarray  # float64 [n,3], provisional frame
    faces: np.ndarray     # int64 [m,3]
    _samples: np.ndarray | None = field(default=None, repr=False)

    def samples(self, density: float = 4.0) -> np.ndarray:
        """Points sampled on the surface (about `density` per mm^2, at least the vertices), fixed seed."""
        if self._samples is None:
            tri = self.vertices[self.faces]
            area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
            n = int(area.sum() * density)
            rng = np.random.default_rng(self.fma)
            idx = rng.choice(len(tri), size=n, p=area / area.sum())
            r = rng.random((n, 2))
            flip = r.sum(1) > 1
            r[flip] = 1 - r[flip]
            t = tri[idx]
            pts = t[:, 0] + r[:, :1] * (t[:, 1] - t[:, 0]) + r[:, 1:] * (t[:, 2] - t[:, 0])
            self._samples = np.concatenate([self.vertices, pts])
        return self._samples


def load_bones() -> dict[str, Bone]:
    """All skull parts except hyoid and nasal cartilages, keyed by FMA English name."""
    bones = {}
    for p in bodyparts3d_parts():
        if p["group"] in EXCLUDED_GROUPS:
            continue
        v, f = bodyparts3d_mesh(p["fma_number"])
        bones[p["name"]] = Bone(p["name"], p["fma_number"], p["group"], p["side"], body_to_provisional(v), f)
    groups = {b.group for b in bones.values()}
    missing = set(PART_NAMES) - groups
    if missing:
        raise ValueError(f"BodyParts3D parts.json: no parts for group(s) {sorted(missing)}")
    return bones


def _union(meshes: list[tuple[np.ndarray, np.ndarray]], keep_largest: bool):
    import manifold3d as m3

    ms = []
    for v, f in meshes:
        m = m3.Manifold(m3.Mesh(vert_properties=np.ascontiguousarray(v, np.float32),
                                tri_verts=np.ascontiguousarray(f, np.uint32)))
        if m.status() != m3.Error.NoError:
            raise ValueError(f"manifold3d rejected a BodyParts3D shell: {m.status()}")
        ms.append(m)
    u = m3.Manifold.batch_boolean(ms, m3.OpType.Add)
    if keep_largest:
        comps = u.decompose()
        u = max(comps, key=lambda c: c.volume())
    me = u.to_mesh()
    return np.asarray(me.vert_properties[:, :3], np.float64), np.asarray(me.tri_verts, np.int64)


def insert_points(v: np.ndarray, f: np.ndarray, points: np.ndarray):
    """Insert surface points as mesh vertices (splitting the containing triangle in three).

    Each point goes to its closest point on the mesh; barycentric coordinates are clamped to
    >= 0.05 so no sliver triangles appear (the inserted vertex stays in the triangle's plane, off
    the exact closest point by at most a few percent of a ~1 mm source triangle). Returns
    (vertices, faces, ids of the inserted vertices, distance point -> inserted vertex).
    """
    import trimesh

    tm = trimesh.Trimesh(v, f, process=False)
    closest, _, tri = trimesh.proximity.closest_point(tm, points)
    v = np.asarray(v, np.float64).copy()
    f = np.asarray(f, np.int64).copy()
    new_v, ids, used = [], [], {}
    keep = np.ones(len(f), bool)
    extra = []
    for p, t in zip(closest, tri):
        if t in used:                      # two landmarks in one source triangle: share its vertex
            ids.append(used[t])
            continue
        a, b, c = v[f[t]]
        T = np.stack([b - a, c - a], 1)
        uv = np.linalg.lstsq(T, p - a, rcond=None)[0]
        w = np.clip(np.array([1 - uv.sum(), uv[0], uv[1]]), 0.05, None)
        w /= w.sum()
        q = w @ np.stack([a, b, c])
        vid = len(v) + len(new_v)
        new_v.append(q)
        i0, i1, i2 = f[t]
        extra += [[i0, i1, vid], [i1, i2, vid], [i2, i0, vid]]
        keep[t] = False
        used[t] = vid
        ids.append(vid)
    v = np.concatenate([v, np.asarray(new_v).reshape(-1, 3)])
    f = np.concatenate([f[keep], np.asarray(extra, np.int64).reshape(-1, 3)])
    ids = np.asarray(ids, np.int64)
    return v, f, ids, np.linalg.norm(v[ids] - points, axis=1)


def remesh(v: np.ndarray, f: np.ndarray, edge: float, keep_ids: np.ndarray):
    """Isotropic remeshing (Botsch & Kobbelt, gpytoolbox) to a target edge length, projecting onto
    the input surface; vertices keep_ids survive unchanged and come first, in order (cached)."""
    import hashlib

    import gpytoolbox

    path = None
    if UNION_CACHE_DIR is not None:
        h = hashlib.sha256(np.ascontiguousarray(v, np.float64).tobytes())
        h.update(np.ascontiguousarray(f, np.int64).tobytes())
        h.update(np.ascontiguousarray(keep_ids, np.int64).tobytes())
        h.update(repr(float(edge)).encode())
        path = Path(UNION_CACHE_DIR) / f"remesh_{h.hexdigest()[:16]}.npz"
        if path.is_file():
            z = np.load(path)
            return z["v"], z["f"]

    V, F = gpytoolbox.remesh_botsch(np.ascontiguousarray(v, np.float64), np.ascontiguousarray(f, np.int32),
                                    i=10, h=float(edge), project=True,
                                    feature=np.ascontiguousarray(keep_ids, np.int64))
    V, F = np.asarray(V, np.float64), np.asarray(F, np.int64)
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savez(path, v=V, f=F)
    return V, F


MAX_INSERTION_MM = 5.0
UNION_CACHE_DIR: Path | None = None   # set by build.py: unions are slow on a busy machine


def _union_cached(part: str, shells, keep_largest: bool):
    import hashlib

    if UNION_CACHE_DIR is None:
        return _union(shells, keep_largest)
    h = hashlib.sha256()
    for v, f in shells:
        h.update(np.ascontiguousarray(v, np.float64).tobytes())
        h.update(np.ascontiguousarray(f, np.int64).tobytes())
    path = Path(UNION_CACHE_DIR) / f"union_{part}_{h.hexdigest()[:16]}.npz"
    if path.is_file():
        z = np.load(path)
        return z["v"], z["f"]
    v, f = _union(shells, keep_largest)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(path, v=v, f=f)
    return v, f


def _voxel_solid(v: np.ndarray, f: np.ndarray, pitch: float):
    """Occupancy of voxel centres inside a closed mesh, by ray parity along z (exact for a closed,
    consistently wound mesh; void shells inside come out empty). Returns (occupancy [I,J,K] bool,
    centre of voxel (0,0,0))."""
    lo = v.min(0) - 3 * pitch
    shape = np.ceil((v.max(0) + 3 * pitch - lo) / pitch).astype(int) + 1
    # the irrational x/y offset keeps ray columns off the mesh's vertices and edges (no double hits)
    off = lo + pitch * np.array([0.5 + 1e-3 * np.sqrt(2), 0.5 + 1e-3 * np.sqrt(3), 0.5])
    tri = v[f]
    i0 = np.ceil((tri[:, :, 0].min(1) - off[0]) / pitch).astype(np.int64)
    i1 = np.floor((tri[:, :, 0].max(1) - off[0]) / pitch).astype(np.int64)
    j0 = np.ceil((tri[:, :, 1].min(1) - off[1]) / pitch).astype(np.int64)
    j1 = np.floor((tri[:, :, 1].max(1) - off[1]) / pitch).astype(np.int64)
    ni, nj = np.maximum(i1 - i0 + 1, 0), np.maximum(j1 - j0 + 1, 0)
    cnt = ni * nj
    t = np.repeat(np.arange(len(f)), cnt)                  # (triangle, column) candidate pairs
    k = np.arange(cnt.sum()) - np.repeat(np.cumsum(cnt) - cnt, cnt)
    ii, jj = i0[t] + k % ni[t], j0[t] + k // ni[t]
    px, py = off[0] + ii * pitch, off[1] + jj * pitch
    a, b, c = tri[t, 0], tri[t, 1], tri[t, 2]
    d = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (c[:, 0] - a[:, 0]) * (b[:, 1] - a[:, 1])
    ds = np.where(d == 0, 1.0, d)
    w1 = ((px - a[:, 0]) * (c[:, 1] - a[:, 1]) - (c[:, 0] - a[:, 0]) * (py - a[:, 1])) / ds
    w2 = ((b[:, 0] - a[:, 0]) * (py - a[:, 1]) - (px - a[:, 0]) * (b[:, 1] - a[:, 1])) / ds
    hit = (d != 0) & (w1 >= 0) & (w2 >= 0) & (w1 + w2 <= 1)
    z = a[:, 2] + w1 * (b[:, 2] - a[:, 2]) + w2 * (c[:, 2] - a[:, 2])
    kz = np.ceil((z[hit] - off[2]) / pitch).astype(np.int64)   # first voxel centre above the hit
    toggle = np.zeros(shape, np.int8)
    np.add.at(toggle, (ii[hit], jj[hit], kz), 1)
    return (np.cumsum(toggle, axis=2, dtype=np.int32) % 2).astype(bool), off


def solid_surface(v: np.ndarray, f: np.ndarray, pitch: float, close_voxels: int,
                  min_volume: float = MIN_SHELL_MM3):
    """A closed, outward-wound 2-manifold of the solid bounded by a closed mesh (cached).

    Voxelise (ray parity), fill enclosed voids, close gaps of up to 2*close_voxels voxels (the
    sub-millimetre tunnels where bones overlap), drop pieces under min_volume mm^3, then marching
    cubes on the lightly smoothed occupancy and manifold3d's simplify (which keeps the mesh
    manifold) to thin out the marching-cubes triangles before remeshing."""
    import hashlib

    import manifold3d as m3
    from scipy import ndimage
    from skimage import measure

    path = None
    if UNION_CACHE_DIR is not None:
        h = hashlib.sha256(np.ascontiguousarray(v, np.float64).tobytes())
        h.update(np.ascontiguousarray(f, np.int64).tobytes())
        h.update(repr((float(pitch), int(close_voxels), float(min_volume), 1)).encode())
        path = Path(UNION_CACHE_DIR) / f"solid_{h.hexdigest()[:16]}.npz"
        if path.is_file():
            z = np.load(path)
            return z["v"], z["f"]
    v = np.asarray(v, np.float64)
    occ, off = _voxel_solid(v, np.asarray(f, np.int64), pitch)
    occ = ndimage.binary_fill_holes(occ)
    if close_voxels:
        r = close_voxels + 1
        occ = ndimage.binary_closing(np.pad(occ, r), ndimage.generate_binary_structure(3, 1),
                                     iterations=close_voxels)[r:-r, r:-r, r:-r]
        occ = ndimage.binary_fill_holes(occ)
    lab, n = ndimage.label(occ)
    sizes = np.bincount(lab.ravel())[1:] * pitch ** 3
    occ = np.isin(lab, np.nonzero(sizes >= min_volume)[0] + 1)
    field = ndimage.gaussian_filter(occ.astype(np.float32), 0.6)
    V, F, _, _ = measure.marching_cubes(np.pad(field, 2), 0.5)
    V = (V - 2) * pitch + off
    F = np.ascontiguousarray(F[:, ::-1])          # skimage winds towards the inside
    m = m3.Manifold(m3.Mesh(vert_properties=np.ascontiguousarray(V, np.float32),
                            tri_verts=np.ascontiguousarray(F, np.uint32)))
    if m.status() != m3.Error.NoError:
        raise ValueError(f"marching cubes gave a mesh manifold3d rejects: {m.status()}")
    me = m.simplify(pitch / 6).to_mesh()
    V, F = np.asarray(me.vert_properties[:, :3], np.float64), np.asarray(me.tri_verts, np.int64)
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savez(path, v=V, f=F)
    return V, F


def mesh_report(v: np.ndarray, f: np.ndarray) -> dict:
    """Topology and quality of one triangle mesh (numpy only, so tests and the runtime's outputs
    can be checked the same way): degenerate faces (a repeated vertex or zero area), edges used by
    other than two faces, winding consistency (every interior edge traversed once each way),
    connected components, Euler characteristic, edge lengths and the smallest angle."""
    v = np.asarray(v, np.float64)
    f = np.asarray(f, np.int64)
    rep = (f[:, 0] == f[:, 1]) | (f[:, 1] == f[:, 2]) | (f[:, 0] == f[:, 2])
    tri = v[f]
    cr = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    area2 = np.linalg.norm(cr, axis=1)
    he = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])       # directed half-edges
    und, cnt = np.unique(np.sort(he, axis=1), axis=0, return_counts=True)
    dir_c = np.unique(he, axis=0, return_counts=True)[1]
    used = np.unique(f)
    n_v = len(used)
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    g = coo_matrix((np.ones(len(he)), (he[:, 0], he[:, 1])), shape=(len(v), len(v)))
    _, lab = connected_components(g, directed=False)
    n_comp = len(np.unique(lab[used]))
    e = np.linalg.norm(v[und[:, 0]] - v[und[:, 1]], axis=1)
    ab, bc, ca = (np.linalg.norm(tri[:, i] - tri[:, j], axis=1) for i, j in ((1, 0), (2, 1), (0, 2)))

    def angle(x, y, opp):
        return np.degrees(np.arccos(np.clip((x ** 2 + y ** 2 - opp ** 2) / np.maximum(2 * x * y, 1e-30), -1, 1)))

    ang = np.minimum(np.minimum(angle(ab, ca, bc), angle(ab, bc, ca)), angle(bc, ca, ab))
    vol = float((tri[:, 0] * cr).sum() / 6.0)
    return {"vertices": int(n_v), "faces": int(len(f)), "degenerate": int((rep | (area2 <= 1e-12)).sum()),
            "boundary_edges": int((cnt == 1).sum()), "nonmanifold_edges": int((cnt > 2).sum()),
            "winding_consistent": bool((dir_c == 1).all()), "components": int(n_comp),
            "euler": int(n_v - len(und) + len(f)), "volume_mm3": vol,
            "edge_median_mm": float(np.median(e)), "edge_max_mm": float(e.max()),
            "min_angle_deg": float(ang.min()), "angles_below_10deg": int((ang < 10).sum())}


def merge_parts(bones: dict[str, Bone], landmarks: dict[str, np.ndarray], to_frame, edge_scale: float = 1.0):
    """Union, topology clean-up, landmark insertion and remeshing of each part.

    Returns (vertices [V,3], faces [F,3], parts [V], landmark ids {name: vertex}, insertion error
    {name: mm}, per-part :func:`mesh_report`); vertices are in the frame given by to_frame (a
    function of [n,3] points). Raises if a part comes out with degenerate faces, open or
    non-manifold edges, inconsistent winding, inward orientation or over-long edges.
    """
    from .landmarks import LANDMARK_PART

    verts, faces, parts, ids, err, reports = [], [], [], {}, {}, {}
    offset = 0
    for part in PART_NAMES:
        shells = [(b.vertices, b.faces) for b in bones.values() if b.group == part]
        if part in SEPARATE_SHELLS:
            # each tooth its own closed shell: a union would weld neighbours at their contacts
            # into one blob with handles
            pieces = [solid_surface(to_frame(sv), sf, VOXEL_PITCH[part], CLOSE_VOXELS[part]) for sv, sf in shells]
            starts = np.cumsum([0] + [len(pv) for pv, _ in pieces])
            v = np.concatenate([pv for pv, _ in pieces])
            f = np.concatenate([pf + s0 for (_, pf), s0 in zip(pieces, starts)])
        else:
            v, f = _union_cached(part, shells, keep_largest=(part == "cranium"))
            v, f = solid_surface(to_frame(v), f, VOXEL_PITCH[part], CLOSE_VOXELS[part])
        names = sorted(n for n in landmarks if LANDMARK_PART[n] == part)
        keep = np.zeros(0, np.int64)
        if names:
            v, f, keep, d = insert_points(v, f, np.stack([landmarks[n] for n in names]))
            err.update(dict(zip(names, d)))
        uniq, first = np.unique(keep, return_index=True)
        order = uniq[np.argsort(first)]                 # unique, in first-seen order
        edge = EDGE_LENGTH[part] * edge_scale
        v, f = remesh(v, f, edge, order)
        rep = mesh_report(v, f)
        bad = [k for k, ok in (("degenerate faces", rep["degenerate"] == 0),
                               ("open edges", rep["boundary_edges"] == 0),
                               ("non-manifold edges", rep["nonmanifold_edges"] == 0),
                               ("inconsistent winding", rep["winding_consistent"]),
                               ("inward orientation", rep["volume_mm3"] > 0),
                               (f"edges > {MAX_EDGE_RATIO:g}x target", rep["edge_max_mm"] <= MAX_EDGE_RATIO * edge))
               if not ok]
        if bad:
            raise ValueError(f"template part {part}: {', '.join(bad)} after remeshing ({rep})")
        reports[part] = rep
        pos = {int(k): i for i, k in enumerate(order)}  # feature vertex k -> output index
        for n, k in zip(names, keep):
            ids[n] = offset + pos[int(k)]
        verts.append(v)
        faces.append(f + offset)
        parts.append(np.full(len(v), PART_ID[part], np.uint8))
        offset += len(v)
    return np.concatenate(verts), np.concatenate(faces), np.concatenate(parts), ids, err, reports


def head_frame(porion_r: np.ndarray, porion_l: np.ndarray, orbitale_l: np.ndarray):
    """Rotation R [3,3] and origin o with x_head = R @ (x - o), per contract.md.

    Origin: midpoint of the porions. +x: from right to left porion. +y: normal of the Frankfurt
    plane (porions + left orbitale), superior. +z = x cross y (anterior). Porions land on y = z = 0.
    """
    o = 0.5 * (porion_r + porion_l)
    ex = porion_l - porion_r
    ex /= np.linalg.norm(ex)
    a = orbitale_l - o
    ez = a - ex * (a @ ex)            # anterior direction in the Frankfurt plane
    ez /= np.linalg.norm(ez)
    ey = np.cross(ez, ex)             # right-handed: x cross y = z  <=>  y = z cross x
    R = np.stack([ex, ey, ez])
    if np.linalg.det(R) < 0.999:
        raise ValueError("head frame is not a proper rotation")
    return R, o


@dataclass
class Template:
    vertices: np.ndarray        # float32 [V,3] head frame, mm
    faces: np.ndarray           # int32 [F,3]
    parts: np.ndarray           # uint8 [V]
    landmark_names: np.ndarray  # str [L]
    landmark_ids: np.ndarray    # int32 [L]
    landmark_points: np.ndarray  # float32 [L,3] rule positions (head frame) before insertion

    def landmark(self, name: str) -> np.ndarray:
        i = list(self.landmark_names).index(name)
        return self.vertices[self.landmark_ids[i]]

    def lm_index(self) -> dict[str, int]:
        return {str(n): int(i) for n, i in zip(self.landmark_names, self.landmark_ids)}

    def save(self, path: Path) -> None:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savez(path, vertices=self.vertices.astype(np.float32), faces=self.faces.astype(np.int32),
                 parts=self.parts.astype(np.uint8), landmark_names=np.asarray(self.landmark_names, dtype=str),
                 landmark_ids=self.landmark_ids.astype(np.int32),
                 landmark_points=self.landmark_points.astype(np.float32),
                 part_names=np.asarray(PART_NAMES), license=np.asarray(BODYPARTS3D_LICENSE),
                 credit=np.asarray(BODYPARTS3D_CREDIT))


def load_template(path: Path) -> Template:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: skull template not built (python -m cranio_export.anatomy.build)")
    z = np.load(path, allow_pickle=False)
    for k in ("vertices", "faces", "parts", "landmark_names", "landmark_ids"):
        if k not in z:
            raise ValueError(f"{path}: missing array '{k}'")
    return Template(z["vertices"], z["faces"], z["parts"], z["landmark_names"], z["landmark_ids"],
                    z["landmark_points"] if "landmark_points" in z else z["vertices"][z["landmark_ids"]])


def build_template(edge_scale: float = 1.0) -> Template:
    """The template; edge_scale > 1 gives a coarser mesh (tests use it to stay fast)."""
    from .landmarks import locate_landmarks

    bones = load_bones()
    points = locate_landmarks(bones)                 # provisional frame
    R, o = head_frame(points["porion_R"], points["porion_L"], points["orbitale_L"])

    def to_head(x):
        return (np.asarray(x, np.float64) - o) @ R.T

    points = {k: to_head(p[None])[0] for k, p in points.items()}
    # vertex: highest point of the vault in the head frame.
    cr = to_head(np.concatenate([b.samples() for b in bones.values() if b.group == "cranium"]))
    points["vertex"] = cr[np.argmax(cr[:, 1])]
    v, f, parts, ids, err, reports = merge_parts(bones, points, to_head, edge_scale)
    for part, r in reports.items():
        print(f"template {part}: {r['vertices']} vertices, {r['faces']} faces, euler {r['euler']}, "
              f"edges median {r['edge_median_mm']:.2f} max {r['edge_max_mm']:.2f} mm, "
              f"min angle {r['min_angle_deg']:.1f} deg ({r['angles_below_10deg']} faces < 10 deg)")
    # The inserted porion / orbitale vertices sit up to ~2 mm from the rule points (closest outer
    # surface point), so fix the frame again on the template's own vertices: the contract then holds
    # exactly on the template, and every warped skull is put in the frame the same way.
    R2, o2 = head_frame(v[ids["porion_R"]], v[ids["porion_L"]], v[ids["orbitale_L"]])
    v = (v - o2) @ R2.T
    points = {k: R2 @ (p - o2) for k, p in points.items()}
    names = sorted(points)
    # Rule points found on a bone's surface where bones overlap (sutures) can lie just inside the
    # union; insertion moves them to the closest outer-surface point. Anything beyond
    # MAX_INSERTION_MM means a rule went wrong.
    worst = max(err, key=err.get)
    if err[worst] > MAX_INSERTION_MM:
        raise ValueError(f"landmark insertion moved {worst} by {err[worst]:.2f} mm (> {MAX_INSERTION_MM} mm)")
    print("landmark insertion distances (mm):",
          ", ".join(f"{k} {d:.2f}" for k, d in sorted(err.items(), key=lambda t: -t[1]) if d > 0.5))
    return Template(v.astype(np.float32), f.astype(np.int32), parts, np.asarray(names),
                    np.asarray([ids[n] for n in names], np.int32),
                    np.stack([points[n] for n in names]).astype(np.float32))
