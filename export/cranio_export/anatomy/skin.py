"""Skin over bone: the MediaPipe canonical face placed over a skull with table soft-tissue thickness.

Fit once, on the template skull (``SkinModel.__init__``):

1. Table landmarks: each usable row of soft_tissue/fstt.csv pairs a bony landmark of the template
   with a soft-tissue vertex of the canonical face (MediaPipe index: fixed for the midline points,
   nearest vertex after step 2 for bilateral ones; vertex and opisthocranion lie outside the face
   mesh and are not used).
2. Similarity (Umeyama) of the canonical face onto the targets bone + mean thickness * n
   (n: outward skull normal at the bony landmark), then a thin-plate warp of the face that puts
   every table soft vertex exactly on its target.
3. Anchors: each face vertex i is tied to a skull point b_i (barycentric on a skull triangle),
   a direction u_i (in that triangle's local frame) and a thickness t0_i so that
   face_i = b_i + t0_i u_i. Table vertices anchor at their bony landmark along n; all other
   vertices at their closest skull point (clearance pushed to >= MIN_CLEARANCE_MM).

Per subject (``place``):

* body-fat factor f ~ N(0,1); per table landmark deviation
  delta_j = sd_j (rho_j f + sqrt(1 - rho_j^2) e_j), e_j standard normal shared 80 % between the
  two sides; rho_j = 0.7 at the thick cheek/jaw sites (supra/infra-M2, mid-ramus, gonion,
  mid-mandibular border), 0.4 elsewhere (assumptions: the tables give no correlations; CT studies
  report BMI effects mostly at those sites). Tables are pooled over sex, so thickness has no sex
  term; sex acts through the skull.
* thickness field t_i = t0_i + mean(delta) + RBF_i(delta - mean(delta)) (Gaussian RBF, 12 mm),
  exact at the table vertices; face_i = b'_i + t_i u'_i on the deformed skull.
* own variation not fixed by bone: nose tip (projection, length, alar width), lips (protrusion,
  vermilion height) and eyelids (opening), as smooth local displacement fields.
* any face vertex closer than MIN_CLEARANCE_MM to the skull, or inside it, is pushed out along the
  skull normal, so there is no skin-skull penetration (validated in validate.py and the tests).
"""
from __future__ import annotations

import numpy as np

from . import canonical_face as cf
from .sources import fstt_rows
from .surface import SurfaceQuery, vertex_normals
from .template import Template

MIN_CLEARANCE_MM = 1.5
MAX_PUSH_MM = 2.0
WATCH_MM = 8.0
TEMPLATE_WATCH_MM = 15.0
RBF_SIGMA_MM = 12.0

# table code -> (bony landmark base name, MediaPipe soft vertex or None = nearest after alignment)
TABLE_LANDMARKS = {
    "g-g'": ("glabella", 9), "n-se'": ("nasion", 168), "mn-mn'": ("midnasale", None),
    "rhi-rhi'": ("rhinion", None), "ss-sn'": ("subspinale", 2), "mp-mp'": ("mid_philtrum", 164),
    "pr-ls'": ("prosthion", 0), "id-li'": ("infradentale", 17), "sm-sm'": ("supramentale", 18),
    "pg-pg'": ("pogonion", 199), "gn-gn'": ("gnathion", 175), "me-me'": ("menton", 152),
    "mso-mso'": ("mid_supraorbital", None), "mio-mio'": ("mid_infraorbital", None),
    "ac-ac'": ("alar_curvature", None), "zy-zy'": ("zygion", None), "sC-sC'": ("supracanine", None),
    "iC-iC'": ("infracanine", None), "ecm2-sM2'": ("ectomolare", None), "ecm2-iM2'": ("infra_m2", None),
    "mr-mr'": ("mid_ramus", None), "go-go'": ("gonion", None), "mmb-mmb'": ("mid_mandibular_border", None),
}
NASAL_DORSUM = [6, 197, 195, 5]
FAT_SENSITIVE = {"ecm2-sM2'", "ecm2-iM2'", "mr-mr'", "go-go'", "mmb-mmb'"}
NOT_ON_FACE_MESH = {"op-op'", "v-v'"}


# Direction in which the table thickness is laid off from the bony landmark. Lip, philtrum and chin
# thicknesses are measured horizontally forward in the (cephalometric) source studies; at the
# alveolar crest (prosthion, infradentale) the bone normal points up or down and would stack the
# lips on each other. Menton is measured downward, gnathion down-forward; elsewhere the outward
# bone normal averaged over 8 mm.
FIXED_DIRECTION = {"pr-ls'": (0, 0, 1), "id-li'": (0, 0, 1), "ss-sn'": (0, 0, 1), "mp-mp'": (0, 0, 1),
                   "sm-sm'": (0, 0, 1), "pg-pg'": (0, 0, 1), "gn-gn'": (0, -0.7071, 0.7071),
                   "me-me'": (0, -1, 0)}
NORMAL_RADIUS_MM = 8.0


def thickness_direction(code: str, X: np.ndarray, vn: np.ndarray, vid: int) -> np.ndarray:
    if code in FIXED_DIRECTION:
        return np.asarray(FIXED_DIRECTION[code], np.float64)
    near = np.linalg.norm(X - X[vid], axis=1) < NORMAL_RADIUS_MM
    n = vn[near].sum(0)
    n /= np.linalg.norm(n)
    return n


def table_entries():
    """[(code, name, bone landmark, soft index or None, mean, sd, bilateral)] from fstt.csv (the
    first row of each code: T-table; the Lebanese cephalometric rows are kept for validation only)."""
    out, seen = [], set()
    for r in fstt_rows():
        code = r["landmark_code"]
        if code in seen or code not in TABLE_LANDMARKS:
            continue
        seen.add(code)
        bone, soft = TABLE_LANDMARKS[code]
        out.append((code, r["landmark"], bone, soft, r["mean_mm"], r["sd_mm"],
                    r["midline_or_bilateral"] == "bilateral"))
    missing = set(TABLE_LANDMARKS) - seen
    if missing:
        raise ValueError(f"soft_tissue/fstt.csv: rows missing for {sorted(missing)}")
    return out


def _umeyama(src: np.ndarray, dst: np.ndarray):
    mu_s, mu_d = src.mean(0), dst.mean(0)
    a, b = src - mu_s, dst - mu_d
    U, S, Vt = np.linalg.svd(b.T @ a / len(src))
    d = np.sign(np.linalg.det(U @ Vt))
    D = np.diag([1, 1, d])
    R = U @ D @ Vt
    s = (S * np.diag(D)).sum() / (a ** 2).sum(1).mean()
    return s, R, mu_d - s * R @ mu_s


def _tps_warp(P: np.ndarray, Dp: np.ndarray, X: np.ndarray) -> np.ndarray:
    from .population import tps_operator

    M, _ = tps_operator(P, X)
    return X + M @ Dp


def _local_frames(v: np.ndarray, f: np.ndarray, tri: np.ndarray, bary: np.ndarray, vn: np.ndarray):
    """Orthonormal frames [N,3,3] (rows e1, e2, n) at barycentric points of triangles."""
    t = f[tri]
    n = (bary[:, :, None] * vn[t]).sum(1)
    ln = np.linalg.norm(n, axis=1, keepdims=True)
    tn = np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]])      # fallback: triangle normal
    n = np.where(ln > 1e-3, n, tn)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    e = v[t[:, 1]] - v[t[:, 0]]
    e1 = e - (e * n).sum(1, keepdims=True) * n
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    e2 = np.cross(n, e1)
    return np.stack([e1, e2, n], 1)


class SkinModel:
    def __init__(self, template: Template):
        self.t = template
        lm = template.lm_index()
        X = template.vertices.astype(np.float64)
        self.faces_skull = template.faces.astype(np.int64)
        q = SurfaceQuery(X, self.faces_skull)
        self.vt = q.vt
        vn = q.vn
        face0, self.faces = cf.load_canonical()
        face0 = face0.astype(np.float64)
        flip = cf.flip_map()
        entries = table_entries()
        # targets for every table landmark (bilateral: both sides)
        rows = []   # (code, side, bone vertex id, soft index or None, mean, sd)
        for code, name, bone, soft, mean, sd, bilat in entries:
            for side in (("L", "R") if bilat else ("",)):
                bname = f"{bone}_{side}" if side else bone
                rows.append((code, side, lm[bname], soft, mean, sd))
        self.directions = np.array([thickness_direction(r[0], X, vn, r[2]) for r in rows])
        tgt = np.array([X[r[2]] + r[4] * d for r, d in zip(rows, self.directions)])
        mid = [i for i, r in enumerate(rows) if r[3] is not None]
        s, R, tr = _umeyama(face0[[rows[i][3] for i in mid]], tgt[mid])
        face1 = s * face0 @ R.T + tr
        # bilateral and dorsum soft vertices: nearest face vertex to the target (left side), mirrored
        excluded = set(cf.LIPS_OUTER + cf.LIPS_INNER + cf.LEFT_EYE + cf.RIGHT_EYE)
        allowed = np.array([i for i in range(cf.NUM_VERTICES) if i not in excluded])
        # (each face vertex serves at most one table landmark: nearest unused vertex)
        soft = [r[3] if r[3] is not None else -1 for r in rows]
        used = {si for si in soft if si >= 0}
        for k, (code, side, b, si, _, _) in enumerate(rows):
            if si is not None or side == "R":
                continue
            c = np.array(NASAL_DORSUM) if side == "" else allowed[face1[allowed, 0] > 1.0]
            c = np.array([i for i in c if i not in used])
            soft[k] = int(c[np.argmin(np.linalg.norm(face1[c] - tgt[k], axis=1))])
            used.add(soft[k])
        for k, r in enumerate(rows):          # right = mirror of left
            if r[1] == "R":
                kl = next(j for j, rr in enumerate(rows) if rr[0] == r[0] and rr[1] == "L")
                soft[k] = int(flip[soft[kl]])
        soft = np.asarray(soft)
        if len(set(soft.tolist())) != len(soft):
            raise ValueError("two table landmarks map to the same face vertex")
        face2 = _tps_warp(face1[soft], tgt - face1[soft], face1)
        face2, _ = clear_of_bone(face2, self.faces, X, self.faces_skull, self.vt, exact_inside=True)
        # bone that can come near the skin of any subject (the warps move it by a few mm): the
        # per-subject clearing watches only these skull vertices; validate.py checks all of them
        from scipy.spatial import cKDTree

        d, _ = cKDTree(face2).query(X, distance_upper_bound=25.0)
        cand = np.nonzero(np.isfinite(d))[0]
        _, _, _, _, fsd = SurfaceQuery(face2, self.faces.astype(np.int64), k=6).closest(X[cand])
        self.watch = cand[fsd > -TEMPLATE_WATCH_MM]
        # anchors
        _, _, tri, bary, sd = q.closest(face2)
        base = (bary[:, :, None] * X[self.faces_skull[tri]]).sum(1)
        u = face2 - base
        t0 = np.linalg.norm(u, axis=1)
        u = u / np.maximum(t0[:, None], 1e-9)
        inside = sd < MIN_CLEARANCE_MM
        n_at = (bary[:, :, None] * vn[self.faces_skull[tri]]).sum(1)
        n_at /= np.linalg.norm(n_at, axis=1, keepdims=True)
        u[inside] = n_at[inside]
        t0[inside] = MIN_CLEARANCE_MM
        # table vertices: anchored at their bony landmark along the normal, at the table mean
        for k, (code, side, b, _, mean, _) in enumerate(rows):
            i = soft[k]
            j = np.nonzero(self.vt[b] >= 0)[0][0]
            tri[i] = self.vt[b, j]
            bary[i] = (self.faces_skull[tri[i]] == b).astype(np.float64)
            u[i] = self.directions[k]
            t0[i] = mean
        frames = _local_frames(X, self.faces_skull, tri, bary, vn)
        self.anchor_tri, self.anchor_bary = tri, bary
        self.anchor_dir_local = np.einsum("nij,nj->ni", frames, u)
        self.t0 = t0
        self.rows, self.soft = rows, soft
        self.table_names = [f"{r[0]}{('_' + r[1]) if r[1] else ''}" for r in rows]
        self.mean = np.array([r[4] for r in rows])
        self.sd = np.array([r[5] for r in rows])
        self.rho = np.array([0.7 if r[0] in FAT_SENSITIVE else 0.4 for r in rows])
        self.codes = [r[0] for r in rows]
        ucodes = sorted(set(self.codes))
        self.code_index = np.array([ucodes.index(c) for c in self.codes])
        self.n_codes = len(ucodes)
        self.sides = np.array([r[1] for r in rows])
        # thickness-deviation RBF on the fitted template face
        P = face2[soft]
        K = np.exp(-0.5 * (np.linalg.norm(P[:, None] - P[None], axis=-1) / RBF_SIGMA_MM) ** 2)
        Kx = np.exp(-0.5 * (np.linalg.norm(face2[:, None] - P[None], axis=-1) / RBF_SIGMA_MM) ** 2)
        self.rbf = Kx @ np.linalg.inv(K + 1e-8 * np.eye(len(P)))      # [468, T]
        self.template_face = face2
        self.vn_template = vn
        self._own_variation_fields(face2)

    def _own_variation_fields(self, face: np.ndarray) -> None:
        """Smooth weights of the nose tip, lips and eyelids on the fitted template face."""
        def bump(centre, sigma):
            return np.exp(-0.5 * (np.linalg.norm(face - centre, axis=1) / sigma) ** 2)

        self.w_nose = bump(face[cf.PRONASALE], 9.0)
        ala = [i for i in range(cf.NUM_VERTICES) if abs(face[i, 0]) > 8]
        self.w_ala = np.zeros(len(face))
        nose_centre = face[cf.SUBNASALE] + np.array([0, 5.0, 0])
        self.w_ala[ala] = bump(nose_centre, 11.0)[ala]
        mouth = 0.5 * (face[cf.STOMION_UPPER] + face[cf.STOMION_LOWER])
        self.w_lips = bump(mouth, 10.0)
        self.w_upper_lip = np.zeros(len(face))
        self.w_upper_lip[cf.UPPER_LIP] = 1.0
        self.w_lower_lip = np.zeros(len(face))
        self.w_lower_lip[cf.LOWER_LIP] = 1.0
        self.w_upper_lid = np.zeros(len(face))
        self.w_upper_lid[cf.RIGHT_UPPER_LID + cf.LEFT_UPPER_LID] = 1.0
        self.x_face = face[:, 0]

    def draw_thickness(self, rng: np.random.Generator, n: int):
        """(fat factor [n], thickness per table landmark [n,T])."""
        fat = rng.standard_normal(n)
        common = rng.standard_normal((n, self.n_codes))
        own = rng.standard_normal((n, len(self.rows)))
        e = np.where(self.sides == "", common[:, self.code_index],
                     np.sqrt(0.8) * common[:, self.code_index] + np.sqrt(0.2) * own)
        delta = self.sd * (self.rho * fat[:, None] + np.sqrt(1 - self.rho ** 2) * e)
        thick = np.maximum(self.mean + delta, 0.3 * self.mean)
        return fat, thick

    def place(self, rng: np.random.Generator, skulls: np.ndarray, sex: np.ndarray):
        """(faces [S,468,3], fat factor [S], drawn table thickness [S,T]) for skulls [S,V,3]."""
        S = len(skulls)
        fat, thick = self.draw_thickness(rng, S)
        own = rng.standard_normal((S, 7))
        faces = np.empty((S, cf.NUM_VERTICES, 3), np.float64)
        for s in range(S):
            faces[s] = self.place_one(skulls[s].astype(np.float64), thick[s], own[s])
        return faces, fat, thick

    def place_one(self, skull: np.ndarray, thick: np.ndarray, own: np.ndarray) -> np.ndarray:
        f = self.faces_skull
        vn = vertex_normals(skull, f)
        tri, bary = self.anchor_tri, self.anchor_bary
        base = (bary[:, :, None] * skull[f[tri]]).sum(1)
        frames = _local_frames(skull, f, tri, bary, vn)
        u = np.einsum("nij,ni->nj", frames, self.anchor_dir_local)
        delta = thick - self.mean
        dm = delta.mean()
        t = self.t0 + dm + self.rbf @ (delta - dm)
        t[self.soft] = thick                                  # exact at the table vertices
        face = base + np.maximum(t, MIN_CLEARANCE_MM)[:, None] * u
        # own variation (mm): nose projection, nose length, alar width (relative), lip protrusion,
        # upper / lower vermilion height, upper-lid opening
        face[:, 2] += 2.0 * own[0] * self.w_nose
        face[:, 1] += -1.5 * own[1] * self.w_nose
        face[:, 0] += 0.06 * own[2] * self.w_ala * self.x_face
        face[:, 2] += 1.5 * own[3] * self.w_lips
        face[:, 1] += 0.8 * own[4] * self.w_upper_lip * self.w_lips
        face[:, 1] -= 0.8 * own[5] * self.w_lower_lip * self.w_lips
        face[:, 1] += 0.7 * own[6] * self.w_upper_lid
        q = SurfaceQuery(skull, f, vt=self.vt, vn=vn)
        watch = None
        for _ in range(4):                  # alternate until neither step moves anything
            pushed = push_out(face, q)
            cleared, watch = clear_of_bone(pushed, self.faces, skull, f, self.vt, watch=watch,
                                           candidates=self.watch)
            done = np.array_equal(pushed, face) and np.array_equal(cleared, pushed)
            face = cleared
            if done:
                break
        return face


def push_out(face: np.ndarray, q: SurfaceQuery, clearance: float = MIN_CLEARANCE_MM, rounds: int = 3) -> np.ndarray:
    """Move face vertices closer than `clearance` to the skull (or inside it) out along the normal
    (returns the same array object when nothing had to move)."""
    faces = q.f
    moved = False
    for _ in range(rounds):
        c, _, tri, bary, sd = q.closest(face)
        bad = sd < clearance
        if not bad.any():
            break
        n = (bary[bad, :, None] * q.vn[faces[tri[bad]]]).sum(1)
        ln = np.linalg.norm(n, axis=1, keepdims=True)
        # at a thin plate's edge the vertex normals of both sides cancel: go forward instead
        n = np.where(ln > 1e-3, n / np.maximum(ln, 1e-12), np.array([0.0, 0.0, 1.0]))
        if not moved:
            face, moved = face.copy(), True
        face[bad] = c[bad] + clearance * n
    else:
        # still too close after `rounds` (e.g. between a tooth root and the maxilla, the normals
        # disagree): march those vertices forward until they clear
        _, _, _, _, sd = q.closest(face)
        bad = np.nonzero(sd < clearance)[0]
        for _ in range(40):
            if len(bad) == 0:
                break
            face[bad, 2] += 0.5
            _, _, _, _, sd = q.closest(face[bad])
            bad = bad[sd < clearance]
    return face


def clear_of_bone(face: np.ndarray, ftri: np.ndarray, skull: np.ndarray, sfaces: np.ndarray, vt: np.ndarray,
                  clearance: float = MIN_CLEARANCE_MM, rounds: int = 8, exact_inside: bool = False,
                  watch: np.ndarray | None = None, candidates: np.ndarray | None = None):
    """Move skin outward until no bone lies outside it and no skin vertex is inside the bone.

    (1) exact_inside: face vertices inside the closed skull shells (ray parity, trimesh) march out
        along the face normal in 0.5 mm steps until outside with `clearance` (used for the one-off
        template fit, where a thin-plate warp may leave skin inside bone);
    (2) skull vertices in front of the skin (positive signed distance to the face mesh where the
        skin covers them) push the three vertices of the covering face triangle out along the face
        normals (forward at the closed mouth slit) by that distance + clearance, at most
        MAX_PUSH_MM per round.
    """
    from .surface import SurfaceQuery, vertex_triangles
    from .validate import boundary_vertices

    face = np.asarray(face, np.float64).copy()
    ftri = np.asarray(ftri, np.int64)
    fb = boundary_vertices(ftri, len(face))
    fvt = vertex_triangles(ftri, len(face))
    if exact_inside:
        import trimesh

        tm = trimesh.Trimesh(skull, sfaces, process=False)
        q = SurfaceQuery(skull, sfaces, vt=vt)
        # march forward (+z): skin left inside bone by the warp sits at the closed mouth, in front of
        # the teeth; a lateral normal there would run along the dental arch
        fn = np.tile([0.0, 0.0, 1.0], (len(face), 1))
        todo = np.nonzero(tm.contains(face))[0]
        for _ in range(40):
            if len(todo) == 0:
                break
            face[todo] += 1.0 * fn[todo]
            todo = todo[tm.contains(face[todo])]
        face = push_out(face, q, clearance)
    from scipy.spatial import cKDTree

    if watch is None:
        # only bone within 20 mm of a skin vertex can pierce the skin (face edges are < 15 mm),
        # and skin only ever moves outward here, so bone more than WATCH_MM behind it stays behind
        cand = np.arange(len(skull)) if candidates is None else np.asarray(candidates)
        d, _ = cKDTree(face).query(skull[cand], distance_upper_bound=20.0)
        cand = cand[np.isfinite(d)]
        if len(cand):
            _, _, tri, bary, fsd = SurfaceQuery(face, ftri, k=6, vt=fvt).closest(skull[cand])
            cand = cand[fsd > -WATCH_MM]
        watch = cand
    for _ in range(rounds):
        if len(watch) == 0:
            break
        fq = SurfaceQuery(face, ftri, k=6, vt=fvt)
        _, _, tri, bary, fsd = fq.closest(skull[watch])
        out = (fsd > 0) & covered(bary, fsd, ftri[tri], fb)
        if not out.any():
            break
        fn = vertex_normals(face, ftri)
        # the closed mouth slit has erratic normals: push it (and anything facing backwards) forward
        fwd = np.zeros(len(face), bool)
        fwd[cf.LIPS_INNER] = True
        fwd |= fn[:, 2] < 0.3
        fn[fwd] = (0.0, 0.0, 1.0)
        push = np.zeros(len(face))
        for k in range(3):
            np.maximum.at(push, ftri[tri[out], k], fsd[out] + clearance)
        face += np.minimum(push, MAX_PUSH_MM)[:, None] * fn     # capped: several small rounds
    return face, watch


COVER_DEPTH_MM = 15.0


def covered(bary: np.ndarray, signed_dist: np.ndarray, tri_vertices: np.ndarray, boundary: np.ndarray) -> np.ndarray:
    """Points the skin covers: their closest face point lies strictly inside a face triangle that is
    not on the mesh border, and they are within COVER_DEPTH_MM in front of it. (Bone beside or
    behind the face mask - the side and back of the head, which the 468-vertex mesh does not
    model - projects onto the mask's edge or lies far out along the normals of its side triangles.)"""
    inside_tri = bary.min(1) > 1e-6
    not_border = ~boundary[tri_vertices].any(1)
    return inside_tri & not_border & (signed_dist < COVER_DEPTH_MM)
