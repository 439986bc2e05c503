"""Skin over bone: the MediaPipe canonical face placed over a skull with table soft-tissue thickness.

Fit once, on the template skull (``SkinModel.__init__``):

1. Table landmarks: each usable row of soft_tissue/fstt.csv pairs a bony landmark of the template
   with a soft-tissue vertex of the canonical face (MediaPipe index: fixed for the midline points,
   nearest vertex after step 2 for bilateral ones; vertex and opisthocranion lie outside the face
   mesh and are not used).
2. Similarity (Umeyama) of the canonical face onto the targets bone + mean thickness * n
   (n: outward skull normal at the bony landmark), then a thin-plate warp of the face that puts
   every table soft vertex exactly on its target.
3. Clearance: skin closer than MIN_CLEARANCE_MM to bone (or bone in front of the skin) is pushed
   out along smoothed face normals by a smooth field (:meth:`SkinModel.clear_smoothly`), never vertex by
   vertex: single-vertex pushes fold the mesh (they made every face self-intersect at the mouth).

Per subject (``place``), every step a smooth displacement field, so the face cannot fold:

* the template face follows its skull: a 3-D thin-plate spline through 300 bone points near the
  face, template skull -> subject skull (the same smooth deformation the sampler applied, head-frame
  realignment included);
* body-fat factor f ~ N(0,1); per table landmark deviation
  delta_j = sd_j (rho_j f + sqrt(1 - rho_j^2) e_j), e_j standard normal shared 80 % between the
  two sides; rho_j = 0.7 at the thick cheek/jaw sites (supra/infra-M2, mid-ramus, gonion,
  mid-mandibular border), 0.4 elsewhere (assumptions: the tables give no correlations; CT studies
  report BMI effects mostly at those sites). Tables are pooled over sex, so thickness has no sex
  term; sex acts through the skull;
* thickness: each table soft vertex's target is its bony landmark + drawn thickness along the
  table direction on this skull; the residuals are spread by a thin-plate spline over the face
  (biharmonic: a Gaussian RBF through these close, uneven centres overshoots up to 3x);
* own variation not fixed by bone: nose tip (projection, length, alar width), lip protrusion,
  vermilion height (outer borders, tapering to 0 at the mouth corners) and upper-lid opening
  (tapering to 0 at the eye corners), as smooth local displacement fields;
* clearance as in step 3. Where the drawn thickness would put skin within MIN_CLEARANCE_MM of bone
  (thin lips over the incisor crowns, thin cheeks over the molars) the skin ends up thicker than
  drawn; validate.py reports achieved beside drawn thickness.
"""
from __future__ import annotations

import numpy as np

from . import canonical_face as cf
from .sources import fstt_rows
from .surface import SurfaceQuery, boundary_vertices, vertex_normals, vertex_triangles
from .template import Template

MIN_CLEARANCE_MM = 1.5
WATCH_MM = 15.0        # bone this far behind the template skin can come through it in some subject
PUSH_SIGMA_MM = 4.0    # width of the clearance push field
WARP_POINTS = 300      # bone points that carry the skull's deformation to the skin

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
        from scipy.spatial import cKDTree

        from .population import _farthest_points, tps_operator

        face2 = face1 + tps_operator(face1[soft], face1)[0] @ (tgt - face1[soft])
        # face topology, fixed for every subject
        self.ftri = ftri = self.faces.astype(np.int64)
        self.face_border = boundary_vertices(ftri, len(face2))
        self.face_vt = vertex_triangles(ftri, len(face2))
        self.normals = smoothed_normals(face2, ftri)
        self.push_kernel = np.exp(-0.5 * (np.linalg.norm(face2[:, None] - face2[None], axis=-1) / PUSH_SIGMA_MM) ** 2)
        near = np.nonzero(np.isfinite(cKDTree(face2).query(X, distance_upper_bound=25.0)[0]))[0]
        face2 = self.clear_smoothly(face2, q, near, rounds=40)
        # bone that can come near the skin of any subject (the warps move it by a few mm): the
        # per-subject clearing watches only these skull vertices; validate.py checks all of them
        _, _, _, _, fsd = SurfaceQuery(face2, ftri, k=6, vt=self.face_vt).closest(X[near])
        self.watch = near[fsd > -WATCH_MM]
        # the skull's deformation carried to the skin: thin-plate spline through bone near the face
        near40 = np.nonzero(np.isfinite(cKDTree(face2).query(X, distance_upper_bound=40.0)[0]))[0]
        self.warp_ids = near40[_farthest_points(X[near40], WARP_POINTS)]
        self.warp, _ = tps_operator(X[self.warp_ids], face2)
        self.X = X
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
        # thickness residuals spread over the face (exact at the table vertices)
        self.spread, _ = tps_operator(face2[soft], face2)      # [468, T]
        self.template_face = face2
        self._own_variation_fields(face2)

    def _own_variation_fields(self, face: np.ndarray) -> None:
        """Smooth weights of the nose tip, lips and eyelids on the fitted template face."""
        def bump(centre, sigma):
            return np.exp(-0.5 * (np.linalg.norm(face - centre, axis=1) / sigma) ** 2)

        def between(ids, a, b):
            # 1 mid-way between the two corners, 0 at them: lids and lip borders stay joined there
            ids = [i for i in ids if i not in (a, b)]
            w = np.zeros(len(face))
            p = np.linalg.norm(face[ids] - face[a], axis=1) * np.linalg.norm(face[ids] - face[b], axis=1)
            w[ids] = p / p.max()
            return w

        self.w_nose = bump(face[cf.PRONASALE], 9.0)
        ala = [i for i in range(cf.NUM_VERTICES) if abs(face[i, 0]) > 8]
        self.w_ala = np.zeros(len(face))
        nose_centre = face[cf.SUBNASALE] + np.array([0, 5.0, 0])
        self.w_ala[ala] = bump(nose_centre, 11.0)[ala]
        mouth = 0.5 * (face[cf.STOMION_UPPER] + face[cf.STOMION_LOWER])
        self.w_lips = bump(mouth, 10.0)
        # vermilion height moves the outer borders only: moving the inner lines closes the mouth slit
        outer = set(cf.LIPS_OUTER)
        self.w_upper_lip = between([i for i in cf.UPPER_LIP if i in outer], *cf.MOUTH_CORNERS)
        self.w_lower_lip = between([i for i in cf.LOWER_LIP if i in outer], *cf.MOUTH_CORNERS)
        self.w_upper_lid = (between(cf.RIGHT_UPPER_LID, *cf.RIGHT_EYE_CORNERS)
                            + between(cf.LEFT_UPPER_LID, *cf.LEFT_EYE_CORNERS))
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
        face = self.template_face + self.warp @ (skull[self.warp_ids] - self.X[self.warp_ids])
        vn = vertex_normals(skull, f)
        target = np.array([skull[r[2]] + thick[k] * thickness_direction(r[0], skull, vn, r[2])
                           for k, r in enumerate(self.rows)])
        face += self.spread @ (target - face[self.soft])
        # own variation (mm): nose projection, nose length, alar width (relative), lip protrusion,
        # upper / lower vermilion height, upper-lid opening
        face[:, 2] += 2.0 * own[0] * self.w_nose
        face[:, 1] += -1.5 * own[1] * self.w_nose
        face[:, 0] += 0.06 * own[2] * self.w_ala * self.x_face
        face[:, 2] += 1.5 * own[3] * self.w_lips
        face[:, 1] += 0.8 * own[4] * self.w_upper_lip * self.w_lips
        face[:, 1] -= 0.8 * own[5] * self.w_lower_lip * self.w_lips
        face[:, 1] += 0.7 * own[6] * self.w_upper_lid
        return self.clear_smoothly(face, SurfaceQuery(skull, f, vt=self.vt, vn=vn), self.watch)

    def clear_smoothly(self, face: np.ndarray, q: SurfaceQuery, watch: np.ndarray,
                       clearance: float = MIN_CLEARANCE_MM, rounds: int = 20) -> np.ndarray:
        """Push skin out until every face vertex is >= `clearance` outside the bone (q) and no watched
        bone vertex lies in front of the skin where the skin covers it (:func:`covered`).

        Each round the needed push per vertex (clearance deficit; for covering triangles, the bone's
        height above the skin + clearance) is spread as max_j need_j * kernel_ij (Gaussian, so every
        vertex gets at least its own need and its neighbours a smooth share) along the smoothed
        template normals."""
        ftri = self.ftri
        face = np.array(face, np.float64)
        skull = q.v
        for _ in range(rounds):
            need = np.maximum(clearance - q.signed_distance(face), 0.0)
            if len(watch):
                _, _, tri, bary, fsd = SurfaceQuery(face, ftri, k=6, vt=self.face_vt).closest(skull[watch])
                out = (fsd > 0) & covered(bary, fsd, ftri[tri], self.face_border)
                for k in range(3):
                    np.maximum.at(need, ftri[tri[out], k], fsd[out] + clearance)
            if not need.any():
                break
            need = np.where(need > 0, need + 0.05, 0.0)      # a little beyond, so rounds converge
            face += (self.push_kernel * need[None, :]).max(1)[:, None] * self.normals
        return face


def smoothed_normals(face: np.ndarray, ftri: np.ndarray, iters: int = 20) -> np.ndarray:
    """Vertex normals averaged over neighbours (the closed mouth slit's are erratic: forward there)."""
    n = vertex_normals(face, ftri)
    n[cf.LIPS_INNER] = (0.0, 0.0, 1.0)
    e = cf.edges(ftri)
    for _ in range(iters):
        acc = n.copy()
        np.add.at(acc, e[:, 0], n[e[:, 1]])
        np.add.at(acc, e[:, 1], n[e[:, 0]])
        n = acc / np.linalg.norm(acc, axis=1, keepdims=True)
    return n


COVER_DEPTH_MM = 15.0


def covered(bary: np.ndarray, signed_dist: np.ndarray, tri_vertices: np.ndarray, boundary: np.ndarray) -> np.ndarray:
    """Points the skin covers: their closest face point is not on the mesh border (an edge or vertex
    made of border vertices: forehead edge, eye and mouth openings) and they lie less than
    COVER_DEPTH_MM in front of the skin. Bone beside or behind the face mask (the side and back of
    the head, which the 468-vertex mesh does not model) projects onto the border or lies far out
    along the normals of its side triangles. One definition for the population's clearing,
    validate.py and the skull evaluation (skull.metrics.skin_penetration)."""
    on_border = np.zeros(len(bary), bool)
    for j in range(3):
        a, b = (j + 1) % 3, (j + 2) % 3
        on_border |= (bary[:, j] < 1e-6) & boundary[tri_vertices[:, a]] & boundary[tri_vertices[:, b]]
        on_border |= (bary[:, j] > 1 - 1e-6) & boundary[tri_vertices[:, j]]
    return ~on_border & (signed_dist < COVER_DEPTH_MM)
