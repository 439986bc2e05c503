"""Craniometric landmarks located on the BodyParts3D bones by geometric rules.

Every rule works on the separate source bones in the provisional frame of template.py
(+x subject's left, +y up, +z anterior, x = 0 midsagittal) and uses only geometry:

* suture points (nasion, bregma, lambda, dacryon, frontomalare, zygomaxillare, asterion) are where
  two or three bones' surfaces come within ``TOUCH`` mm of each other;
* openings (external acoustic meatus, orbits, nasal aperture, foramen magnum) are found as pits in a
  depth map (surface samples splatted to a 0.5 mm grid; pit = morphological closing minus depth)
  or as holes in a projection;
* extreme points ("most lateral", "lowest", "most anterior") are arg-max over the bone's surface
  samples inside a stated window.

Positions are then moved into the head frame and inserted as vertices of the template part
they belong to (template.py); "vertex" (highest point of the vault) is found there, in the head
frame. The rule for each landmark is in its docstring line below and in
docs/anatomy.md. Sides: ``_L`` = subject's left (+x), ``_R`` = subject's right.
"""
from __future__ import annotations

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

TOUCH = 1.2      # mm: surfaces of two bones closer than this are "at a suture"
MIDLINE = 1.5    # mm: half-width of the midsagittal strip
RES = 0.5        # mm: depth-map grid

# Landmark -> template part it is snapped to.
LANDMARK_PART = {
    "glabella": "cranium", "nasion": "cranium", "bregma": "cranium", "lambda": "cranium",
    "opisthocranion": "cranium", "vertex": "cranium", "basion": "cranium", "opisthion": "cranium",
    "rhinion": "cranium", "midnasale": "cranium", "nasospinale": "cranium", "subspinale": "cranium",
    "mid_philtrum": "cranium", "prosthion": "cranium",
    "infradentale": "mandible", "supramentale": "mandible", "pogonion": "mandible",
    "gnathion": "mandible", "menton": "mandible",
}
for _s in ("L", "R"):
    LANDMARK_PART.update({
        f"porion_{_s}": "cranium", f"orbitale_{_s}": "cranium", f"euryon_{_s}": "cranium",
        f"zygion_{_s}": "cranium", f"dacryon_{_s}": "cranium", f"ectoconchion_{_s}": "cranium",
        f"frontomalare_{_s}": "cranium", f"zygomaxillare_{_s}": "cranium", f"asterion_{_s}": "cranium",
        f"alare_{_s}": "cranium", f"ectomolare_{_s}": "cranium", f"mastoidale_{_s}": "cranium",
        f"mid_supraorbital_{_s}": "cranium", f"mid_infraorbital_{_s}": "cranium",
        f"alar_curvature_{_s}": "cranium", f"supracanine_{_s}": "cranium",
        f"condylion_{_s}": "mandible", f"condylion_lateral_{_s}": "mandible", f"gonion_{_s}": "mandible",
        f"infracanine_{_s}": "mandible", f"infra_m2_{_s}": "mandible", f"mid_ramus_{_s}": "mandible",
        f"mid_mandibular_border_{_s}": "mandible",
    })


def _depth_map(P: np.ndarray, ui: int, vi: int, di: int, sign: float):
    """Max of sign*P[:,di] per (P[:,ui], P[:,vi]) cell; small sampling gaps closed by a 3x3 max."""
    u, v, d = P[:, ui], P[:, vi], sign * P[:, di]
    u0, v0 = u.min() - 2, v.min() - 2
    iu = ((u - u0) / RES).astype(int)
    iv = ((v - v0) / RES).astype(int)
    D = np.full((iv.max() + 5, iu.max() + 5), -1e4)
    np.maximum.at(D, (iv, iu), d)
    D = ndimage.maximum_filter(D, size=3)
    return D, u0, v0


def _pits(D: np.ndarray, radius_mm: float, min_depth: float, min_volume: float):
    """Connected pits (closing minus depth > min_depth) inside the silhouette, largest volume first."""
    occ = D > -1e3
    inside = ndimage.binary_fill_holes(occ)
    r = int(round(radius_mm / RES))
    fp = np.hypot(*np.mgrid[-r:r + 1, -r:r + 1]) <= r
    Dm = np.where(occ, D, D[occ].min())
    C = ndimage.grey_closing(Dm, footprint=fp)
    pit = np.where(inside, C - Dm, 0.0)
    lab, n = ndimage.label(pit > min_depth)
    comps = []
    for k in range(1, n + 1):
        m = lab == k
        vol = pit[m].sum() * RES * RES
        if vol >= min_volume:
            comps.append((vol, m))
    comps.sort(key=lambda t: -t[0])
    return comps, C


def _cell_to_uv(iv, iu, u0, v0):
    return u0 + (iu + 0.5) * RES, v0 + (iv + 0.5) * RES


def _near(a: np.ndarray, b: np.ndarray, tol: float = TOUCH) -> np.ndarray:
    """Mask of points of a within tol of any point of b."""
    d, _ = cKDTree(b).query(a, distance_upper_bound=tol)
    return np.isfinite(d)


def _argmax(P: np.ndarray, score: np.ndarray, what: str) -> np.ndarray:
    if len(P) == 0:
        raise ValueError(f"landmark rule for {what}: empty search window on the template")
    return P[int(np.argmax(score))]


def locate_landmarks(bones) -> dict[str, np.ndarray]:
    """Landmark positions (provisional frame, mm) from the source bones of template.load_bones()."""
    S = {name: b.samples() for name, b in bones.items()}

    def group(g):
        return np.concatenate([S[n] for n, b in bones.items() if b.group == g])

    cranium = group("cranium")
    mandible = S["mandible"]
    lm: dict[str, np.ndarray] = {}
    mid = lambda P: P[np.abs(P[:, 0]) < MIDLINE]  # noqa: E731

    # nasion: midline point of the frontonasal suture, most anterior.
    frontal = S["frontal bone"]
    nasal = np.concatenate([S["left nasal bone"], S["right nasal bone"]])
    c = mid(frontal[_near(frontal, nasal)])
    lm["nasion"] = _argmax(c, c[:, 2], "nasion")
    # glabella: most anterior midline frontal point 5-25 mm above nasion (the brow ridge; higher
    # up, a vertical forehead can be as anterior).
    c = mid(frontal)
    c = c[(c[:, 1] > lm["nasion"][1] + 5) & (c[:, 1] < lm["nasion"][1] + 25)]
    lm["glabella"] = _argmax(c, c[:, 2], "glabella")
    # bregma: midline frontal point touching a parietal, highest.
    par = np.concatenate([S["left parietal bone"], S["right parietal bone"]])
    c = mid(frontal[_near(frontal, par)])
    lm["bregma"] = _argmax(c, c[:, 1], "bregma")
    # lambda: midline occipital point touching a parietal, farthest from the cranium's centre.
    occ = S["occipital bone"]
    centre = 0.5 * (cranium.min(0) + cranium.max(0))
    c = mid(occ[_near(occ, par)])
    lm["lambda"] = _argmax(c, np.linalg.norm(c - centre, axis=1), "lambda")
    # opisthocranion: midline vault point (behind the porion line) farthest from glabella.
    c = mid(cranium)
    c = c[c[:, 2] < 0]
    lm["opisthocranion"] = _argmax(c, np.linalg.norm(c - lm["glabella"], axis=1), "opisthocranion")

    # basion / opisthion: foramen magnum = largest hole in the occipital seen from below (x,z).
    lo = occ.min(0)
    iu = ((occ[:, 0] - lo[0]) / RES).astype(int)
    iv = ((occ[:, 2] - lo[2]) / RES).astype(int)
    img = np.zeros((iv.max() + 1, iu.max() + 1), bool)
    img[iv, iu] = True
    img = ndimage.binary_closing(img, iterations=2)
    holes, n = ndimage.label(ndimage.binary_fill_holes(img) & ~img)
    sizes = ndimage.sum(np.ones_like(holes), holes, range(1, n + 1))
    fm = holes == (int(np.argmax(sizes)) + 1)
    jv, ju = np.nonzero(fm)
    xs = lo[0] + (ju + 0.5) * RES
    zs = lo[2] + (jv + 0.5) * RES
    zm = zs[np.abs(xs) < 2.0]
    z_front, z_back = zm.max(), zm.min()
    c = mid(occ)
    a = c[(c[:, 2] > z_front - 1) & (c[:, 2] < z_front + 3)]
    lm["basion"] = _argmax(a, -a[:, 1], "basion")
    a = c[(c[:, 2] < z_back + 1) & (c[:, 2] > z_back - 3)]
    lm["opisthion"] = _argmax(a, -a[:, 1], "opisthion")

    for side, sgn in (("L", 1.0), ("R", -1.0)):
        lat = lambda P: P[sgn * P[:, 0] > 0]  # noqa: E731
        sname = "left" if side == "L" else "right"
        # porion: top of the external acoustic meatus = the most posterior large pit of the
        # temporal bone seen from the side (the others are the mandibular fossa and zygomatic root).
        tb = S[f"{sname} temporal bone"]
        D, u0, v0 = _depth_map(tb, 2, 1, 0, sgn)
        comps, C = _pits(D, 8.0, 3.0, 100.0)
        if not comps:
            raise ValueError(f"porion_{side}: no external acoustic meatus found on the temporal bone")
        cz = [_cell_to_uv(*np.nonzero(m)[::1], u0, v0)[0].mean() for _, m in comps]
        m = comps[int(np.argmin(cz))][1]
        jv, ju = np.nonzero(m)
        top = jv.max()
        ju_top = int(np.median(ju[jv == top]))
        z, y = _cell_to_uv(top, ju_top, u0, v0)
        lm[f"porion_{side}"] = np.array([sgn * C[top, ju_top], y, z])

        # orbits: the two big pits of the cranium's frontal depth map beside the midline.
        if side == "L":
            Df, fu0, fv0 = _depth_map(cranium, 0, 1, 2, 1.0)
            fcomps, fC = _pits(Df, 20.0, 6.0, 2000.0)
        orb = None
        for _, m in fcomps:
            jv, ju = np.nonzero(m)
            x = fu0 + (ju + 0.5) * RES
            y = fv0 + (jv + 0.5) * RES
            if sgn * x.mean() > 15 and y.mean() > lm["nasion"][1] - 40 and y.mean() < lm["nasion"][1] + 5:
                orb = (jv, ju, x, y)
                break
        if orb is None:
            raise ValueError(f"orbit_{side}: orbit not found in the frontal depth map")
        jv, ju, x, y = orb
        # The closing (20 mm disc) spans the orbit opening, so the pit's outline is the orbital
        # margin seen from the front (checked against sagittal slices: floor ~2 mm above it).
        i = int(np.argmin(y))                          # orbitale: lowest point of the margin
        lm[f"orbitale_{side}"] = np.array([x[i], y[i] - RES, fC[jv[i], ju[i]]])
        i = int(np.argmax(sgn * x))                    # ectoconchion: most lateral point of the margin
        lm[f"ectoconchion_{side}"] = np.array([x[i] + sgn * RES, y[i], fC[jv[i], ju[i]]])
        xc = 0.5 * (x.min() + x.max())                 # vertical line bisecting the orbit
        col = np.abs(x - xc) < 1.0
        i = np.nonzero(col)[0][np.argmax(y[col])]
        lm[f"mid_supraorbital_{side}"] = np.array([x[i], y[i] + RES, fC[jv[i], ju[i]]])
        i = np.nonzero(col)[0][np.argmin(y[col])]
        lm[f"mid_infraorbital_{side}"] = np.array([x[i], y[i] - RES, fC[jv[i], ju[i]]])

        # euryon: most lateral point of the parietal/temporal vault, 20+ mm above porion.
        c = lat(np.concatenate([S[f"{sname} parietal bone"], tb]))
        c = c[c[:, 1] > lm[f"porion_{side}"][1] + 20]
        lm[f"euryon_{side}"] = _argmax(c, sgn * c[:, 0], f"euryon_{side}")
        # zygion: most lateral point of the arch, in front of porion, within 25 mm below / 15 above it.
        po = lm[f"porion_{side}"]
        c = lat(cranium)
        c = c[(c[:, 2] > po[2] + 10) & (c[:, 1] > po[1] - 25) & (c[:, 1] < po[1] + 15)]
        lm[f"zygion_{side}"] = _argmax(c, sgn * c[:, 0], f"zygion_{side}")
        # mastoidale: lowest point of the temporal bone behind porion.
        c = tb[tb[:, 2] < po[2]]
        lm[f"mastoidale_{side}"] = _argmax(c, -c[:, 1], f"mastoidale_{side}")
        # dacryon: lacrimal point touching both frontal and maxilla, most anterior.
        lac, mx = S[f"{sname} lacrimal bone"], S[f"{sname} maxilla"]
        c = lac[_near(lac, frontal) & _near(lac, mx)]
        lm[f"dacryon_{side}"] = _argmax(c, c[:, 2], f"dacryon_{side}")
        # frontomalare anterior: frontozygomatic suture, most anterior point.
        zg = S[f"{sname} zygomatic bone"]
        c = zg[_near(zg, frontal)]
        lm[f"frontomalare_{side}"] = _argmax(c, c[:, 2], f"frontomalare_{side}")
        # zygomaxillare: lowest point of the zygomaticomaxillary suture on the facial side.
        c = zg[_near(zg, mx)]
        c = c[c[:, 2] > np.percentile(c[:, 2], 30)]
        lm[f"zygomaxillare_{side}"] = _argmax(c, -c[:, 1], f"zygomaxillare_{side}")
        # asterion: occipital point touching parietal and temporal of that side, most lateral.
        c = occ[_near(occ, S[f"{sname} parietal bone"], 2.0) & _near(occ, tb, 2.0)]
        c = lat(c)
        lm[f"asterion_{side}"] = _argmax(c, sgn * c[:, 0], f"asterion_{side}")

    # Nasal aperture: the pit between the orbits below nasion; alare = its most lateral points,
    # nasospinale = its lowest point.
    ap = None
    for _, m in fcomps:
        jv, ju = np.nonzero(m)
        x = fu0 + (ju + 0.5) * RES
        y = fv0 + (jv + 0.5) * RES
        if abs(x.mean()) < 8 and y.mean() < lm["nasion"][1] - 15:
            ap = (jv, ju, x, y)
            break
    if ap is None:
        raise ValueError("nasal aperture not found in the frontal depth map")
    jv, ju, x, y = ap
    for side, sgn in (("L", 1.0), ("R", -1.0)):
        i = int(np.argmax(sgn * x))
        lm[f"alare_{side}"] = np.array([x[i] + sgn * RES, y[i], fC[jv[i], ju[i]]])
        # alar curvature (bony): 5 mm lateral of alare on the maxilla's front surface.
        mx = S["left maxilla" if side == "L" else "right maxilla"]
        p = lm[f"alare_{side}"] + np.array([sgn * 5.0, 0.0, 0.0])
        c = mx[np.hypot(mx[:, 0] - p[0], mx[:, 1] - p[1]) < 1.5]
        lm[f"alar_curvature_{side}"] = _argmax(c, c[:, 2], f"alar_curvature_{side}")
    i = int(np.argmin(y))
    lm["nasospinale"] = np.array([x[i], y[i] - RES, fC[jv[i], ju[i]]])

    # Nasal bones: rhinion = lowest midline point, midnasale = halfway along the midline contour.
    c = mid(nasal)
    lm["rhinion"] = _argmax(c, -c[:, 1], "rhinion")
    ymid = 0.5 * (lm["rhinion"][1] + lm["nasion"][1])
    a = c[np.abs(c[:, 1] - ymid) < 1.0]
    lm["midnasale"] = _argmax(a, a[:, 2], "midnasale")

    # Maxilla midline: prosthion = lowest point of the anterior 8 mm; subspinale = deepest point of
    # the anterior contour between nasospinale and prosthion; mid-philtrum halfway between them.
    mxs = mid(np.concatenate([S["left maxilla"], S["right maxilla"]]))
    front = mxs[mxs[:, 2] > mxs[:, 2].max() - 8]
    lm["prosthion"] = _argmax(front, -front[:, 1], "prosthion")
    lm["subspinale"] = _contour_deepest(mxs, lm["prosthion"][1] + 3, lm["nasospinale"][1] - 3, "subspinale")
    ymp = 0.5 * (lm["subspinale"][1] + lm["prosthion"][1])
    a = mxs[np.abs(mxs[:, 1] - ymp) < 0.75]
    lm["mid_philtrum"] = _argmax(a, a[:, 2], "mid_philtrum")

    # Mandible midline.
    mm = mid(mandible)
    front = mm[mm[:, 2] > mm[:, 2].max() - 12]
    lm["infradentale"] = _argmax(front, front[:, 1], "infradentale")
    lm["menton"] = _argmax(mm, -mm[:, 1], "menton")
    ylow = 0.5 * (lm["infradentale"][1] + lm["menton"][1])
    a = mm[mm[:, 1] < ylow]
    lm["pogonion"] = _argmax(a, a[:, 2], "pogonion")
    a = mm[mm[:, 1] < lm["pogonion"][1]]
    a = a[a[:, 2] > lm["menton"][2] - 2]
    lm["gnathion"] = _argmax(a, a[:, 2] - a[:, 1], "gnathion")   # bisector of anterior and inferior
    lm["supramentale"] = _contour_deepest(mm, lm["pogonion"][1] + 2, lm["infradentale"][1] - 2, "supramentale")

    # Mandible sides and teeth-related points.
    teeth = {b.name: S[n] for n, b in bones.items() if b.group in ("upper_teeth", "lower_teeth")}
    for side, sgn in (("L", 1.0), ("R", -1.0)):
        sname = "left" if side == "L" else "right"
        ms = mandible[sgn * mandible[:, 0] > 10]
        back = ms[ms[:, 2] < ms[:, 2].min() + 30]
        lm[f"condylion_{side}"] = _argmax(back, back[:, 1], f"condylion_{side}")   # superior point
        head = back[back[:, 1] > lm[f"condylion_{side}"][1] - 6]
        lm[f"condylion_lateral_{side}"] = _argmax(head, sgn * head[:, 0], f"condylion_lateral_{side}")
        # gonion: point of the angle farthest behind/below the condylion-menton line (side view).
        cd, me = lm[f"condylion_{side}"][[2, 1]], lm["menton"][[2, 1]]
        t = (me - cd) / np.linalg.norm(me - cd)
        nrm = np.array([t[1], -t[0]])           # normal pointing posterior-inferior
        if nrm @ np.array([-1.0, -1.0]) < 0:
            nrm = -nrm
        q = ms[:, [2, 1]] - cd
        g = _argmax(ms, q @ nrm, f"gonion_{side}")
        a = ms[np.hypot(ms[:, 2] - g[2], ms[:, 1] - g[1]) < 3.0]      # then the most lateral point there
        lm[f"gonion_{side}"] = _argmax(a, sgn * a[:, 0], f"gonion_{side}")
        go = lm[f"gonion_{side}"]
        # mid-mandibular border: lowest point of the body halfway (in z) between pogonion and gonion.
        zmid = 0.5 * (lm["pogonion"][2] + go[2])
        a = ms[np.abs(ms[:, 2] - zmid) < 1.5]
        lm[f"mid_mandibular_border_{side}"] = _argmax(a, -a[:, 1], f"mid_mandibular_border_{side}")
        # canines and second molars
        uc = teeth[f"{sname} upper secondary canine tooth"]
        lc = teeth[f"{sname} lower secondary canine tooth"]
        lm2 = teeth[f"{sname} lower second secondary molar tooth"]
        um2 = teeth[f"{sname} upper second secondary molar tooth"]
        mx = S[f"{sname} maxilla"]
        lm[f"supracanine_{side}"] = _labial_point(mx, uc, upper=True, what=f"supracanine_{side}")
        lm[f"infracanine_{side}"] = _labial_point(ms, lc, upper=False, what=f"infracanine_{side}")
        # ectomolare: most lateral point of the maxillary alveolar margin beside M2.
        zc = um2[:, 2].mean()
        a = mx[(np.abs(mx[:, 2] - zc) < 4) & (mx[:, 1] < um2[:, 1].min() + 12)]   # near the crown
        lm[f"ectomolare_{side}"] = _argmax(a, sgn * a[:, 0], f"ectomolare_{side}")
        zc = lm2[:, 2].mean()
        a = ms[(np.abs(ms[:, 2] - zc) < 4) & (ms[:, 1] > lm2[:, 1].max() - 12)]
        lm[f"infra_m2_{side}"] = _argmax(a, sgn * a[:, 0], f"infra_m2_{side}")
        # mid-ramus: lateral surface of the ramus at the occlusal level, halfway between its borders.
        yo = 0.5 * (um2[:, 1].min() + lm2[:, 1].max())
        a = ms[np.abs(ms[:, 1] - yo) < 1.5]
        a = a[a[:, 2] < lm2[:, 2].min() - 3]     # behind the molars = ramus
        zmid = 0.5 * (a[:, 2].min() + a[:, 2].max())
        a = a[np.abs(a[:, 2] - zmid) < 1.5]
        lm[f"mid_ramus_{side}"] = _argmax(a, sgn * a[:, 0], f"mid_ramus_{side}")
    return lm


def _contour_deepest(P: np.ndarray, y_lo: float, y_hi: float, what: str) -> np.ndarray:
    """Deepest (least anterior) point of a midline anterior contour between heights y_lo and y_hi."""
    if y_hi <= y_lo:
        raise ValueError(f"landmark rule for {what}: empty height window")
    best, best_z = None, np.inf
    for y in np.arange(y_lo, y_hi, 0.5):
        a = P[np.abs(P[:, 1] - y) < 0.5]
        if len(a) == 0:
            continue
        p = a[np.argmax(a[:, 2])]
        if p[2] < best_z:
            best, best_z = p, p[2]
    if best is None:
        raise ValueError(f"landmark rule for {what}: no contour points")
    return best


def _labial_point(bone: np.ndarray, tooth: np.ndarray, upper: bool, what: str) -> np.ndarray:
    """Alveolar bone point over a tooth's root, most prominent outward (away from the arch centre)."""
    c = tooth.mean(0)
    out = np.array([c[0], 0.0, 40.0])  # lateral + anterior (the arch centre lies ~40 mm behind)
    out /= np.linalg.norm(out)
    cervical = np.percentile(tooth[:, 1], 60 if upper else 40)
    lo, hi = sorted([cervical, cervical + (8.0 if upper else -8.0)])
    a = bone[(np.hypot(bone[:, 0] - c[0], bone[:, 2] - c[2]) < 6) & (bone[:, 1] > lo) & (bone[:, 1] < hi)]
    return _argmax(a, a @ out, what)
