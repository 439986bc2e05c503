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
import json
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(REPO / "sdk"), str(REPO / "export")]

from cranio_export.person_eval import NV, add_joint_ratio, joint, make_views, skulls, write_model  # noqa: E402  (shared with the bundle build)


def proxy(bundle: Path, out: Path, n_subjects: int = 40) -> int:
    """Without the anatomy build: the 40 held-out subjects of tests/data/skull_heldout_small.npz (true shape
    and skull coefficients of test-split subjects). Their faces are the face MODEL's (mean + shape basis x true
    shape, no out-of-model residual, so this flatters any fit) and their true skull is its 50-coefficient PCA
    projection decoded (no truncation residual); photos as make_views (seed 0). Mean vs joint fit, default
    focal (35 mm-equivalent prior) and the true focal as the prior centre (as from EXIF)."""
    from cranio import Predictor
    from cranio.face import Pose
    from cranio.person import PersonModel
    from cranio.joint_fit import JOINT
    from cranio_export.person_eval import landmarker_errors
    from cranio_export.skull import uncertainty as U
    from cranio_export.skull.metrics import chamfer
    from cranio_export.skull.views import synthetic_views

    t0 = time.time()
    p = Predictor.from_bundle(bundle)
    arr = p.bundle.arrays
    fm, model = p._face_model(), PersonModel.for_bundle(p.bundle)
    with np.load(REPO / "tests" / "data" / "skull_heldout_small.npz") as z:
        shape = z["shape"].astype(np.float64)[:n_subjects]
        sc = z["skull_coeffs"][:n_subjects].astype(np.float32)
    s = len(shape)
    eb = arr["face_expression_basis"].astype(np.float64)
    faces = arr["face_mean"][None] + np.einsum("sk,kvd->svd", shape, arr["face_shape_basis"].astype(np.float64))
    zero = np.zeros((s, 1), np.float32)
    true = p.skull_decoder.run(sc, zero, shape.astype(np.float32)).astype(np.float64)
    mean_skull = p.skull_decoder.run(np.zeros_like(sc), zero, np.zeros_like(sc[:, :1]).repeat(shape.shape[1], 1))
    cm = np.mean([chamfer(mean_skull[0].astype(np.float64), t) for t in true])
    reg, fit = arr["skull_sd_reg_mm"].astype(np.float64), arr["skull_sd_fit_mm"].astype(np.float64)
    ref = p.skull_decoder.run(p.skull_regressor.run(shape.astype(np.float32), 0.5), zero, shape.astype(np.float32))
    rows, res = [], {}

    def photos(cond):
        fits, lms, foc = [], [], []
        for v in range(NV):
            rng = np.random.default_rng([0, v])
            e = np.where(rng.uniform(size=(s, len(eb))) < 0.35, rng.uniform(size=(s, len(eb))), 0.0)
            o = list(synthetic_views(faces + np.einsum("se,evd->svd", e, eb), rng,
                                     noise_iod=0.01 if cond == "sim" else 0.0))
            r2 = np.random.default_rng([99, v])
            lm = np.stack([x[0] if cond == "sim" else landmarker_errors(x[0], r2) for x in o]).astype(np.float32)
            fits.append(p.face_fit.run(lm))
            lms.append(lm)
            foc.append([x[2] for x in o])
        tv = {k: np.stack([f[k] for f in fits], 1) for k in fits[0]}
        tv["landmarks"], tv["focal_px"] = np.stack(lms, 1), np.array(foc).T
        tv["abs_yaw"] = np.array([[abs(Pose(r, np.zeros(3), 1.0).euler_degrees()["yaw"]) for r in rs]
                                  for rs in tv["rotation"]])
        return tv

    for cond in ("sim", "landmarker"):
        tv, disp = photos(cond), {}
        for method in ("mean", "joint", "joint, true focal") if cond == "sim" else ("mean", "joint"):
            for n in (1, 2, 3, 5):
                shp, jaw, _ = joint(tv, list(range(n)), model, None if method == "mean" else fm, method.endswith("focal"))
                c32 = p.skull_regressor.run(shp.astype(np.float32), 0.5)
                pred = p.skull_decoder.run(c32, jaw.astype(np.float32), shp.astype(np.float32)).astype(np.float64)
                c = np.array([chamfer(a_, b_) for a_, b_ in zip(pred, true)])
                disp[method, n] = np.mean(np.sum((pred - ref) ** 2, -1))  # vs the true-shape skull
                dist = np.linalg.norm(pred - true, axis=-1)
                r_row = np.sqrt(disp[method, n] / disp["mean", 1])
                cover = [100 * np.mean(dist <= U.K90 * np.sqrt(reg ** 2 + (r * fit) ** 2)[None])
                         for r in (model.sd_ratio(n), r_row)]
                res[cond, method, n] = c.mean() / cm
                rows.append(f"| {cond} | {method} | {n} | {c.mean():.3f} | {c.mean() / cm:.3f} | "
                            f"{np.sqrt(np.mean((shp - shape) ** 2)):.3f} | {cover[0]:.1f} % | {r_row:.3f} | "
                            f"{cover[1]:.1f} % |")
    text = "\n".join([
        "# Joint multi-view fit: proxy measurement (no anatomy build)", "",
        f"Generated by `python benchmarks/multiview_eval.py --proxy` in {time.time() - t0:.0f} s on the 2-core machine "
        f"(load from other sessions). Bundle `{bundle.name}`. The " + (proxy.__doc__ or "").split("Without the anatomy build: the ")[1]
        .replace("\n   ", "").replace("    ", " ").strip(), "",
        f"Mean-skull Chamfer against these truths: {cm:.3f} mm. Coverage: the share of true vertices within "
        "2.5003 · sd, sd = sqrt(sd_reg² + (r · sd_fit)²), against the PCA-projected truth, with the bundle's "
        "(mean-method, validation) r_n and with r = the RMS skull displacement from the true-shape skull of this "
        "row over face_fit's one view, measured on these same subjects (in-sample: it shows what a validation-split "
        "r_n for the joint fit would give, it is not one).", "",
        "Photos: sim = make_views' camera and 1 % IOD independent noise (the table above's); landmarker = the same "
        "camera without that noise, with person_eval.landmarker_errors instead (z scale 0.9-1.05, jitter 0.4-3 % "
        "IOD, smooth systematic field 0.5-3.5 % IOD: face_fit's training noise model).", "",
        "| photos | method | views | Chamfer mean (mm) | / mean skull | shape coeff RMS error | inside 90 % (bundle r_n) | "
        "r (this row) | inside 90 % (r) |", "|---|---|---|---|---|---|---|---|---|"] + rows + ["",
        "The joint fit's settings: cranio.joint_fit.JOINT " + json.dumps(JOINT) + ".", ""])
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(text)
    print(text)
    return 0


def main(argv=None) -> int:
    from cranio.person import DATA_DIR, PersonModel, combine_shapes
    from cranio_export.person_eval import face_fit_sha, face_model_arrays
    from cranio.joint_fit import joint_sd_ratio, joint_sd_ratios
    from cranio_export.skull import uncertainty as U
    from cranio_export.skull.metrics import chamfer

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--anatomy", type=Path, default=REPO / "build" / "anatomy")
    ap.add_argument("--bundle", type=Path, default=REPO / "sdk" / "cranio" / "models" / "default")
    ap.add_argument("--write-model", action="store_true", help="fit the runtime's error model on split 1 first")
    ap.add_argument("--write-joint-ratio", action="store_true", help="only add the joint fit's per-vertex sd ratio "
                    "(split 1) to the bundle face_fit's person_data npz, keeping its fitted error model; then rebuild the "
                    "bundle (python -m cranio_export.build_bundle --base B --keep-vision ...) and run without it")
    ap.add_argument("--max-subjects", type=int, default=None)
    ap.add_argument("--proxy", action="store_true", help="no anatomy build: tests/data's 40 held-out subjects "
                    "(in-model faces), to benchmarks/results/multiview_proxy.md unless --out")
    ap.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results" / "multiview.md")
    a = ap.parse_args(argv)
    if a.proxy:
        return proxy(a.bundle, a.out if "--out" in (argv or sys.argv) else REPO / "benchmarks" / "results" /
                     "multiview_proxy.md")
    t0 = time.time()
    ch = U.open_chain(a.anatomy, a.anatomy / "face_model.npz", a.bundle)
    d = ch.data
    path = DATA_DIR / f"{face_fit_sha(a.bundle)[:16]}.npz"
    if a.write_model:
        write_model(ch, a.bundle, a.max_subjects)
    elif a.write_joint_ratio:  # then rebuild the bundle (build_bundle --base ... --keep-vision) and run again
        add_joint_ratio(ch, a.bundle)
        return 0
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
             f"Generated by `python benchmarks/multiview_eval.py{' --write-model' if a.write_model else ''}{' --anatomy ' + str(a.anatomy) if a.anatomy.resolve() != (REPO / 'build' / 'anatomy').resolve() else ''}` in "
             f"{{secs}} s on the 2-core build machine (CPU, onnxruntime). Bundle `{a.bundle.name}`; error model "
             f"`sdk/cranio/person_data/{path.name}` fitted on the validation split (split 1, 5 photos per subject, "
             f"seed 11); measured on {len(test)} test subjects (split 2, 5 photos each, seed 0). Photos: "
             "random yaw ±45°, pitch ±30°, roll ±45°, phone camera 30–100 cm, 1 % IOD landmark noise, a random "
             "expression per photo (each action active with p = 0.35), mouth closed. Sex unknown. "
             "n views = the first n photos of each subject (so their yaws differ at random).", "",
             "### Skull Chamfer (mm) as views are added", "",
             f"Mean-skull Chamfer (no face information): {ch_mean.mean():.3f} mm. 90 % interval: a true vertex is "
             "inside when ||pred − true|| ≤ 2.5003 · sd, sd = sqrt(sd_reg² + (r_n · sd_fit)²).", "",
             "| method | views | Chamfer mean | median | / mean skull | views rejected | shape coeff RMS error | "
             "sd_fit ratio r_n (RMS) | skull_sd_mm (RMS) | inside 90 % |", "|---|---|---|---|---|---|---|---|---|---|"]
    from cranio_export.skull.metrics import REGION_NAMES, region_labels
    tpl = d.template
    regl = region_labels(tpl["vertices"], tpl["parts"], tpl["landmark_names"], tpl["landmark_ids"])
    res, cov_rows = {}, []
    fm = face_model_arrays(a.bundle)
    joint_ratios = joint_sd_ratios(Bundle.load(a.bundle))
    for method in ("mean", "joint"):
        for n in (1, 2, 3, 5):
            shp, jaw, used = joint(tv, list(range(n)), model, fm if method == "joint" else None)
            pred = skulls(ch, shp, jaw)
            c = np.array([chamfer(p, t) for p, t in zip(pred, true)])
            r = model.sd_ratio(n) if method == "mean" else joint_sd_ratio(model, joint_ratios, n)
            sd = np.sqrt(reg ** 2 + (r * fit) ** 2)
            inside = np.linalg.norm(pred - true, axis=-1) <= U.K90 * sd[None]
            rms = np.sqrt(np.mean((shp - d.shape[test]) ** 2))
            res[method, n] = c.mean() / ch_mean.mean()
            cov_rows.append(f"| {method} | {n} | " + " | ".join(f"{100 * inside[:, regl == r].mean():.1f} %"
                                                               for r in range(len(REGION_NAMES))) + " |")
            lines.append(f"| {method} | {n} | {c.mean():.3f} | {np.median(c):.3f} | {c.mean() / ch_mean.mean():.3f} | "
                         f"{100 * (1 - used.mean()):.1f} % | {rms:.3f} | {np.sqrt(np.mean((r * fit) ** 2) / np.mean(fit ** 2)):.3f} | "
                         f"{np.sqrt(np.mean(sd ** 2)):.3f} | "
                         f"{100 * inside.mean():.1f} % |")
    ok = res["joint", 3] <= 0.75
    lines += ["", f"Target (issue #15): end-to-end / mean skull ≤ 0.75 with 3 views: joint fit {res['joint', 3]:.3f} "
              f"({'reached' if ok else 'not reached'}), mean of the face_fit shapes {res['mean', 3]:.3f}.", "",
              "### 90 % interval coverage by region", "",
              "| method | views | " + " | ".join(REGION_NAMES) + " |", "|---" * (len(REGION_NAMES) + 2) + "|"] + cov_rows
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
    with np.load(path, allow_pickle=False) as z:  # the synthetic threshold, when a real-photo one replaced it
        synth = float(z["d2_threshold_synthetic"]) if "d2_threshold_synthetic" in z.files else None
    thresholds = [model.d2_threshold] + ([synth] if synth is not None else [])
    caught, kept_genuine = np.zeros(len(thresholds)), np.zeros(len(thresholds))
    for i in range(len(test)):
        shp = np.concatenate([tv["shape"][i, :3], tv["shape"][other[i], 3:4]]).astype(np.float64)
        yaws = np.concatenate([tv["abs_yaw"][i, :3], tv["abs_yaw"][other[i], 3:4]])
        for t, thr in enumerate(thresholds):
            _, used, _ = combine_shapes(shp, np.stack([model.view_cov(y) for y in yaws]), thr)
            caught[t] += not used[3]
            kept_genuine[t] += used[:3].sum()
    source = json.loads((a.bundle / "manifest.json").read_text())["person_model"].get(
        "d2_threshold_source", f"the {100 * model.d2_quantile:.1f}th percentile of genuine distances, validation split")
    lines += ["", "### Rejecting a view of someone else", "",
              f"3 photos of a subject + 1 photo of a different test subject, squared Mahalanobis threshold "
              f"{model.d2_threshold:.1f} ({source}): the other person's photo is rejected in "
              f"{100 * caught[0] / len(test):.1f} % of the {len(test)} sets; {100 * kept_genuine[0] / (3 * len(test)):.1f} % "
              "of the genuine photos are kept." + (
                  f" At the synthetic threshold {synth:.1f}: {100 * caught[1] / len(test):.1f} % rejected, "
                  f"{100 * kept_genuine[1] / (3 * len(test)):.1f} % kept (it threw away a quarter of a real person's own "
                  "views: benchmarks/results/person_real_views.md)." if synth is not None else ""), "",
              "### Notes", "",
              "* The combination is a precision-weighted mean of the per-view face_fit shapes (weights: inverse "
              "of the independent per-view error covariance of the view's |yaw| bin, 0–15°, 15–30°, > 30°).",
              "* The independent part is the small difference of two large covariances (≈ 1 % of the error), so "
              "it is under-estimated and genuine distances are far above χ²₅₂; the threshold is therefore the "
              "empirical 99.5th percentile of genuine distances on the validation split, not a χ² quantile.",
              "* joint rows: cranio.joint_fit.joint_fit (what predict_person(joint=True) runs when it has every kept view's "
              "landmarks and image size): the shared shape fitted to all kept views' landmarks in full perspective "
              "(per-view rotation, scale, translation, focal length with a 35 mm-equivalent prior, expression, jaw), "
              "Levenberg-Marquardt from the face_fit outputs; its r_n is the bundle's person_joint_fit_sd_ratio "
              "(per skull vertex, relative to ONE view's face_fit; the column gives its RMS weighted by sd_fit), else the "
              "mean's. Both runtimes run it (cpp_runtime/src/joint_fit.cc; C ABI, Java). An earlier weak-perspective joint re-fit (session 6, 30 "
              "subjects, not kept) was worse than the mean: 2.33 / 2.13 / 2.08 mm with 1 / 3 / 5 views.",
              "* The mobile bundle's face_fit (face_fit.ort, its own error model, `--bundle sdk/cranio/models/mobile "
              "--out /tmp/x.md`) gave the same mean rows to within 0.001 mm (session 7); it carries no joint SD ratio "
              "(its joint results use the mean's ratio, which over-covers).",
              "* The synthetic population is built from one real skull (BodyParts3D) and published statistics: "
              "these numbers measure how well the models recover that population, not accuracy on real people.", ""]
    text = "\n".join(lines).replace("{secs}", f"{time.time() - t0:.0f}")
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
