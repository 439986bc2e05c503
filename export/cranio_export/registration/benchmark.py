"""Registration and face-model benchmarks -> benchmarks/results/{registration,face_model}.md

    python -m cranio_export.registration.benchmark --anatomy build/anatomy --out benchmarks/results

Needs build/anatomy/{template.npz, population.npz, face_model.npz} (the anatomy build and
``python -m cranio_export.anatomy.face_model_build``) and ../shared/data for the mandible case.
Every target is a *different topology* (subdivided, warped or taken from the population, then
decimated with fast-simplification) at a random rigid placement; errors are in mm against the
known correspondence.
"""
from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np

from cranio.scan_fit import decode_face, fit_face_to_scan, rotation_matrix

from . import register
from ..anatomy.face_model_build import TEST, variance_table


def _remesh(v, f, max_edge, reduction):
    import fast_simplification
    import trimesh

    hv, hf = trimesh.remesh.subdivide_to_size(np.asarray(v, np.float64), np.asarray(f), max_edge=max_edge)
    return fast_simplification.simplify(hv.astype(np.float32), hf.astype(np.int32), target_reduction=reduction)


def _placement(rng):
    return rotation_matrix(rng.normal(size=3) * 2.0), rng.uniform(-300, 300, 3)


def _warp(v, amp, sigma, rng, n=6):
    cen = v[rng.choice(len(v), n, replace=False)]
    dirs = rng.normal(0, amp, (n, 3))
    return lambda x: x + np.exp(-((x[:, None] - cen[None]) ** 2).sum(-1) / (2 * sigma ** 2)) @ dirs


def _reg_case(tv, tf, target_v, target_f, truth, **kw):
    t0 = time.time()
    rig, res = register(tv, tf, target_v, target_f, **kw)
    dt = time.time() - t0
    e0 = np.linalg.norm(rig.apply(tv) - truth, axis=1)
    e = np.linalg.norm(res.vertices - truth, axis=1)
    return dict(rigid=e0.mean(), corr=e.mean(), corr95=np.percentile(e, 95), surf=res.distance.mean(),
                surf95=np.percentile(res.distance, 95), time=dt, n_t=len(tv), n_g=len(target_v))


def registration_rows(anatomy: Path, shared: Path, seed=0):
    import fast_simplification
    import trimesh

    rng = np.random.default_rng(seed)
    rows = []
    fm = np.load(anatomy / "face_model.npz")
    pop = np.load(anatomy / "population.npz")
    tpl = np.load(anatomy / "template.npz")
    test = np.nonzero(pop["split"] == TEST)[0][:3]
    # face: face-model mean registered to test-split population faces (remeshed, placed)
    for i in test:
        tgt = pop["face_vertices"][i].astype(np.float64)
        gv, gf = _remesh(tgt, fm["faces"], 2.0, 0.6)
        r, t = _placement(rng)
        rows.append(("face: model mean -> population face (test)", _reg_case(
            fm["mean"].astype(np.float64), fm["faces"], gv @ r.T + t, gf, tgt @ r.T + t)))
    # skull: decimated template registered to test-split population skulls (remeshed, placed)
    if "skull_vertices" in pop.files:
        sv = tpl["vertices"].astype(np.float64)
        dv, df = fast_simplification.simplify(sv.astype(np.float32), tpl["faces"].astype(np.int32),
                                              target_reduction=0.8)
        dv = dv.astype(np.float64)
        # truth for each decimated-template vertex: its point on the template (closest triangle,
        # barycentric) carried by the same barycentric weights onto the subject's skull
        from cranio.scan_fit import ScanSurface
        q, _, _, _, fid = ScanSurface(sv, tpl["faces"]).closest(dv, with_face=True)
        tri = tpl["faces"][fid]
        bary = _barycentric(q, sv[tri[:, 0]], sv[tri[:, 1]], sv[tri[:, 2]])
        for i in test[:2]:
            subj = pop["skull_vertices"][i].astype(np.float64)
            truth = (bary[:, :, None] * subj[tri]).sum(1)
            gv, gf = fast_simplification.simplify(subj.astype(np.float32), tpl["faces"].astype(np.int32),
                                                  target_reduction=0.5)
            r, t = _placement(rng)
            rows.append(("skull: template (decimated) -> population skull (test)", _reg_case(
                dv, df, gv @ r.T + t, gf, truth @ r.T + t)))
    mand = shared / "bodyparts3d" / "FMA52748.stl"
    if mand.is_file():
        m = trimesh.load(mand)
        tv, tf = fast_simplification.simplify(m.vertices.astype(np.float32), m.faces.astype(np.int32),
                                              target_reduction=0.85)
        tv = tv.astype(np.float64)
        for _ in range(2):
            w = _warp(tv, 3.0, 25.0, rng)
            gv, gf = fast_simplification.simplify(w(m.vertices).astype(np.float32), m.faces.astype(np.int32),
                                                  target_reduction=0.5)
            r, t = _placement(rng)
            rows.append(("mandible (BodyParts3D) -> warped remeshed copy", _reg_case(
                tv, tf, gv @ r.T + t, gf, w(tv) @ r.T + t)))
    return rows


def _barycentric(p, a, b, c):
    v0, v1, v2 = b - a, c - a, p - a
    d00, d01, d11 = (v0 * v0).sum(1), (v0 * v1).sum(1), (v1 * v1).sum(1)
    d20, d21 = (v2 * v0).sum(1), (v2 * v1).sum(1)
    den = np.maximum(d00 * d11 - d01 * d01, 1e-30)
    v = (d11 * d20 - d01 * d21) / den
    w = (d00 * d21 - d01 * d20) / den
    return np.stack([1 - v - w, v, w], 1)


def scan_fit_rows(anatomy: Path, n=8, seed=1):
    rng = np.random.default_rng(seed)
    fm = dict(np.load(anatomy / "face_model.npz"))
    pop = np.load(anatomy / "population.npz")
    test = np.nonzero(pop["split"] == TEST)[0][:n]
    e = int(fm["E"])
    out = []
    for i in test:
        face = pop["face_vertices"][i].astype(np.float64)
        expr = np.zeros(e)
        expr[rng.choice(e, 2, replace=False)] = rng.uniform(0.2, 0.8, 2)
        jaw = rng.uniform(0.0, 0.3)
        # the subject's own face (not a model sample) plus expression and jaw through the model
        shape_true = fm["subject_shape"][i].astype(np.float64)
        posed = decode_face(fm, shape_true, expr, jaw) - decode_face(fm, shape_true, None, 0.0) + face
        gv, gf = _remesh(posed, fm["faces"], 2.0, 0.6)
        r, t = _placement(rng)
        scan = gv @ r.T + t + rng.normal(0, 0.2, gv.shape)
        t0 = time.time()
        res = fit_face_to_scan(scan, gf, fm)
        dt = time.time() - t0
        err = np.linalg.norm(res["vertices"] - (posed @ r.T + t), axis=1)
        ang = np.degrees(np.arccos(np.clip((np.trace(res["rotation"].T @ r) - 1) / 2, -1, 1)))
        out.append(dict(err=err.mean(), err95=np.percentile(err, 95), rot=ang, jaw=abs(res["jaw"][0] - jaw),
                        shape=np.abs(res["shape"] - shape_true).mean(), resid=res["residual_mm"], time=dt))
    return out


def face_model_report(anatomy: Path) -> str:
    fm = np.load(anatomy / "face_model.npz")
    pop = np.load(anatomy / "population.npz")
    k = int(fm["K"])
    lines = ["# Face model (FLAME-style, MediaPipe 468-vertex topology)", "",
             "Built by `python -m cranio_export.anatomy.face_model_build --anatomy build/anatomy "
             "--out build/anatomy/face_model.npz` from the synthetic reference population "
             f"(this run: `{anatomy}`, {len(pop['split'])} subjects, seed {int(pop['seed']) if 'seed' in pop.files else '?'}; "
             f"train {int((pop['split'] == 0).sum())}, "
             f"test {int((pop['split'] == 2).sum())}). Reference model, not clinical data. "
             "Regenerate this page with `python -m cranio_export.registration.benchmark`.", "",
             f"Chosen K = {k} (fewest components with >= {100 * float(fm['variance_target']):.0f}% of the "
             f"training variance); E = {int(fm['E'])} expressions; jaw hinge at "
             "(" + ", ".join(f"{x:.2f}" for x in fm["jaw_hinge"][0]) + f") mm, axis +x ({fm['jaw_hinge_source']}).", "",
             "## Identity basis: explained variance (train) and held-out reconstruction (test)", "",
             "| K | explained variance | test vertex error mean (mm) | test p95 (mm) |", "|---|---|---|---|"]
    ev = fm["explained_variance"]
    x = pop["face_vertices"].reshape(len(pop["split"]), -1).astype(np.float64)
    tr, te = x[pop["split"] == 0], x[pop["split"] == TEST]
    mean = tr.mean(0)
    _, _, vt = np.linalg.svd(tr - mean, full_matrices=False)
    for kk, ratio in variance_table(ev):
        c = vt[:kk]
        rec = mean + ((te - mean) @ c.T) @ c
        err = np.linalg.norm((rec - te).reshape(len(te), -1, 3), axis=-1)
        mark = " (chosen)" if kk == k else ""
        lines.append(f"| {kk}{mark} | {100 * ratio:.2f}% | {err.mean():.3f} | {np.percentile(err, 95):.3f} |")
    if k not in [kk for kk, _ in variance_table(ev)]:
        c = vt[:k]
        rec = mean + ((te - mean) @ c.T) @ c
        err = np.linalg.norm((rec - te).reshape(len(te), -1, 3), axis=-1)
        lines.append(f"| {k} (chosen) | {100 * ev[:k].sum() / ev.sum():.2f}% | {err.mean():.3f} | "
                     f"{np.percentile(err, 95):.3f} |")
    lines += ["", "## Expression blendshapes (designed; identity part removed)", "",
              "| name | max displacement (mm) | norm kept after orthogonalisation |", "|---|---|---|"]
    for name, basis, kept in zip(fm["expression_names"], fm["expression_basis"], fm["expression_retained"]):
        lines.append(f"| {name} | {np.linalg.norm(basis, axis=1).max():.2f} | {100 * kept:.1f}% |")
    w = fm["jaw_weights"]
    lines += ["", f"Jaw weights: {int((w > 0.99).sum())} vertices at 1, {int((w < 0.01).sum())} at 0, "
              f"{int(((w >= 0.01) & (w <= 0.99)).sum())} blended (harmonic field).", ""]
    rows = scan_fit_rows(anatomy)
    a = {key: np.array([r[key] for r in rows]) for key in rows[0]}
    lines += ["## Face-scan fit (`cranio.scan_fit.fit_face_to_scan`, numpy + OpenCV)", "",
              f"{len(rows)} test-split subjects: the subject's own face with 2 random expressions "
              "(0.2-0.8) and a random jaw opening (0-0.3 rad), subdivided and decimated to another "
              "topology (~60% fewer vertices than the subdivided mesh), 0.2 mm Gaussian noise, random "
              "rotation (any orientation) and translation (+-300 mm). Errors against the true vertices.", "",
              "| metric | mean | max |", "|---|---|---|",
              f"| vertex error mean (mm) | {a['err'].mean():.3f} | {a['err'].max():.3f} |",
              f"| vertex error p95 (mm) | {a['err95'].mean():.3f} | {a['err95'].max():.3f} |",
              f"| rotation error (deg) | {a['rot'].mean():.3f} | {a['rot'].max():.3f} |",
              f"| jaw error (rad) | {a['jaw'].mean():.4f} | {a['jaw'].max():.4f} |",
              f"| shape coefficient abs error (SD units) | {a['shape'].mean():.3f} | {a['shape'].max():.3f} |",
              f"| residual to scan (mm) | {a['resid'].mean():.3f} | {a['resid'].max():.3f} |",
              f"| time per fit (s, shared 2-core CPU) | {a['time'].mean():.1f} | {a['time'].max():.1f} |", "",
              "Known limitation: a scan cropped inside the face (e.g. forehead missing) can bias the "
              "global placement (2 of 3 synthetic point-cloud cases failed during development); a "
              "rough `init=(R, t)` hint (12 deg / 15 mm off is enough in the tests) avoids it. Scans "
              "with more than the face (back of the head) are handled by the anchor starts "
              "(tests/test_scan_fit.py).", ""]
    return "\n".join(lines)


def registration_report(rows) -> str:
    lines = ["# Registration (rigid ICP + optimal-step NICP)", "",
             "`cranio_export.registration.register`: global rigid ICP (no scale) then NICP (Amberg et al. "
             "2007, stiffness 50..0.25, gamma 1). Targets are other topologies (decimated with "
             "fast-simplification) at random rigid placements; errors in mm. *Correspondence* = distance "
             "of each registered template vertex to its true corresponding point; *surface* = distance to "
             "the target surface (includes open-boundary vertices, which NICP leaves to the stiffness "
             "term). Regenerate: `python -m cranio_export.registration.benchmark`.", "",
             "| case | template V | target V | rigid only corr. mean | NICP corr. mean | NICP corr. p95 | "
             "surface mean | surface p95 | time (s) |", "|---|---|---|---|---|---|---|---|---|"]
    for name, r in rows:
        lines.append(f"| {name} | {r['n_t']} | {r['n_g']} | {r['rigid']:.2f} | {r['corr']:.2f} | "
                     f"{r['corr95']:.2f} | {r['surf']:.3f} | {r['surf95']:.3f} | {r['time']:.1f} |")
    lines += ["", "Correspondence along a smooth surface is only as good as the geometry defines it: "
              "NICP brings the template onto the surface (surface error) far better than it recovers "
              "the exact tangential position of each vertex (correspondence error).", ""]
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--anatomy", default="build/anatomy")
    ap.add_argument("--out", default="benchmarks/results")
    ap.add_argument("--only", choices=["registration", "face_model"], default=None)
    a = ap.parse_args(argv)
    anatomy, out = Path(a.anatomy), Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    repo = Path(__file__).resolve().parents[3]
    shared = Path(os.environ.get("CRANIO_SHARED_DATA", repo.parent / "shared" / "data"))
    if a.only in (None, "face_model"):
        (out / "face_model.md").write_text(face_model_report(anatomy))
        print(f"wrote {out / 'face_model.md'}")
    if a.only in (None, "registration"):
        (out / "registration.md").write_text(registration_report(registration_rows(anatomy, shared)))
        print(f"wrote {out / 'registration.md'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
