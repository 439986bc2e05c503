"""Hand-designed expression blendshapes and the jaw weight field on the 468-vertex face mesh.

No expression data (FACS scans, 4D captures) is available, so the expression space is *designed*:
each blendshape is a displacement of a few named MediaPipe landmark regions (the anatomical motion
of the action, in mm, at coefficient 1) spread smoothly over the skin by harmonic (membrane) interpolation
between the moved landmarks and a ring of fixed vertices at a stated *geodesic* radius on the mesh. Bilateral actions are made exactly symmetric with the
flip map. The builder then removes from each blendshape its projection onto the identity basis, so
expression cannot masquerade as identity (see docs/face_model.md).

The jaw weight field (0 = rigid with the skull, 1 = moves with the mandible) is the *harmonic*
interpolation (cotangent Laplacian, Dirichlet constraints) between 1 on the lower lip, chin and the
jawline below the mouth and 0 on the upper lip, the skin above it and everything above the nasal
base (the lateral cheek over the masseter/ramus stays free): the harmonic field is the
smoothest (minimum Dirichlet energy) membrane through those constraints and by the maximum principle
stays in [0, 1] and is monotone between them, which is how cheek skin between the mouth corner and
the jaw stretches when the mouth opens.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import dijkstra
from scipy.sparse.linalg import spsolve

from . import canonical_face as cf


def cotangent_weights(v: np.ndarray, f: np.ndarray) -> sp.csr_matrix:
    """Symmetric edge weights w_ij = (cot a + cot b)/2, clamped >= 0 (keeps the maximum principle)."""
    v = np.asarray(v, np.float64)
    n = len(v)
    rows, cols, vals = [], [], []
    for k in range(3):
        i, j, o = f[:, k], f[:, (k + 1) % 3], f[:, (k + 2) % 3]
        a, b = v[i] - v[o], v[j] - v[o]
        cot = np.einsum("ij,ij->i", a, b) / np.maximum(np.linalg.norm(np.cross(a, b), axis=1), 1e-12)
        rows += [i, j]
        cols += [j, i]
        vals += [0.5 * cot, 0.5 * cot]
    w = sp.coo_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n)).tocsr()
    w.data = np.maximum(w.data, 1e-8)
    return w


def harmonic_field(v: np.ndarray, f: np.ndarray, fixed: np.ndarray, values: np.ndarray) -> np.ndarray:
    """Solve L x = 0 on free vertices with x[fixed] = values (cotangent Laplacian)."""
    w = cotangent_weights(v, f)
    lap = sp.diags(np.asarray(w.sum(1)).ravel()) - w
    n = len(v)
    fixed = np.asarray(fixed)
    free = np.setdiff1d(np.arange(n), fixed)
    x = np.zeros(n)
    x[fixed] = values
    rhs = -lap[free][:, fixed] @ x[fixed]
    x[free] = spsolve(lap[free][:, free].tocsc(), rhs)
    return x


def geodesic_distance(v: np.ndarray, f: np.ndarray, sources) -> np.ndarray:
    """Shortest-path distance (mm) along mesh edges from the nearest of `sources` to every vertex."""
    e = cf.edges(f)
    length = np.linalg.norm(v[e[:, 0]] - v[e[:, 1]], axis=1)
    g = sp.coo_matrix((length, (e[:, 0], e[:, 1])), shape=(len(v), len(v))).tocsr()
    return dijkstra(g, directed=False, indices=np.asarray(sources), min_only=True)


def jaw_weights(v: np.ndarray, f: np.ndarray, margin_mm: float = 3.0) -> np.ndarray:
    """Per-vertex weight of the mandible's motion on a neutral, closed-mouth face in the head frame."""
    v = np.asarray(v, np.float64)
    corners = v[cf.MOUTH_CORNERS]
    lower_lip_bottom = v[cf.LOWER_LIP_MID, 1]
    upper_lip_top = v[cf.UPPER_LIP_MID, 1]
    corner_set = {61, 291, 78, 308}             # corners are left free: they end up ~0.5
    ones = set(cf.LOWER_LIP) - corner_set
    ones |= {i for i in cf.JAWLINE if v[i, 1] < corners[:, 1].mean() - margin_mm}
    ones |= set(np.nonzero(v[:, 1] < lower_lip_bottom - margin_mm)[0].tolist())
    # Zero: the upper lip and the skin above it between the mouth corners (maxilla), and above
    # the level 10 mm over subnasale everywhere (nose, cheekbones). The lateral cheek between
    # that level and the jawline (over the masseter and ramus) is left to the harmonic blend.
    zeros = set(cf.UPPER_LIP) - corner_set
    central = np.abs(v[:, 0]) <= np.abs(corners[:, 0]).max()
    zeros |= set(np.nonzero(central & (v[:, 1] > upper_lip_top + margin_mm))[0].tolist())
    zeros |= set(np.nonzero(v[:, 1] > v[cf.SUBNASALE, 1] + 10.0)[0].tolist())
    if ones & zeros:
        raise ValueError("jaw weight constraints overlap: the face is not a neutral closed-mouth face")
    fixed = np.array(sorted(ones) + sorted(zeros))
    values = np.r_[np.ones(len(ones)), np.zeros(len(zeros))]
    return np.clip(harmonic_field(v, f, fixed, values), 0.0, 1.0).astype(np.float32)


def _spread(v, f, controls: dict[int, np.ndarray], radius: float) -> np.ndarray:
    """Smooth displacement field: control vertex c moves by exactly controls[c], vertices farther
    than `radius` (geodesic mm) from every control stay put, and the rest is the harmonic
    (membrane) interpolation between the two."""
    idx = np.array(list(controls))
    far = np.nonzero(geodesic_distance(v, f, idx) > radius)[0]
    fixed = np.r_[idx, far]
    d = np.zeros((len(v), 3))
    for k in range(3):
        vals = np.r_[[controls[i][k] for i in idx], np.zeros(len(far))]
        d[:, k] = harmonic_field(v, f, fixed, vals)
    return d


def _symmetrise(d: np.ndarray, flip: np.ndarray) -> np.ndarray:
    m = d[flip] * np.array([-1.0, 1.0, 1.0])
    return 0.5 * (d + m)


def _mirror(d: np.ndarray, flip: np.ndarray) -> np.ndarray:
    return d[flip] * np.array([-1.0, 1.0, 1.0])


# Name -> one-line description (also the documentation table in docs/face_model.md).
EXPRESSIONS = {
    "smile": "mouth corners up 4 mm, out 4 mm, back 2 mm; cheeks below the eyes up 1.5 mm (AU12 + AU6)",
    "mouth_stretch": "mouth corners out 5 mm and down 1.5 mm, lips thinned 1 mm (AU20)",
    "lip_pucker": "lips drawn 30% toward the mouth centre and 5 mm forward (AU18 + AU22)",
    "upper_lip_raise": "upper lip up 3 mm and forward 1 mm, nose wings up 1 mm (AU10)",
    "brow_raise": "eyebrows up 5 mm, forehead above them up 3 mm, upper lids up 1 mm (AU1 + AU2)",
    "brow_lower": "inner eyebrows down 3 mm and 2 mm toward the midline, outer 1.5 mm down (AU4)",
    "eye_close_right": "right upper lid meets the lower lid (upper lid 80% of the way, lower 20%) (AU43)",
    "eye_close_left": "left upper lid meets the lower lid, mirror of eye_close_right (AU43)",
}


def expression_displacements(v: np.ndarray, f: np.ndarray, flip: np.ndarray) -> tuple[list[str], np.ndarray]:
    """Designed blendshapes on neutral face `v` (mm, head frame): (names, displacements [E,468,3])."""
    v = np.asarray(v, np.float64)
    x_sign = lambda i: np.sign(v[i, 0]) if v[i, 0] != 0 else 0.0  # noqa: E731  (+1 subject's left)
    out = {}

    # smile: corners up/out/back; infra-orbital cheek up a little.
    c = {i: np.array([4.0 * x_sign(i), 4.0, -2.0]) for i in (61, 291, 78, 308)}
    c |= {i: np.array([0.0, 1.5, 0.5]) for i in (117, 346, 118, 347, 50, 280)}
    out["smile"] = _symmetrise(_spread(v, f, c, 25.0), flip)

    c = {i: np.array([5.0 * x_sign(i), -1.5, -0.5]) for i in (61, 291, 78, 308)}
    c |= {cf.UPPER_LIP_MID: np.array([0, -1.0, -0.5]), cf.LOWER_LIP_MID: np.array([0, 1.0, -0.5])}
    out["mouth_stretch"] = _symmetrise(_spread(v, f, c, 20.0), flip)

    centre = v[cf.LIPS_OUTER + cf.LIPS_INNER].mean(0)
    c = {}
    for i in set(cf.LIPS_OUTER + cf.LIPS_INNER):
        d = -0.3 * (v[i] - centre)
        d[2] = 5.0
        c[i] = d
    out["lip_pucker"] = _symmetrise(_spread(v, f, c, 15.0), flip)

    c = {i: np.array([0.0, 3.0, 1.0]) for i in cf.LIPS_OUTER if v[i, 1] > v[61, 1] and i not in (61, 291)}
    c |= {i: np.array([0.0, 1.0, 0.0]) for i in (129, 358, 98, 327)}
    out["upper_lip_raise"] = _symmetrise(_spread(v, f, c, 12.0), flip)

    c = {i: np.array([0.0, 5.0, 0.0]) for i in cf.RIGHT_EYEBROW + cf.LEFT_EYEBROW}
    c |= {i: np.array([0.0, 3.0, 0.0]) for i in (67, 297, 109, 338, 10, 104, 333, 69, 299)}
    c |= {i: np.array([0.0, 1.0, 0.0]) for i in cf.RIGHT_UPPER_LID + cf.LEFT_UPPER_LID}
    out["brow_raise"] = _symmetrise(_spread(v, f, c, 20.0), flip)

    inner = (55, 107, 65, 66, 285, 336, 295, 296)
    c = {i: np.array([-2.0 * x_sign(i), -3.0, 0.5]) for i in inner}
    c |= {i: np.array([0.0, -1.5, 0.0]) for i in cf.RIGHT_EYEBROW + cf.LEFT_EYEBROW if i not in inner}
    out["brow_lower"] = _symmetrise(_spread(v, f, c, 15.0), flip)

    c = {}
    for up, lo in zip(cf.RIGHT_UPPER_LID, cf.RIGHT_LOWER_LID):
        meet = v[lo] + 0.2 * (v[up] - v[lo])
        c[up], c[lo] = meet - v[up], meet - v[lo]
    right = _spread(v, f, c, 8.0)
    out["eye_close_right"] = right
    out["eye_close_left"] = _mirror(right, flip)

    names = list(EXPRESSIONS)
    return names, np.stack([out[n] for n in names]).astype(np.float64)
