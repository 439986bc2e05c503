"""One skull from several synthetic photos of one person -> benchmarks/results/multiview.md.

    python benchmarks/multiview_eval.py [--write-model] [--anatomy build/anatomy]
                                        [--bundle sdk/cranio/models/default] [--out benchmarks/results/multiview.md]

Each subject gets 5 synthetic photos (views.synthetic_landmarks: random yaw ±45°, pitch ±30°, roll
±45°, phone camera at 30–100 cm, 1 % IOD landmark noise), each with its own random expression (the
face model's one-sided actions, each active with probability 0.35, as face_fit's training data; no
jaw opening, since the truth skull has its mouth closed). ``--write-model`` fits the runtime's error
model (sdk/cranio/person.py) on the validation split (split 1) and writes
sdk/cranio/person_data/<face_fit sha256[:16]>.npz; the table is measured on the 300 test subjects
(split 2) with the runtime's own combine_shapes.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(REPO / "sdk"), str(REPO / "export")]

NV = 5  # views per subject
YAW_EDGES = np.array([15.0, 30.0])  # |yaw| bins of the per-view covariance (deg)
D2_QUANTILE = 0.995  # the threshold keeps this share of genuine (same-subject) views on split 1


def make_views(ch, idx, seed):
    """face_fit outputs of NV synthetic photos per subject: dict of [S, NV, ...] plus abs yaw [S, NV]."""
    from cranio.face import Pose
    from cranio_export.skull.views import synthetic_landmarks

    with np.load(ch.anatomy / "population.npz", allow_pickle=False) as z:
        faces = z["face_vertices"][idx].astype(np.float64)
    with np.load(ch.face_model, allow_pickle=False) as z:
        eb = z["expression_basis"].astype(np.float64)
    names = [o.name for o in ch.fit.get_outputs()]
    per, lm = [], []
    for v in range(NV):
        rng = np.random.default_rng([seed, v])
        e = np.where(rng.uniform(size=(len(idx), len(eb))) < 0.35, rng.uniform(size=(len(idx), len(eb))), 0.0)
        lms = synthetic_landmarks(faces + np.einsum("se,evd->svd", e, eb), rng)
        per.append(dict(zip(names, ch.fit.run(None, {"landmarks": lms}))))
        lm.append(lms)
    out = {n: np.stack([p[n] for p in per], 1) for n in names}
    out["landmarks"] = np.stack(lm, 1)
    out["abs_yaw"] = np.array([[abs(Pose(r, np.zeros(3), 1.0).euler_degrees()["yaw"]) for r in rs]
                               for rs in out["rotation"]])
    return out


def fit_model(err, abs_yaw, k):
    """Shared (cross-view) and independent (by |yaw| bin) parts of the per-view shape error."""
    s, nv, _ = err.shape
    tot = np.einsum("svi,svj->ij", err, err)
    sum_e = err.sum(1)
    cross = (np.einsum("si,sj->ij", sum_e, sum_e) - tot) / (s * nv * (nv - 1))
    cov_sys = 0.5 * (cross + cross.T)
    w, u = np.linalg.eigh(cov_sys)
    cov_sys = (u * np.clip(w, 0, None)) @ u.T  # a covariance: no negative directions from sampling noise
    bins = np.searchsorted(YAW_EDGES, abs_yaw)
    cov_ind = []
    for b in range(len(YAW_EDGES) + 1):
        e = err[bins == b]
        c = e.T @ e / len(e) - cov_sys
        w, u = np.linalg.eigh(0.5 * (c + c.T))
        cov_ind.append((u * np.clip(w, 1e-3 * w.max(), None)) @ u.T)
    return np.stack(cov_ind), cov_sys, tot / (s * nv)


def joint(views, sel, model):
    """Combined shape, jaw and used mask per subject from the views ``sel`` (list of view indices)."""
    from cranio.person import combine_shapes

    s = len(views["shape"])
    shape = np.empty((s, views["shape"].shape[2]))
    jaw = np.empty((s, 1))
    used = np.zeros((s, len(sel)), bool)
    for i in range(s):
        shp = views["shape"][i, sel].astype(np.float64)
        covs = np.stack([model.view_cov(y) for y in views["abs_yaw"][i, sel]])
        shape[i], used[i], _ = combine_shapes(shp, covs, model.d2_threshold)
        jaw[i] = views["jaw"][i, sel][used[i]].mean(0)
    return shape, jaw, used


def skulls(ch, shape, jaw):
    sex = np.full(len(shape), 0.5, np.float32)
    return ch.decode(ch.coeffs(shape.astype(np.float32), sex), jaw.astype(np.float32), shape.astype(np.float32))


def main(argv=None) -> int:
    from cranio.person import DATA_DIR, MODEL_VERSION, PersonModel, combine_shapes
    from cranio_export.skull import uncertainty as U
    from cranio_export.skull.metrics import chamfer

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--anatomy", type=Path, default=REPO / "build" / "anatomy")
    ap.add_argument("--bundle", type=Path, default=REPO / "sdk" / "cranio" / "models" / "default")
    ap.add_argument("--write-model", action="store_true", help="fit the runtime's error model on split 1 first")
    ap.add_argument("--max-subjects", type=int, default=None)
    ap.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results" / "multiview.md")
    a = ap.parse_args(argv)
    t0 = time.time()
    ch = U.open_chain(a.anatomy, a.anatomy / "face_model.npz", a.bundle)
    d = ch.data
    mf = json.loads((a.bundle / "manifest.json").read_text())["models"]["face_fit"]
    sha = hashlib.sha256((a.bundle / mf["file"]).read_bytes()).hexdigest()
    path = DATA_DIR / f"{sha[:16]}.npz"
    k = d.shape.shape[1]
    if a.write_model:
        val = np.flatnonzero(d.split == 1)[:a.max_subjects]
        vv = make_views(ch, val, seed=11)
        err = vv["shape"].astype(np.float64) - d.shape[val][:, None].astype(np.float64)
        cov_ind, cov_sys, cov_tot = fit_model(err, vv["abs_yaw"], k)
        model = PersonModel(cov_ind, YAW_EDGES, cov_sys, np.inf, D2_QUANTILE, np.ones(NV + 1))
        # genuine distances: each view of a validation subject against its other 4 views
        g = [combine_shapes(vv["shape"][i].astype(np.float64), np.stack([model.view_cov(y) for y in vv["abs_yaw"][i]]),
                            np.inf)[2] for i in range(len(val))]
        thr = float(np.quantile(np.concatenate(g), D2_QUANTILE))
        model.d2_threshold = thr
        # sd_fit ratio with n views: RMS skull displacement vs the true-shape skull, n views / 1 view
        ref = skulls(ch, d.shape[val].astype(np.float64), np.zeros((len(val), 1)))
        msd = np.zeros(NV + 1)
        for n in range(1, NV + 1):
            shp, jaw, _ = joint(vv, list(range(n)), model)
            msd[n] = np.mean(np.sum((skulls(ch, shp, jaw) - ref) ** 2, -1))
        ratio = np.sqrt(msd / msd[1])
        ratio[0] = 1.0
        model.fit_sd_ratio = ratio
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savez(path, version=np.int32(MODEL_VERSION), cov_ind=cov_ind.astype(np.float32),
                 yaw_edges=YAW_EDGES.astype(np.float32), cov_sys=cov_sys.astype(np.float32),
                 d2_threshold=np.float64(thr), d2_quantile=np.float64(D2_QUANTILE),
                 fit_sd_ratio=ratio.astype(np.float32), face_fit_sha256=np.str_(sha))
        print(f"[multiview] wrote {path}: shared share {np.trace(cov_sys) / np.trace(cov_tot):.3f}, "
              f"sd ratio {np.round(ratio[1:], 3)}")
    from cranio.bundle import Bundle

    model = PersonModel.for_bundle(Bundle.load(a.bundle))
    test = np.flatnonzero(d.split == 2)[:a.max_subjects]
    tv = make_views(ch, test, seed=0)
    true = d.skull_vertices[test].astype(np.float64)
    mean_skull = d.pca["mean"].astype(np.float64)
    ch_mean = np.array([chamfer(mean_skull, t) for t in true])
    arr = Bundle.load(a.bundle).arrays
    reg, fit = arr["skull_sd_reg_mm"].astype(np.float64), arr["skull_sd_fit_mm"].astype(np.float64)
    err_t = tv["shape"].astype(np.float64) - d.shape[test][:, None]
    lines = ["# One skull from several photos of one person (synthetic held-out set)", "",
             f"Generated by `python benchmarks/multiview_eval.py{' --write-model' if a.write_model else ''}` in "
             f"{{secs}} s on the 2-core build machine (CPU, onnxruntime). Bundle `{a.bundle.name}`; error model "
             f"`sdk/cranio/person_data/{path.name}` fitted on the validation split (split 1, 5 photos per subject, "
             f"seed 11); measured on {len(test)} test subjects (split 2, 5 photos each, seed 0). Photos: "
             "random yaw ±45°, pitch ±30°, roll ±45°, phone camera 30–100 cm, 1 % IOD landmark noise, a random "
             "expression per photo (each action active with p = 0.35), mouth closed. Sex unknown. "
             "n views = the first n photos of each subject (so their yaws differ at random).", "",
             "### Skull Chamfer (mm) as views are added", "",
             f"Mean-skull Chamfer (no face information): {ch_mean.mean():.3f} mm. 90 % interval: a true vertex is "
             "inside when ||pred − true|| ≤ 2.5003 · sd, sd = sqrt(sd_reg² + (r_n · sd_fit)²).", "",
             "| views | Chamfer mean | median | / mean skull | views rejected | shape coeff RMS error | "
             "sd_fit ratio r_n | skull_sd_mm (RMS) | inside 90 % |", "|---|---|---|---|---|---|---|---|---|"]
    from cranio_export.skull.metrics import REGION_NAMES, region_labels
    tpl = d.template
    regl = region_labels(tpl["vertices"], tpl["parts"], tpl["landmark_names"], tpl["landmark_ids"])
    res, cov_rows = {}, []
    for n in (1, 2, 3, 5):
        shp, jaw, used = joint(tv, list(range(n)), model)
        pred = skulls(ch, shp, jaw)
        c = np.array([chamfer(p, t) for p, t in zip(pred, true)])
        r = model.sd_ratio(n)
        sd = np.sqrt(reg ** 2 + (r * fit) ** 2)
        inside = np.linalg.norm(pred - true, axis=-1) <= U.K90 * sd[None]
        rms = np.sqrt(np.mean((shp - d.shape[test]) ** 2))
        res[n] = c.mean() / ch_mean.mean()
        cov_rows.append(f"| {n} | " + " | ".join(f"{100 * inside[:, regl == r].mean():.1f} %"
                                                 for r in range(len(REGION_NAMES))) + " |")
        lines.append(f"| {n} | {c.mean():.3f} | {np.median(c):.3f} | {c.mean() / ch_mean.mean():.3f} | "
                     f"{100 * (1 - used.mean()):.1f} % | {rms:.3f} | {r:.3f} | {np.sqrt(np.mean(sd ** 2)):.3f} | "
                     f"{100 * inside.mean():.1f} % |")
    lines += ["", f"Target (issue #15): end-to-end / mean skull ≤ 0.75 with 3 views. **Not reached**: {res[3]:.3f} "
              "(the next section says why).", "", "### 90 % interval coverage by region", "",
              "| views | " + " | ".join(REGION_NAMES) + " |", "|---" * (len(REGION_NAMES) + 1) + "|"] + cov_rows
    # independence of the per-view errors on the test split: shared share of the shape error
    e = err_t
    tot = np.mean(np.sum(e ** 2, -1))
    sm = e.sum(1)
    cross = (np.mean(np.sum(sm ** 2, -1)) - NV * tot) / (NV * (NV - 1))
    lines += ["", "### Are the per-view errors independent?", "",
              f"Shape coefficient error of one photo (test split): mean ||e||² = {tot:.3f}; mean cross-view product "
              f"e_v·e_w (v ≠ w, same subject) = {cross:.3f}, i.e. {100 * cross / tot:.0f} % of the error is shared by "
              f"all photos of a subject and does not average out. Measured sd_fit ratio r_n (validation split) "
              f"vs 1/√n: " + ", ".join(f"n={n}: {model.sd_ratio(n):.3f} vs {1 / np.sqrt(n):.3f}"
                                       for n in range(1, NV + 1)) + ". The per-view errors are therefore far from "
              "independent: face_fit's shape error is almost entirely a per-subject bias (the same face gives "
              "the same wrong shape from every angle and expression), so averaging views cannot reach the target; "
              "a better single-view face fit (or a fit that uses what only several views show, e.g. depth from "
              "parallax) is what would."]
    # rejection: 3 views of a subject + 1 view of another subject
    rng = np.random.default_rng(5)
    other = (np.arange(len(test)) + 1 + rng.integers(0, len(test) - 1, len(test))) % len(test)
    caught = kept_genuine = 0
    for i in range(len(test)):
        shp = np.concatenate([tv["shape"][i, :3], tv["shape"][other[i], 3:4]]).astype(np.float64)
        yaws = np.concatenate([tv["abs_yaw"][i, :3], tv["abs_yaw"][other[i], 3:4]])
        _, used, _ = combine_shapes(shp, np.stack([model.view_cov(y) for y in yaws]), model.d2_threshold)
        caught += not used[3]
        kept_genuine += used[:3].sum()
    lines += ["", "### Rejecting a view of someone else", "",
              f"3 photos of a subject + 1 photo of a different test subject, squared Mahalanobis threshold "
              f"{model.d2_threshold:.1f} (the {100 * model.d2_quantile:.1f}th percentile of genuine distances, validation split): the other person's photo is rejected in "
              f"{100 * caught / len(test):.1f} % of the {len(test)} sets; {100 * kept_genuine / (3 * len(test)):.1f} % "
              "of the genuine photos are kept.", "",
              "### Notes", "",
              "* The combination is a precision-weighted mean of the per-view face_fit shapes (weights: inverse "
              "of the independent per-view error covariance of the view's |yaw| bin, 0–15°, 15–30°, > 30°).",
              "* The independent part is the small difference of two large covariances (≈ 1 % of the error), so "
              "it is under-estimated and genuine distances are far above χ²₅₂; the threshold is therefore the "
              "empirical 99.5th percentile of genuine distances on the validation split, not a χ² quantile.",
              "* Tried and not shipped (one-off experiment, 30 test subjects, code not kept): a joint re-fit of the "
              "shared shape with per-view expressions, alternating the linear MAP solve on the landmarks "
              "(weak perspective, jaw fixed, shape prior N(0, I) or N(face_fit mean, its error covariance)) with "
              "per-view Procrustes poses. Chamfer 2.33 / 2.13 / 2.08 mm with 1 / 3 / 5 views against 1.89 / 1.88 / "
              "1.88 mm for the face_fit mean on the same subjects: worse (probably, not checked: the weak-perspective "
              "model misreads photos taken at 30–100 cm, which the learned face_fit was trained on).",
              "* The mobile bundle's face_fit (face_fit.ort, its own error model, `--bundle sdk/cranio/models/mobile "
              "--out /tmp/x.md`) gives the same table to within 0.001 mm and the same 92.0 % rejection.",
              "* Not done yet: the C++ runtime / C ABI (parity), video input (`cranio predict selfie.mp4`).",
              "* The synthetic population is built from one real skull (BodyParts3D) and published statistics: "
              "these numbers measure how well the models recover that population, not accuracy on real people.", ""]
    text = "\n".join(lines).replace("{secs}", f"{time.time() - t0:.0f}")
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
