"""Validate the synthetic population against its sources; write a Markdown report and renders.

    python -m cranio_export.anatomy.validate [--build build/anatomy] [--out benchmarks/results/anatomy_validation.md]
                                            [--renders docs/renders] [--selfint-subjects 100]

Prints and records: each craniometric measurement's mean and SD per sex beside the source
statistics; the soft-tissue thickness measured at each table landmark (bony landmark vertex to
soft-tissue vertex) beside the table; the share of subjects with any skin-skull penetration; the
share of subjects with new self-intersections (skull, within each part) or any self-intersection
(face); PCA reconstruction table (if skull_pca.npz exists) in benchmarks/results/skull_pca.md.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from .surface import SurfaceQuery, boundary_vertices, vertex_normals, vertex_triangles


def penetration_report(template, skulls: np.ndarray, faces: np.ndarray) -> dict:
    """Skin-skull penetration over subjects.

    A subject penetrates if (a) a face vertex is inside the skull or on it (signed distance <= 0
    to the skull surface, inside by the winding number), or (b) a skull vertex lies outside the skin
    surface (positive signed distance to the face mesh, along its outward normals) where the skin
    covers it (skin.covered: closest face point not on the mesh border, within 15 mm).
    """
    from . import canonical_face as cf
    from .skin import covered

    _, ftri = cf.load_canonical()
    ftri = ftri.astype(np.int64)
    fb = boundary_vertices(ftri, cf.NUM_VERTICES)
    sf = template.faces.astype(np.int64)
    vt = vertex_triangles(sf, len(template.vertices))
    fvt = vertex_triangles(ftri, cf.NUM_VERTICES)
    n_pen, min_clear, bone_out = 0, np.inf, 0
    for s in range(len(skulls)):
        sk = skulls[s].astype(np.float64)
        fc = faces[s].astype(np.float64)
        sd = SurfaceQuery(sk, sf, vt=vt).signed_distance(fc)
        min_clear = min(min_clear, float(sd.min()))
        bad = (sd <= 0).any()
        # skull vertices near the face: those within 40 mm of a face vertex
        d, _ = cKDTree(fc).query(sk, distance_upper_bound=40.0)
        near = np.isfinite(d)
        if near.any():
            fq = SurfaceQuery(fc, ftri, k=6, vt=fvt)
            _, _, tri, bary, fsd = fq.closest(sk[near])
            out = (fsd > 0) & covered(bary, fsd, ftri[tri], fb)
            if out.any():
                bone_out += 1
                bad = True
        n_pen += int(bad)
    return {"subjects": int(len(skulls)), "subjects_with_penetration": n_pen,
            "subjects_with_bone_outside_skin": bone_out, "min_clearance_mm": min_clear}


# --- self-intersection -------------------------------------------------------------------------

def _segment_hits_triangle(p0, p1, a, b, c, eps=1e-9):
    """Möller-Trumbore: does segment p0-p1 cross triangle abc (strictly inside)?  All [N,3]."""
    d = p1 - p0
    e1, e2 = b - a, c - a
    h = np.cross(d, e2)
    det = (e1 * h).sum(1)
    ok = np.abs(det) > eps
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    s = p0 - a
    u = (s * h).sum(1) * inv
    q = np.cross(s, e1)
    v = (d * q).sum(1) * inv
    t = (e2 * q).sum(1) * inv
    return ok & (u > eps) & (v > eps) & (u + v < 1 - eps) & (t > eps) & (t < 1 - eps)


def self_intersecting_pairs(v: np.ndarray, f: np.ndarray, groups: np.ndarray | None = None) -> int:
    """Number of intersecting pairs of triangles that share no vertex (within the same group)."""
    v = np.asarray(v, np.float64)
    tri = v[f]
    cen = tri.mean(1)
    rad = np.linalg.norm(tri - cen[:, None], axis=-1).max(1)
    tree = cKDTree(cen)
    r = float(np.percentile(rad, 99.0))
    pairs = [tree.query_pairs(2 * r, output_type="ndarray")]
    for b in np.nonzero(rad > r)[0]:          # the few large triangles: their own radius
        nb = np.asarray(tree.query_ball_point(cen[b], rad[b] + rad.max()), np.int64)
        nb = nb[nb != b]
        pairs.append(np.stack([np.minimum(nb, b), np.maximum(nb, b)], 1))
    pairs = np.unique(np.concatenate(pairs), axis=0)
    if len(pairs) == 0:
        return 0
    i, j = pairs[:, 0], pairs[:, 1]
    keep = np.linalg.norm(cen[i] - cen[j], axis=1) <= rad[i] + rad[j]
    if groups is not None:
        keep &= groups[i] == groups[j]
    i, j = i[keep], j[keep]
    share = (f[i][:, :, None] == f[j][:, None, :]).any((1, 2))
    i, j = i[~share], j[~share]
    hit = np.zeros(len(i), bool)
    for (ti, tj) in ((i, j), (j, i)):
        A, B = tri[ti], tri[tj]
        for k in range(3):
            hit |= _segment_hits_triangle(A[:, k], A[:, (k + 1) % 3], B[:, 0], B[:, 1], B[:, 2])
    return int(hit.sum())


def craniometric_table(pop: dict) -> list[str]:
    from .craniometrics import CRANIAL, MANDIBULAR, dcp_stats, howells_stats

    names = list(pop["measurement_names"])
    ach = pop["measurements_achieved"].astype(np.float64)
    drawn = pop["measurements_drawn"].astype(np.float64)
    sex = pop["sex"].astype(bool)
    lines = ["| code | landmarks | source male mean ± sd | population male | source female mean ± sd | "
             "population female | max abs(achieved - drawn) mm |", "|---|---|---|---|---|---|---|"]
    for k, n in enumerate(names):
        if n in CRANIAL:
            mm, sm = howells_stats([n], "male")
            mf, sf = howells_stats([n], "female")
            src_m = f"{mm[0]:.1f} ± {sm[0]:.1f}"
            src_f = f"{mf[0]:.1f} ± {sf[0]:.1f}"
            lms = "–".join(CRANIAL[n])
        else:
            m, s = dcp_stats(n)
            src_m = src_f = f"{m:.1f} ± {s:.1f} (DCP, pooled; template-relative target)"
            lms = "–".join(MANDIBULAR[n][:2])
        pm = f"{ach[sex, k].mean():.1f} ± {ach[sex, k].std(ddof=1):.1f}"
        pf = f"{ach[~sex, k].mean():.1f} ± {ach[~sex, k].std(ddof=1):.1f}"
        lines.append(f"| {n} | {lms} | {src_m} | {pm} | {src_f} | {pf} | {np.abs(ach[:, k] - drawn[:, k]).max():.3f} |")
    return lines


def thickness_table(template, pop: dict) -> list[str]:
    from .skin import NOT_ON_FACE_MESH, SkinModel
    from .sources import fstt_rows

    skin = SkinModel(template)
    lm = template.lm_index()
    sk = pop["skull_vertices"]
    fc = pop["face_vertices"]
    dr = pop["thickness_drawn"]
    lines = ["| table landmark | code | side | bone landmark | MediaPipe vertex | table mean ± sd | "
             "population mean ± sd | drawn mean | achieved − drawn: mean, 95th pct of abs, share within 1 mm |",
             "|---|---|---|---|---|---|---|---|---|"]
    for k, (code, side, bvid, _, mean, sd) in enumerate(skin.rows):
        d = np.linalg.norm(fc[:, skin.soft[k]] - sk[:, bvid], axis=1)
        name = next(r["landmark"] for r in fstt_rows() if r["landmark_code"] == code)
        bname = next(n for n, i in lm.items() if i == bvid)
        lines.append(f"| {name} | {code} | {side or 'mid'} | {bname} | {skin.soft[k]} | {mean:.1f} ± {sd:.1f} | "
                     f"{d.mean():.2f} ± {d.std(ddof=1):.2f} | {pop['thickness_drawn'][:, k].mean():.2f} | "
                     f"{(d - dr[:, k]).mean():+.2f}, {np.percentile(np.abs(d - dr[:, k]), 95):.2f}, "
                     f"{100 * np.mean(np.abs(d - dr[:, k]) < 1.0):.0f} % |")
    for r in fstt_rows():
        if r["landmark_code"] in NOT_ON_FACE_MESH:
            lines.append(f"| {r['landmark']} | {r['landmark_code']} | mid | – | – | {r['mean_mm']:.1f} ± "
                         f"{r['sd_mm']:.1f} | not on the 468-vertex face mesh (covers the face only) | – | – |")
    seen = set()
    for r in fstt_rows():
        if r["landmark_code"] in seen:
            lines.append(f"| {r['landmark']} (second source) | {r['landmark_code']} | – | – | – | "
                         f"{r['mean_mm']:.2f} ± {r['sd_mm']:.2f} | not used (first row of this code used) | – | – |")
        seen.add(r["landmark_code"])
    return lines


def _splat(tri: np.ndarray, res: float, lo: np.ndarray, shape, light: np.ndarray, seed: int = 0):
    """Z-buffer render of triangles [T,3,3] (view coords: u right, v up, depth = toward viewer) by
    dense point sampling; returns (depth [H,W], shade [H,W]), -inf where empty."""
    rng = np.random.default_rng(seed)
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    area = 0.5 * np.linalg.norm(n, axis=1)
    n = n / np.maximum(2 * area[:, None], 1e-12)
    per = np.maximum(1, np.ceil(3.0 * area / res ** 2)).astype(int)
    idx = np.repeat(np.arange(len(tri)), per)
    r = rng.random((len(idx), 2))
    flip = r.sum(1) > 1
    r[flip] = 1 - r[flip]
    t = tri[idx]
    p = t[:, 0] + r[:, :1] * (t[:, 1] - t[:, 0]) + r[:, 1:] * (t[:, 2] - t[:, 0])
    iu = ((p[:, 0] - lo[0]) / res).astype(int)
    iv = ((p[:, 1] - lo[1]) / res).astype(int)
    ok = (iu >= 0) & (iu < shape[1]) & (iv >= 0) & (iv < shape[0])
    iu, iv, p, idx = iu[ok], iv[ok], p[ok], idx[ok]
    depth = np.full(shape, -np.inf)
    np.maximum.at(depth, (iv, iu), p[:, 2])
    win = p[:, 2] >= depth[iv, iu]
    shade = np.zeros(shape)
    lam = np.abs(n[idx[win]] @ light)        # two-sided lighting
    shade[iv[win], iu[win]] = lam
    return depth, shade


def render(template, skull: np.ndarray, face: np.ndarray, path_front: Path, path_side: Path, title: str,
           res: float = 0.4):
    """Front and side views: bone shaded and opaque, skin translucent (alpha 0.45) where it lies in
    front of the bone, skin outline drawn where no bone is behind it. Own z-buffer (no GL needed)."""
    from PIL import Image, ImageDraw

    from . import canonical_face as cf

    _, ftri = cf.load_canonical()
    views = {path_front: (0, 1, 2, 1.0), path_side: (2, 1, 0, -1.0)}   # side: subject's right side
    for path, (ui, vi, di, sgn) in views.items():
        def to_view(x):
            return np.stack([x[:, ui], x[:, vi], sgn * x[:, di]], 1)

        S = to_view(skull.astype(np.float64))
        F = to_view(face.astype(np.float64))
        allp = np.concatenate([S, F])
        lo = allp.min(0) - 5
        hi = allp.max(0) + 5
        shape = (int((hi[1] - lo[1]) / res) + 1, int((hi[0] - lo[0]) / res) + 1)
        light = np.array([0.35, 0.45, 0.82])
        light /= np.linalg.norm(light)
        bd, bs = _splat(S[template.faces], res, lo, shape, light)
        fd, fs = _splat(F[ftri], res, lo, shape, light, seed=1)
        img = np.ones(shape + (3,))
        bone = np.isfinite(bd)
        bone_col = np.array([0.92, 0.88, 0.78])
        img[bone] = (0.25 + 0.75 * bs[bone, None]) * bone_col
        skin = np.isfinite(fd) & (~bone | (fd > bd))
        skin_col = np.array([0.86, 0.52, 0.42])
        a = 0.45
        img[skin] = (1 - a) * img[skin] + a * (0.45 + 0.55 * fs[skin, None]) * skin_col
        im = Image.fromarray((np.clip(img[::-1], 0, 1) * 255).astype(np.uint8))
        ImageDraw.Draw(im).text((8, 8), title + (" - front" if path == path_front else " - right side"),
                                fill=(0, 0, 0))
        path.parent.mkdir(parents=True, exist_ok=True)
        im.save(path)


def main(argv=None) -> int:
    from .population import load_population
    from .skull_pca import load_skull_pca, reconstruction_table
    from .template import load_template

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--build", type=Path, default=Path("build/anatomy"))
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/anatomy_validation.md"))
    ap.add_argument("--pca-out", type=Path, default=Path("benchmarks/results/skull_pca.md"))
    ap.add_argument("--renders", type=Path, default=Path("docs/renders"))
    ap.add_argument("--selfint-subjects", type=int, default=100, help="faces checked for self-intersection")
    ap.add_argument("--skull-selfint-subjects", type=int, default=5, help="skulls checked (about a minute each)")
    ap.add_argument("--penetration-subjects", type=int, default=0, help="0 = all")
    a = ap.parse_args(argv)
    tpl = load_template(a.build / "template.npz")
    pop = load_population(a.build / "population.npz")
    S = len(pop["sex"])
    out = [f"# Anatomy validation ({S} synthetic subjects, seed {int(pop['seed'])})", "",
           "Reproduce: `python -m cranio_export.anatomy.build --out build/anatomy && "
           "python -m cranio_export.anatomy.validate`.",
           "Synthetic reference population from one real skull (BodyParts3D) and published statistics; "
           "not clinical data.", "",
           f"Subjects: {int(pop['sex'].sum())} male, {int((1 - pop['sex']).sum())} female; split train/val/test = "
           f"{[int((pop['split'] == k).sum()) for k in range(3)]}.", "",
           "## Craniometrics (achieved on the skulls, distances between template landmark vertices)", ""]
    out += craniometric_table(pop)
    out += ["", "## Soft-tissue thickness at the table landmarks (bone landmark vertex to skin vertex)", ""]
    out += thickness_table(tpl, pop)
    n_pen = S if a.penetration_subjects <= 0 else min(S, a.penetration_subjects)
    rep = penetration_report(tpl, pop["skull_vertices"][:n_pen], pop["face_vertices"][:n_pen])
    out += ["", "## Penetration and self-intersection", "",
            f"- skin-skull penetration: {rep['subjects_with_penetration']} of {rep['subjects']} subjects "
            f"({100 * rep['subjects_with_penetration'] / rep['subjects']:.2f} %); of them with bone outside the "
            f"skin: {rep['subjects_with_bone_outside_skin']}; smallest skin-to-bone clearance "
            f"{rep['min_clearance_mm']:.2f} mm"]
    from . import canonical_face as cf

    _, ftri = cf.load_canonical()
    rng = np.random.default_rng(0)
    sel = rng.choice(S, size=min(S, a.selfint_subjects), replace=False)
    f = tpl.faces.astype(np.int64)
    groups = tpl.parts[f[:, 0]]
    sk_sel = sel[:max(0, a.skull_selfint_subjects)]
    base = self_intersecting_pairs(tpl.vertices, f, groups) if len(sk_sel) else -1
    sk_counts = [self_intersecting_pairs(pop["skull_vertices"][s], f, groups) for s in sk_sel]
    sk_new = sum(c > base for c in sk_counts)
    fc_any = sum(self_intersecting_pairs(pop["face_vertices"][s], ftri.astype(np.int64)) > 0 for s in sel)
    tvn = vertex_normals(tpl.vertices.astype(np.float64), f)
    flips = []
    for s in sel:
        vn = vertex_normals(pop["skull_vertices"][s].astype(np.float64), f)
        flips.append(float(((vn * tvn).sum(1) < 0).mean()))
    out += [f"- skull self-intersection: the template itself has {base} intersecting triangle pairs within "
            f"parts (thin plates - orbital walls, ethmoid, conchae, palate - are thinner than the 5.8 mm "
            f"remeshing edge, so the two sides' triangles cross); {sk_new} of {len(sk_sel)} checked subjects "
            f"have more than the template (counts: {sk_counts})",
            f"- face self-intersection: {fc_any} of {len(sel)} checked subjects ({100 * fc_any / len(sel):.1f} %)",
            f"- skull vertex normals flipped against the template (fold check): max share "
            f"{100 * max(flips):.3f} % of vertices"]
    text = "\n".join(out) + "\n"
    print(text)
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(text)
    pca_path = a.build / "skull_pca.npz"
    if pca_path.is_file():
        pca = load_skull_pca(pca_path)
        test = pop["skull_vertices"][pop["split"] == 2].astype(np.float64)
        rows = reconstruction_table(pca, test)
        mean_err = np.linalg.norm(test - pca.mean[None], axis=-1)
        t = ["# Skull PCA (50 components)", "",
             f"Fitted on the {int((pop['split'] == 0).sum())} train skulls; errors on the "
             f"{len(test)} test skulls (per-vertex Euclidean error, mm). Alignment: each skull in its own "
             "head frame (porions + left orbitale, rigid, size kept). V = "
             f"{pca.mean.shape[0]}.", "",
             "Reproduce: `python -m cranio_export.anatomy.build --out build/anatomy && "
             "python -m cranio_export.anatomy.validate`.", "",
             "| components | explained variance (train) | mean vertex error (test) | 95th percentile (test) |",
             "|---|---|---|---|",
             f"| 0 (mean skull) | 0 | {mean_err.mean():.3f} | {np.percentile(mean_err, 95):.3f} |"]
        t += [f"| {k} | {100 * ev:.2f} % | {m:.3f} | {p:.3f} |" for k, ev, m, p in rows]
        ptext = "\n".join(t) + "\n"
        print(ptext)
        a.pca_out.parent.mkdir(parents=True, exist_ok=True)
        a.pca_out.write_text(ptext)
    for name, s in (("subject0", 0), ("subject1", 1)):
        render(tpl, pop["skull_vertices"][s], pop["face_vertices"][s], a.renders / f"{name}_front.png",
               a.renders / f"{name}_side.png",
               f"synthetic subject {s} ({'male' if pop['sex'][s] else 'female'}); skin translucent over bone")
    return 0


if __name__ == "__main__":
    sys.exit(main())
