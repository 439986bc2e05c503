"""Skull template: the BodyParts3D skull merged into one labelled, decimated mesh in the head frame.

Steps (each deterministic):

1. Read the 21 cranial bones, the mandible and the 28 teeth (hyoid and nasal cartilages are left
   out: they are not skull). Move them from the BodyParts3D body frame (+x left, +y posterior,
   +z up) into a provisional head-like frame (+x left, +y up, +z anterior, x = 0 on the model's
   midsagittal plane x_body = -0.7 mm).
2. Union the cranial bones with manifold3d (they overlap at the sutures) and keep the outer shell
   (the largest component; the rest are tiny voids where bones overlap). The mandible is one shell;
   the teeth of each arch are unioned (they stay separate shells).
3. Locate landmarks (landmarks.py) on the source bones and fix the head frame from porion L/R
   and left orbitale (contract.md); move everything into it.
4. Insert each landmark as a vertex of its part, then remesh the part isotropically (Botsch-Kobbelt,
   gpytoolbox) to a target edge length with the landmark vertices held fixed, so every landmark
   is exactly a template vertex and the head frame holds exactly on the template.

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
# Vertex budget per part (total ~13.9k: 50 PCA components x V x 3 float32 stay ~8 MB).
# Target edge length (mm) of the isotropic remeshing, per part: ~13.5k vertices in all, so 50 PCA
# components x V x 3 float32 stay near 8 MB.
EDGE_LENGTH = {"cranium": 5.8, "mandible": 3.0, "upper_teeth": 2.8, "lower_teeth": 2.8}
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


def merge_parts(bones: dict[str, Bone], landmarks: dict[str, np.ndarray], to_frame, edge_scale: float = 1.0):
    """Union, landmark insertion and remeshing of each part.

    Returns (vertices [V,3], faces [F,3], parts [V], landmark ids {name: vertex}, insertion error
    {name: mm}); vertices are in the frame given by to_frame (a function of [n,3] points).
    """
    from .landmarks import LANDMARK_PART

    verts, faces, parts, ids, err = [], [], [], {}, {}
    offset = 0
    for part in PART_NAMES:
        shells = [(b.vertices, b.faces) for b in bones.values() if b.group == part]
        v, f = _union_cached(part, shells, keep_largest=(part == "cranium"))
        v = to_frame(v)
        names = sorted(n for n in landmarks if LANDMARK_PART[n] == part)
        keep = np.zeros(0, np.int64)
        if names:
            v, f, keep, d = insert_points(v, f, np.stack([landmarks[n] for n in names]))
            err.update(dict(zip(names, d)))
        uniq, first = np.unique(keep, return_index=True)
        order = uniq[np.argsort(first)]                 # unique, in first-seen order
        v, f = remesh(v, f, EDGE_LENGTH[part] * edge_scale, order)
        pos = {int(k): i for i, k in enumerate(order)}  # feature vertex k -> output index
        for n, k in zip(names, keep):
            ids[n] = offset + pos[int(k)]
        verts.append(v)
        faces.append(f + offset)
        parts.append(np.full(len(v), PART_ID[part], np.uint8))
        offset += len(v)
    return np.concatenate(verts), np.concatenate(faces), np.concatenate(parts), ids, err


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
    v, f, parts, ids, err = merge_parts(bones, points, to_head, edge_scale)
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
