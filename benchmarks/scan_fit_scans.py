"""Test scans for the scan fit, built from the project's own face model (and trimesh primitives):
a whole head (face from the model + a scalp over the cranium + a neck cut by the field of view),
face-only partial scans with holes, low-poly / dense resampling, any rigid placement, mm/cm/m; and
scans that are no face (random points, a sphere, a box, collinear points, a hand).

Export-side tool (trimesh, fast_simplification); used by benchmarks/scan_fit_eval.py and tests."""
from __future__ import annotations

import numpy as np
import trimesh

from cranio.scan_fit import decode_face, rotation_matrix


def _weld(v, f):
    m = trimesh.Trimesh(v, f, process=True)
    return np.asarray(m.vertices, np.float64), np.asarray(m.faces, np.int64)


def head_parts(model, shape, expr, jaw):
    """(face vertices [V,3] head frame, whole-head mesh (v, f)): the model's face plus a scalp
    ellipsoid behind it (its front cut where the face mask is) and a neck cylinder."""
    face = decode_face(model, shape, expr, jaw)
    parts = [(face, np.asarray(model["faces"], np.int64))]
    lo, hi = face.min(0), face.max(0)
    scalp = trimesh.creation.icosphere(4, radius=1.0)
    sv = scalp.vertices * np.array([0.52 * (hi[0] - lo[0]) + 5, 0.6 * (hi[1] - lo[1]), 100.0]) \
        + np.array([0.0, 0.5 * (hi[1] + lo[1]) + 15.0, lo[2] - 25.0])
    cen = sv[scalp.faces].mean(1)
    keep = ~((cen[:, 2] > lo[2] + 5) & (cen[:, 1] < hi[1] - 10))    # not in front of the face
    parts.append((sv, scalp.faces[keep]))
    neck = trimesh.creation.cylinder(radius=52.0, height=110.0, sections=48)
    nv = neck.vertices @ rotation_matrix([np.pi / 2, 0, 0]).T + np.array([0.0, lo[1] - 40.0, lo[2] - 30.0])
    nf = neck.faces[np.abs(neck.face_normals[:, 2]) < 0.5]          # open at the cut ends
    parts.append((nv, nf))
    vs, fs, off = [], [], 0
    for v, f in parts:
        vs.append(v)
        fs.append(f + off)
        off += len(v)
    return face, (np.concatenate(vs), np.concatenate(fs))


def resample(v, f, n_vertices, rng):
    """Remesh to about n_vertices (subdivide then decimate), as another scanner's tessellation."""
    import fast_simplification
    v2, f2 = trimesh.remesh.subdivide_to_size(v, f, max_edge=3.0 if n_vertices < 50000 else 1.2)
    if len(v2) > n_vertices:
        v2, f2 = fast_simplification.simplify(v2.astype(np.float32), f2.astype(np.int32),
                                              target_reduction=1.0 - n_vertices / len(v2))
    return np.asarray(v2, np.float64), np.asarray(f2, np.int64)


def punch_holes(v, f, rng, n=4, radius=8.0):
    """Drop the triangles within `radius` of n random surface points (scanner holes)."""
    cen = v[f].mean(1)
    drop = np.zeros(len(f), bool)
    for c in cen[rng.choice(len(f), n, replace=False)]:
        drop |= np.linalg.norm(cen - c, axis=1) < radius
    return f[~drop]


def make_scan(model, seed, kind="head", n_vertices=20000, units="mm", holes=4, noise=0.2):
    """A synthetic subject's scan: dict(scan, faces, truth face [V,3] in the scan frame and units, rot, t,
    shape, expression, jaw, mm (mm per unit)). kind: head (whole head, neck cut) or face (the face only)."""
    rng = np.random.default_rng(seed)
    k, e = model["shape_basis"].shape[0], model["expression_basis"].shape[0]
    shape = rng.normal(size=k)
    expr = np.zeros(e)
    expr[rng.choice(e, 2, replace=False)] = rng.uniform(0.1, 0.5, 2)
    jaw = rng.uniform(0.0, 0.2)
    face, (hv, hf) = head_parts(model, shape, expr, jaw)
    if kind == "face":
        hv, hf = face, np.asarray(model["faces"], np.int64)
    v, f = resample(*_weld(hv, hf), n_vertices, rng)
    if holes:
        f = punch_holes(v, f, rng, holes)
    rot = rotation_matrix(rng.normal(size=3) * 2.0)
    t = rng.uniform(-300, 300, 3)
    mm = {"mm": 1.0, "cm": 10.0, "m": 1000.0}[units]
    scan = (v @ rot.T + t + rng.normal(0, noise, v.shape)) / mm
    return dict(scan=scan, faces=f, truth=(face @ rot.T + t) / mm, rot=rot, t=t / mm, shape=shape,
                expression=expr, jaw=jaw, mm=mm)


def non_faces(seed=0):
    """name -> (vertices mm, faces or None) of scans with no face in them."""
    rng = np.random.default_rng(seed)
    out = {"random points": (rng.uniform(-150, 150, (3000, 3)), None),
           "collinear points": (np.outer(np.linspace(-100, 100, 500), [0.3, 0.5, 0.8]) + rng.normal(0, 0.1, (500, 3)), None)}
    s = trimesh.creation.icosphere(4, radius=95.0)
    out["sphere"] = (np.asarray(s.vertices), np.asarray(s.faces))
    b = trimesh.creation.box((160.0, 200.0, 120.0)).subdivide().subdivide().subdivide()
    out["box"] = (np.asarray(b.vertices), np.asarray(b.faces))
    parts = [trimesh.creation.box((90.0, 100.0, 25.0))]
    for i, (x, ln) in enumerate(((-33, 70), (-11, 80), (11, 75), (33, 60))):
        c = trimesh.creation.capsule(height=ln, radius=9.0, count=[16, 16])
        c.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))
        c.apply_translation([x, 50.0 + ln / 2, 0.0])
        parts.append(c)
    th = trimesh.creation.capsule(height=55, radius=10.0, count=[16, 16])
    th.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [0, 1, 0]) @
                       trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))
    th.apply_translation([-70.0, -10.0, 0.0])
    parts.append(th)
    hand = trimesh.util.concatenate(parts)
    out["hand"] = (np.asarray(hand.vertices), np.asarray(hand.faces))
    return out
