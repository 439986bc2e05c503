"""Skin clearance: the decoded skull is kept inside the face it was predicted from.

The regressor's ~1-2 mm errors can put bone through thin skin: 68 of 300 held-out skulls did on the clean template
before this step (benchmarks/results/skull_eval.md, "before skin clearance"). The decoder
therefore ends with a geometric clearing against the identity face ``face_mean + shape·basis``
(neutral expression, posed by the same jaw angle; bone does not follow expressions):

* *risk* skull vertices are those that came within RISK_DEPTH_MM of the skin in a training subject
  (true skulls; predictions are off by 1-2 mm, so bone that stays deeper does not reach the skin);
* the SEARCH risk vertices nearest the skin (by the distance to the tangent plane at a fixed anchor
  point) find their closest point on the face among fixed candidate triangles (those closest in
  training subjects, then the anchor triangle's neighbours), with the same signed distance and the
  same "covered" rule as the anatomy build and the evaluation (anatomy.skin.covered);
* where bone is less than CLEARANCE_MM inside the skin, the deficit is spread as
  ``max_j need_j · kernel_ij`` (compact Wendland kernel over NEIGHBOURS risk vertices, 1 on
  itself, so a vertex gets at least its own need and its neighbours a smooth share) and each
  vertex moves inward along the face normal at its anchor point;
* one round (a graph has no data-dependent loop); away from the skin nothing moves.

Everything is gathers and elementwise ops, so it exports to ONNX and both runtimes get it for free.
"""
from __future__ import annotations

import numpy as np
import torch
from scipy.spatial import cKDTree
from torch import nn

from ..anatomy.skin import COVER_DEPTH_MM, covered
from ..anatomy.surface import SurfaceQuery, boundary_vertices, vertex_triangles, wound_anterior

CLEARANCE_MM = 1.0
RISK_DEPTH_MM = 4.0
NEIGHBOURS = 8
CANDIDATES = 6
SEARCH = 256  # risk vertices nearest the skin that get the exact closest-point search
TABLE_SUBJECTS = 400  # training subjects the candidate triangles are collected from

TABLE_KEYS = ("clear_faces", "clear_vertex_tris", "clear_boundary", "clear_risk_ids", "clear_candidates",
              "clear_anchor_tris", "clear_anchor_bary", "clear_neighbours", "clear_radius",
              "face_mean", "face_shape_basis", "face_jaw_weights")


def closest_in_training(skulls: np.ndarray, faces: np.ndarray, ff: np.ndarray, border: np.ndarray):
    """Per skull vertex: the largest signed skin distance over the training pairs where the skin
    covers it (-inf if never), and per pair the closest face triangle where it lay within
    RISK_DEPTH_MM of the skin (-1 elsewhere)."""
    max_signed = np.full(skulls.shape[1], -np.inf)
    closest_tri = np.full(skulls.shape[:2], -1, np.int64)
    for i, (s, fv) in enumerate(zip(np.asarray(skulls, np.float64), np.asarray(faces, np.float64))):
        _, _, tri, bary, signed = SurfaceQuery(fv, ff, k=6).closest(s)
        ok = covered(bary, signed, ff[tri], border) & (np.abs(signed) <= COVER_DEPTH_MM)
        max_signed[ok] = np.maximum(max_signed[ok], signed[ok])
        near = ok & (signed > -RISK_DEPTH_MM)
        closest_tri[i, near] = tri[near]
    return max_signed, closest_tri


def build_tables(mean_skull: np.ndarray, train_skulls: np.ndarray, train_faces: np.ndarray,
                 face_mean: np.ndarray, face_shape_basis: np.ndarray, face_jaw_weights: np.ndarray,
                 faces: np.ndarray) -> dict[str, np.ndarray]:
    """The fixed index tables of :class:`SkinClearance` from training pairs (skull [S,V,3] and the
    face model's reconstruction of the same subjects' faces [S,468,3], both at jaw 0).

    Indices are int16 where they fit (the bundle size budget; the graph casts them), weights come
    from distances on the mean skull computed in the graph, so nothing float is stored but the anchors."""
    ff = wound_anterior(face_mean, faces)
    fm = np.asarray(face_mean, np.float64)
    nf = len(fm)
    border = boundary_vertices(ff, nf)
    sk = np.asarray(train_skulls, np.float64)
    max_signed, closest_tri = closest_in_training(sk, train_faces, ff, border)
    near_any = max_signed > -RISK_DEPTH_MM
    risk = np.flatnonzero(near_any)
    if len(risk) <= NEIGHBOURS:
        raise ValueError(f"skin clearance: only {len(risk)} skull vertices come within {RISK_DEPTH_MM} mm of the "
                         "skin in the training pairs")
    # Anchors on the mean face: where each vertex's inward direction is read.
    ms = np.asarray(mean_skull, np.float64)
    _, _, a_tri, a_bary, _ = SurfaceQuery(fm, ff, k=6).closest(ms[risk])
    vt = vertex_triangles(ff, nf)
    cand = np.zeros((len(risk), CANDIDATES), np.int64)
    for i, v in enumerate(risk):
        t_v, n_v = np.unique(closest_tri[:, v][closest_tri[:, v] >= 0], return_counts=True)
        order = [int(t) for t in t_v[np.lexsort((t_v, -n_v))]]  # most often closest first
        ring = [int(t) for c in ff[a_tri[i]] for t in vt[c] if t >= 0]
        lst = list(dict.fromkeys(order + ring))[:CANDIDATES]
        cand[i] = lst + [lst[0]] * (CANDIDATES - len(lst))  # repeats are harmless (same distance)
    # Smoothing neighbours within the risk set (self first); each vertex's kernel radius is the
    # distance to its first neighbour left out, so the compact kernel is never cut off.
    dist, nbr = cKDTree(ms[risk]).query(ms[risk], NEIGHBOURS + 1)
    vt_pad = np.where(vt >= 0, vt, len(ff))  # the padding points at an extra zero-normal triangle
    idx = np.int16 if max(sk.shape[1], len(ff) + 1) <= np.iinfo(np.int16).max else np.int32
    return {
        "clear_faces": ff.astype(idx), "clear_vertex_tris": vt_pad.astype(idx),
        "clear_boundary": border.astype(np.uint8), "clear_risk_ids": risk.astype(idx),
        "clear_candidates": cand.astype(idx), "clear_anchor_tris": a_tri.astype(idx),
        "clear_anchor_bary": a_bary.astype(np.float16), "clear_neighbours": nbr[:, :NEIGHBOURS].astype(idx),
        "clear_radius": dist[:, NEIGHBOURS].astype(np.float16),
        "face_mean": fm.astype(np.float32), "face_shape_basis": np.asarray(face_shape_basis, np.float32),
        "face_jaw_weights": np.asarray(face_jaw_weights, np.float32),
    }


def _cross(u, v):
    return torch.stack([u[..., 1] * v[..., 2] - u[..., 2] * v[..., 1], u[..., 2] * v[..., 0] - u[..., 0] * v[..., 2],
                        u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0]], -1)


def _norm(x):
    return torch.sqrt((x * x).sum(-1))


def _closest_weights(d1, d2, aa, bc, cc):
    """Barycentric weights (v, w) of b and c of the closest point on triangles (a, b, c), the region
    tests of cranio.scan_fit.closest_point_on_triangles (Ericson 5.1.5) in its precedence, written
    with d1 = ab·ap, d2 = ac·ap and the triangle's own aa = ab·ab, bc = ab·ac, cc = ac·ac so that
    only two dot products per (point, triangle) pair are needed."""
    d3, d4, d5, d6 = d1 - aa, d2 - bc, d1 - bc, d2 - cc
    va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2

    def safe(x):
        return torch.where(torch.abs(x) < 1e-18, torch.full((), 1e-18, dtype=x.dtype), x)

    denom = safe(va + vb + vc)
    v, w = vb / denom, vc / denom
    # Scalars, not zeros_like: Shape ops on empty batches (N = 0) trip ORT's buffer reuse.
    zero, one = torch.zeros((), dtype=d1.dtype), torch.ones((), dtype=d1.dtype)
    # Fewer nodes, the same numbers (issue #13): with e1 = d3 - d4 = -(d4 - d3), e2 = d6 - d5 =
    # -(d5 - d6), edge bc's t = e1 / (e1 + e2) is bitwise (d4 - d3) / ((d4 - d3) + (d5 - d6)) (negation
    # is exact); "x <= 0 & y <= 0" is max(x, y) <= 0; and in the lanes where an edge's t is used its
    # denominator has a known sign (bc: <= 0, ac and ab: >= 0), so safe() there is one Clip.
    e1, e2 = d3 - d4, d6 - d5
    t = e1 / torch.clamp(e1 + e2, max=-1e-18)
    regions = [(torch.maximum(torch.maximum(va, e1), e2) <= 0, 1 - t, t)]  # edge bc
    t = d2 / torch.clamp(d2 - d6, min=1e-18)
    regions.append(((torch.maximum(vb, d6) <= 0) & (d2 >= 0), zero, t))  # edge ac
    t = d1 / torch.clamp(d1 - d3, min=1e-18)
    regions.append(((torch.maximum(vc, d3) <= 0) & (d1 >= 0), t, zero))  # edge ab
    regions.append(((d6 >= 0) & (d5 <= d6), zero, one))  # vertex c
    regions.append(((d3 >= 0) & (d4 <= d3), one, zero))  # vertex b
    regions.append((torch.maximum(d1, d2) <= 0, zero, zero))  # vertex a
    for mask, rv, rw in regions:  # later regions take precedence, as in the numpy version
        v, w = torch.where(mask, rv, v), torch.where(mask, rw, w)
    return v, w


class SkinClearance(nn.Module):
    """(risk vertices [N,R,3], face vertices [N,468,3]) float64 -> inward displacement of the risk
    vertices [N,R,3].

    The mean skull ``rest`` [V,3] gives the smoothing weights: a Wendland kernel (1 − d/r)⁴(4d/r + 1)
    over each risk vertex's NEIGHBOURS, r = the distance to the first neighbour left out. They are
    a fixed function of constants, computed here in float64 and stored in the graph ([R,K] doubles):
    ONNX Runtime used to fold them at every session load."""

    def __init__(self, tables: dict[str, np.ndarray], rest: np.ndarray):
        super().__init__()
        for k in TABLE_KEYS[:9]:
            self.register_buffer(k, torch.from_numpy(np.ascontiguousarray(tables[k])))
        self.search = min(SEARCH, len(tables["clear_risk_ids"]))
        self.register_buffer("kernel", torch.from_numpy(kernel_weights(tables, rest)))
        # Per face triangle and corner j: the edge opposite j lies on the mesh border, corner j is a
        # border vertex ([F,6] bool; anatomy.skin.covered's test of the closest point).
        fb = np.asarray(tables["clear_boundary"], bool)[np.asarray(tables["clear_faces"], np.int64)]  # [F,3]
        edge = np.stack([fb[:, (j + 1) % 3] & fb[:, (j + 2) % 3] for j in range(3)], 1)
        self.register_buffer("tri_border", torch.from_numpy(np.concatenate([edge, fb], 1)))

    def normals(self, ab: torch.Tensor, ac: torch.Tensor) -> torch.Tensor:
        """Area-weighted vertex normals (unnormalised) from the triangles' edge vectors [N,F,3]."""
        tn = _cross(ab, ac)
        tn = torch.cat([tn, tn[:, :1] * 0.0], 1)  # the padding triangle
        vt = self.clear_vertex_tris.long()  # [468,m]
        # Sum over each vertex's m triangles as one small MatMul (a ReduceSum over the middle axis
        # is several times slower in ONNX Runtime).
        summed = torch.eye(3, dtype=tn.dtype).repeat(vt.shape[1], 1)  # [3m,3]
        return tn[:, vt].reshape(-1, vt.shape[0], 3 * vt.shape[1]) @ summed

    def forward(self, p: torch.Tensor, face: torch.Tensor) -> torch.Tensor:
        """N >= 1: ONNX Runtime cannot broadcast the tables against an empty batch (the decoder pads)."""
        f = self.clear_faces.long()
        ta = face[:, f[:, 0]]
        ab, ac = face[:, f[:, 1]] - ta, face[:, f[:, 2]] - ta  # [N,F,3] per face triangle
        vn = self.normals(ab, ac)
        # The anchor points and normals: one gather of (position | normal) rows at the anchor triangles'
        # corners, weighted by the barycentric weights expanded to the rows they multiply (a [R,1] *
        # [N,R,3] broadcast costs ONNX Runtime several times a same-shape product), summed over corners.
        # (A ReduceSum over the corner axis of one [N,3,R,6] gather is slower than three gathers.)
        anchor = f[self.clear_anchor_tris.long()]  # [R,3]
        r = anchor.shape[0]
        w = self.clear_anchor_bary.to(face.dtype).t().reshape(3, r, 1).expand(3, r, 6)  # folded at load
        fv = torch.cat([face, vn], -1)  # [N,468,6]
        ad = w[0] * fv[:, anchor[:, 0]] + w[1] * fv[:, anchor[:, 1]] + w[2] * fv[:, anchor[:, 2]]  # [N,R,6]
        a_pt, dirs = ad[..., :3], ad[..., 3:]
        inv = 1.0 / torch.clamp(_norm(dirs), min=1e-12)  # [N,R]: dirs * inv is the unit anchor normal
        # One round: the closest of each risk vertex's candidate triangles, its signed distance, the
        # push along the anchor normal. One round leaves no held-out skull through the skin
        # (skull_eval.md); a second would be a search that torch and ORT can break differently at
        # exact ties between adjacent triangles. The exact search runs on the SEARCH vertices
        # nearest the skin by the anchor-plane distance (the held-out results are measured with it).
        plane = ((p - a_pt) * dirs).sum(-1) * inv  # [N,R], positive outside
        sel = torch.topk(plane, self.search, dim=1).indices  # [N,S]
        ct = self.clear_candidates.long()[sel]  # [N,S,T] triangle ids
        # Per-batch rows by one flat gather each; each candidate triangle's corner, edges and corner
        # normals come from one [N*F, 18] table.
        nb = torch._shape_as_tensor(p)[0]
        rows = (torch.arange(nb) * p.shape[1]).reshape(-1, 1) + sel  # [N,S] rows of p.reshape(-1, 3)
        pf = p.reshape(-1, 3)
        ps = pf[rows]  # [N,S,3]
        f3 = f.shape[0]
        tt = torch.cat([ta, ab, ac, vn[:, f].reshape(-1, f3, 9)], -1).reshape(-1, 18)
        g = tt[(torch.arange(nb) * f3).reshape(-1, 1, 1) + ct]  # [N,S,T,18]
        # ap per (vertex, candidate) by a gather of p's rows, not a [N,S,1,3] - [N,S,T,3] broadcast
        ap = pf[rows.unsqueeze(-1).expand(ct.shape)] - g[..., 0:3]  # [N,S,T,3]
        e_ab, e_ac = g[..., 3:6], g[..., 6:9]
        d1, d2 = (e_ab * ap).sum(-1), (e_ac * ap).sum(-1)
        aa, bc, cc = (e_ab * e_ab).sum(-1), (e_ab * e_ac).sum(-1), (e_ac * e_ac).sum(-1)
        bv, bw = _closest_weights(d1, d2, aa, bc, cc)
        dist2 = (ap * ap).sum(-1) - 2 * (bv * d1 + bw * d2) + bv * bv * aa + 2 * bv * bw * bc + bw * bw * cc
        # The nearest candidate (the first of exact ties) and its table row, weights and border flags.
        am = torch.argmin(dist2, dim=-1, keepdim=True)  # [N,S,1]
        ta_p, ab_p, ac_p, n0, n1, n2 = torch.gather(g, 2, am.unsqueeze(-1).expand(-1, -1, 1, 18)).squeeze(2).split(3, -1)
        bv, bw = torch.gather(bv, 2, am), torch.gather(bw, 2, am)  # [N,S,1]
        flags = self.tri_border[torch.gather(ct, 2, am).squeeze(-1)]  # [N,S,6]
        b0 = 1 - bv - bw
        pq = ps - ta_p - bv * ab_p - bw * ac_p  # p - q, q the closest point
        nrm = b0 * n0 + bv * n1 + bw * n2
        signed = torch.sign((pq * nrm).sum(-1)) * _norm(pq)  # [N,S]
        # anatomy.skin.covered: the closest point is not on the mesh border, and not too deep. On the
        # border: on an edge (its opposite weight ~0) whose both corners are border vertices, or at a
        # border corner (its weight ~1); tri_border holds those two flags per corner.
        bary = torch.cat([b0, bv, bw], -1)  # [N,S,3]
        on_b = (torch.cat([bary < 1e-6, bary > 1 - 1e-6], -1) & flags).any(-1)
        judged = (~on_b) & (torch.abs(signed) <= COVER_DEPTH_MM)
        need = torch.where(judged, torch.clamp(signed + CLEARANCE_MM, min=0.0), torch.zeros((), dtype=signed.dtype))
        need = torch.scatter(plane * 0.0, 1, sel, need)  # back to all risk vertices [N,R]
        push = (self.kernel * need[:, self.clear_neighbours.long()]).amax(-1)  # [N,R]
        return (push * inv).unsqueeze(-1) * dirs


def kernel_weights(tables: dict[str, np.ndarray], rest: np.ndarray) -> np.ndarray:
    """[R,NEIGHBOURS] float64 Wendland weights of each risk vertex's neighbours on the mean skull."""
    x = np.asarray(rest, np.float32).astype(np.float64)[np.asarray(tables["clear_risk_ids"], np.int64)]
    nb = x[np.asarray(tables["clear_neighbours"], np.int64)]
    d = np.sqrt(((nb - x[:, None]) ** 2).sum(-1)) / np.asarray(tables["clear_radius"], np.float64)[:, None]
    u = np.maximum(1 - d, 0.0)
    return np.ascontiguousarray(u ** 4 * (4 * d + 1))
