"""Skull error metrics in mm: symmetric Chamfer and point-to-surface distance, overall and per region,
plus the skin–skull penetration check.

Regions (``region_labels``), from the template's part labels and landmarks, in the head frame:

* ``mandible``: part 1.
* ``teeth``: parts 2 and 3 (upper and lower).
* ``face``: cranium vertices anterior to the coronal plane through the porions (z > porion z) and
  below the plane through nasion and both porions (the facial skeleton: orbits, nasal bones,
  zygomas, maxillae, and the anterior cranial base beneath them).
* ``cranial_vault``: the remaining cranium (vault and the posterior cranial base).

Definitions:

* symmetric Chamfer = ½ (mean_a min_b ‖a−b‖ + mean_b min_a ‖a−b‖) over the two vertex sets;
* point-to-surface = mean over predicted vertices of the distance to the true triangle surface
  (per region: the region's predicted vertices to the whole true surface).
  The closest triangle is searched among the triangles incident to the ``k`` nearest true vertices
  and the ``2k`` triangles with the nearest centroids (exact whenever the closest triangle is among
  them; tests check it against trimesh's exhaustive search, and on the template with 1 mm vertex
  noise it is off for a small fraction of points, measured in the test).
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from ..anatomy.surface import SurfaceQuery, vertex_triangles

REGION_NAMES = ("cranial_vault", "face", "mandible", "teeth")


def _find_landmark(names, ids, vertices, *keys) -> np.ndarray:
    low = [str(n).lower() for n in names]
    for key in keys:
        if key in low:
            return vertices[int(ids[low.index(key)])]
    for key in keys:
        hits = [i for i, n in enumerate(low) if key in n]
        if len(hits) == 1:
            return vertices[int(ids[hits[0]])]
    raise ValueError(f"region_labels: template has no landmark named like {keys}; have {list(names)}")


def region_labels(vertices, parts, landmark_names, landmark_ids) -> np.ndarray:
    """Region index per template vertex (order of REGION_NAMES)."""
    v = np.asarray(vertices, np.float64)
    parts = np.asarray(parts)
    if parts.shape != (v.shape[0],):
        raise ValueError(f"region_labels: parts must be [{v.shape[0]}], got {parts.shape}")
    nasion = _find_landmark(landmark_names, landmark_ids, v, "nasion", "n")
    por_l = _find_landmark(landmark_names, landmark_ids, v, "porion_l", "porion_left", "po_l", "left_porion")
    por_r = _find_landmark(landmark_names, landmark_ids, v, "porion_r", "porion_right", "po_r", "right_porion")
    normal = np.cross(por_r - por_l, nasion - por_l)
    if normal[1] < 0:  # orient superior
        normal = -normal
    normal /= np.linalg.norm(normal)
    below = (v - por_l) @ normal < 0
    anterior = v[:, 2] > 0.5 * (por_l[2] + por_r[2])
    labels = np.zeros(v.shape[0], np.uint8)
    labels[(parts == 0) & below & anterior] = 1
    labels[parts == 1] = 2
    labels[np.isin(parts, (2, 3))] = 3
    return labels


def chamfer(a: np.ndarray, b: np.ndarray, tree_a: cKDTree | None = None, tree_b: cKDTree | None = None) -> float:
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
    if len(a) == 0 or len(b) == 0:
        raise ValueError("chamfer: empty point set")
    tree_a = tree_a or cKDTree(a)
    tree_b = tree_b or cKDTree(b)
    d_ab = tree_b.query(a)[0]
    d_ba = tree_a.query(b)[0]
    return 0.5 * (float(d_ab.mean()) + float(d_ba.mean()))


class SkullMetrics:
    """Chamfer and point-to-surface per region for meshes in the template's topology.

    Per-region point-to-surface = mean over the region's predicted vertices of their distance to the
    whole true surface (so a region is not penalised for what lies just across its border).
    """

    def __init__(self, faces, region: np.ndarray, k: int = 4, p2s_stride: int = 1):
        region = np.asarray(region)
        self.region = region
        v = len(region)
        # Point-to-surface on every ``p2s_stride``-th predicted vertex (an unbiased estimate of the
        # mean at a fraction of the cost; Chamfer always uses every vertex).
        self.p2s_sel = np.arange(0, v, max(int(p2s_stride), 1))
        self.masks = {"overall": np.ones(v, bool)}
        for i, name in enumerate(REGION_NAMES):
            mask = region == i
            if not mask.any():
                raise ValueError(f"SkullMetrics: region '{name}' has no vertices")
            self.masks[name] = mask
        self.faces = np.asarray(faces, np.int64)
        self.k = k
        self.vt = vertex_triangles(self.faces, v)  # the topology's table, shared by every true mesh

    def evaluate(self, pred: np.ndarray, true: np.ndarray) -> dict:
        """{region: {'chamfer': mm, 'p2s': mm}} for one predicted vs true mesh ([V,3] each)."""
        pred = np.asarray(pred, np.float64)
        true = np.asarray(true, np.float64)
        if pred.shape != true.shape or pred.shape != (len(self.region), 3):
            raise ValueError(f"SkullMetrics: pred and true must be [{len(self.region)},3], got {pred.shape}, {true.shape}")
        p2s = np.full(len(pred), np.nan)
        surface = SurfaceQuery(true, self.faces, k=self.k, vt=self.vt, centroid_k=2 * self.k)
        p2s[self.p2s_sel] = surface.closest(pred[self.p2s_sel], signed=False)[1]
        out = {}
        for name, mask in self.masks.items():
            out[name] = {"chamfer": chamfer(pred[mask], true[mask]), "p2s": float(np.nanmean(p2s[mask]))}
        return out


def skin_penetration(skull_vertices, face_vertices, face_faces, max_depth_mm: float | None = None, tol_mm: float = 0.0):
    """Skull vertices lying outside the skin surface of the (open) 468-vertex face mesh.

    The same rule as the anatomy build and its validation (anatomy.skin.covered): for each skull
    vertex the closest point on the face surface is found; its signed offset along the interpolated
    outward skin normal is > ``tol_mm`` if the bone pokes through. Vertices whose closest point lies
    on the mesh border (forehead edge, eye and mouth openings) are outside the skin's footprint and
    not judged; nor are those farther than ``max_depth_mm`` (default: the anatomy's COVER_DEPTH_MM)
    from the skin. Returns dict(judged=count, penetrating=count, max_depth=mm).
    """
    from ..anatomy.skin import COVER_DEPTH_MM, covered
    from ..anatomy.surface import boundary_vertices, wound_anterior

    depth = COVER_DEPTH_MM if max_depth_mm is None else max_depth_mm
    sk = np.asarray(skull_vertices, np.float64)
    fv = np.asarray(face_vertices, np.float64)
    ff = wound_anterior(fv, face_faces)
    _, _, tri, bary, signed = SurfaceQuery(fv, ff, k=6).closest(sk)
    judged = covered(bary, signed, ff[tri], boundary_vertices(ff, len(fv)))
    judged &= np.abs(signed) <= depth
    pen = judged & (signed > tol_mm)
    return {
        "judged": int(judged.sum()),
        "penetrating": int(pen.sum()),
        "max_depth": float(signed[pen].max()) if pen.any() else 0.0,
    }
