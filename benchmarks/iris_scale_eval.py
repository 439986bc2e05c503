"""How much of the end-to-end skull error is size, and what a measured iris buys (issue #15 item 2).

    python benchmarks/iris_scale_eval.py [--bundle sdk/cranio/models/default] [--anatomy build/anatomy]
        [--face-fit PATH] [--max-subjects N] [--out benchmarks/results/iris_scale.md]

On the held-out test subjects (split 2) of the synthetic population: one synthetic photo per subject
(skull.views.synthetic_landmarks, the same views and seed as benchmarks/skull_eval.py's end-to-end
rows), the bundle's face_fit -> skull_regressor -> skull_decoder. Measured:

1. Size: symmetric Chamfer of the predicted skull raw, after the best translation, after the best
   uniform scale + translation, and after the best similarity (scale + rotation + translation), all
   least squares over the template's vertex correspondence; the same for the identity face.
2. Iris: per subject a true horizontal visible iris diameter ~ N(11.7, 0.5) mm (independent of the
   face), imaged at the true px/mm at the eyes (focal / depth of the eye centres) with a relative
   measurement error; the face fit's log-scale and the iris's log-scale are combined by precision
   (the fit's SD measured on the validation split, the iris's SD = population SD (+) measurement SD),
   the face is rescaled about its centroid by the scale change, and the identity shape is the least-
   squares projection of that face onto the shape basis (cranio_export.face_fit.iris, the same
   arithmetic the ONNX graph runs). "perfect scale" uses the true px/mm of the face centroid (the
   quantity the weak-perspective fit estimates).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from recorded import REPO, repo_relative  # benchmarks/recorded.py (the script's own folder)

sys.path[:0] = [str(REPO / "export"), str(REPO / "sdk")]

from cranio_export.bundle_writer import _session  # noqa: E402
from cranio_export.face_fit.iris import IRIS_MM, IRIS_SD_MM, combine_scale, rescale_identity  # noqa: E402
from cranio_export.skull.metrics import chamfer  # noqa: E402
from cranio_export.skull.train import load_data  # noqa: E402
from cranio_export.skull.views import synthetic_views  # noqa: E402

# MediaPipe eye-corner landmarks (outer, inner) of each eye: the iris centre lies between them.
EYES = ((33, 133), (263, 362))
NOISE_LEVELS = (0.01, 0.03, 0.05, 0.10)


def views_with_eye_scale(faces: np.ndarray, seed: int, noise_iod: float = 0.01):
    """synthetic_landmarks' views (the same random stream) plus, per subject, the true px/mm at the eye
    centres (focal / depth) and at the face centroid (focal / depth of the centroid)."""
    eye_scale, centroid_scale = np.empty(len(faces)), np.empty(len(faces))
    out = np.empty(faces.shape, np.float64)
    for i, (p, cam, focal, depth) in enumerate(synthetic_views(faces, np.random.default_rng(seed), noise_iod)):
        out[i] = p
        z_eyes = np.mean([cam[list(e), 2].mean() for e in EYES])
        eye_scale[i], centroid_scale[i] = focal / z_eyes, focal / depth
    return out.astype(np.float32), eye_scale, centroid_scale


def align(p: np.ndarray, t: np.ndarray, mode: str) -> np.ndarray:
    """p moved onto t (same vertex order) by least squares: 'raw', 'translation', 'scale' (uniform
    scale + translation) or 'similarity' (Umeyama: scale + rotation + translation)."""
    if mode == "raw":
        return p
    pc, tc = p.mean(0), t.mean(0)
    dp, dt = p - pc, t - tc
    if mode == "translation":
        return dp + tc
    if mode == "scale":
        return (dp * dt).sum() / (dp * dp).sum() * dp + tc
    u, sv, vt = np.linalg.svd(dt.T @ dp)
    d = np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))])
    rot = u @ d @ vt
    s = np.trace(np.diag(sv) @ d) / (dp * dp).sum()
    return s * dp @ rot.T + tc


MODES = ("raw", "translation", "scale", "similarity")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bundle", type=Path, default=REPO / "sdk" / "cranio" / "models" / "default")
    ap.add_argument("--anatomy", type=Path, default=REPO / "build" / "anatomy")
    ap.add_argument("--face-fit", type=Path, default=None, help="default: the bundle's face_fit model")
    ap.add_argument("--max-subjects", type=int, default=None)
    ap.add_argument("--seed", type=int, default=0, help="view seed (0: skull_eval.py's)")
    ap.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results" / "iris_scale.md")
    ap.add_argument("--iris-bundle", type=Path, default=None,
                    help="a bundle with the 478-point landmarker (Face.iris): adds the fixture photos' iris vs fit scale")
    a = ap.parse_args(argv)
    t0 = time.time()
    fm_path = a.anatomy / "face_model.npz"
    data = load_data(a.anatomy, fm_path)
    mf = json.loads((a.bundle / "manifest.json").read_text())["models"]
    fit = _session(a.face_fit or a.bundle / mf["face_fit"]["file"])
    reg, dec = _session(a.bundle / mf["skull_regressor"]["file"]), _session(a.bundle / mf["skull_decoder"]["file"])
    takes_shape = "shape" in [i.name for i in dec.get_inputs()]
    with np.load(fm_path, allow_pickle=False) as z:
        mean, basis = z["mean"].astype(np.float64), z["shape_basis"].astype(np.float64)
    with np.load(a.anatomy / "population.npz", allow_pickle=False) as z:
        face_all = z["face_vertices"].astype(np.float64)
    names = [o.name for o in fit.get_outputs()]

    def run_fit(lms):
        out = [fit.run(None, {"landmarks": lms[i:i + 256]}) for i in range(0, len(lms), 256)]
        return {n: np.concatenate([o[j] for o in out]).astype(np.float64) for j, n in enumerate(names)}

    def skulls(shape, sex, jaw):
        c = reg.run(None, {"shape": shape.astype(np.float32), "sex": sex.reshape(-1, 1).astype(np.float32)})[0]
        out = []
        for i in range(0, len(c), 100):
            feeds = {"skull_coeffs": c[i:i + 100], "jaw": jaw[i:i + 100].astype(np.float32)}
            if takes_shape:
                feeds["shape"] = shape[i:i + 100].astype(np.float32)
            out.append(dec.run(None, feeds)[0].astype(np.float64))
        return np.concatenate(out)

    # The fit's own log-scale SD, on the validation split (never the test subjects).
    val = np.flatnonzero(data.split == 1)
    lv, _, cs_v = views_with_eye_scale(face_all[val], a.seed + 1)
    sd_fit = float(np.std(np.log(run_fit(lv)["scale"][:, 0] / cs_v)))

    test = np.flatnonzero(data.split == 2)
    if a.max_subjects:
        test = test[:a.max_subjects]
    n = len(test)
    lms, eye_s, cen_s = views_with_eye_scale(face_all[test], a.seed)
    res = run_fit(lms)
    s_fit = res["scale"][:, 0]
    true_skull = data.skull_vertices[test].astype(np.float64)
    true_face = face_all[test]
    sex = data.sex[test].astype(np.float64)
    rng = np.random.default_rng(1234)
    iris_mm = rng.normal(IRIS_MM, IRIS_SD_MM, n)
    unit = rng.standard_normal(n)  # one measurement error draw per subject, scaled per noise level

    conditions = {"without iris (today)": (res["shape"], s_fit)}
    for sig in NOISE_LEVELS:
        d_px = iris_mm * eye_s * (1.0 + sig * unit)
        s_new = combine_scale(s_fit, sd_fit, d_px, sig)
        conditions[f"iris, measurement SD {sig * 100:.0f} %"] = (rescale_identity(res["shape"], s_fit, s_new, mean, basis), s_new)
    s_exact = combine_scale(s_fit, sd_fit, iris_mm * eye_s, 0.0)
    conditions["iris, measurement SD 0 (iris size spread only)"] = (
        rescale_identity(res["shape"], s_fit, s_exact, mean, basis), s_exact)
    conditions["perfect scale (true px/mm of the face centroid)"] = (rescale_identity(res["shape"], s_fit, cen_s, mean, basis), cen_s)
    conditions["true shape coefficients (no face fit error)"] = (data.shape[test].astype(np.float64), None)

    rows = []
    for name, (shape, s_new) in conditions.items():
        pred = skulls(shape, sex, res["jaw"] if "true" not in name else np.zeros((n, 1)))
        face = mean[None] + np.einsum("sk,kvd->svd", shape, basis)
        row = {"condition": name}
        for mode in MODES:
            row[f"chamfer_{mode}"] = float(np.mean([chamfer(align(pred[i], true_skull[i], mode), true_skull[i])
                                                    for i in range(n)]))
            row[f"face_{mode}"] = float(np.mean([np.linalg.norm(align(face[i], true_face[i], mode) - true_face[i], axis=1).mean()
                                                 for i in range(n)]))
        if s_new is not None:
            row["scale_err_pct"] = float(100 * np.sqrt(np.mean(np.log(s_new / cen_s) ** 2)))
        rows.append(row)
        print(json.dumps(row), flush=True)
    def radius(x):  # RMS distance of the vertices to their centroid: the face's size
        return np.sqrt(((x - x.mean(1, keepdims=True)) ** 2).sum(-1).mean(1))
    fitted = mean[None] + np.einsum("sk,kvd->svd", res["shape"], basis)
    log_scale, log_size = np.log(s_fit / cen_s), np.log(radius(fitted) / radius(true_face))
    stats = {"population face size SD % (log RMS radius, all subjects)": 100 * np.std(np.log(radius(face_all))),
             "fit log-scale error SD % (test)": 100 * np.std(log_scale),
             "fit log-size error SD % (test)": 100 * np.std(log_size),
             "correlation of the two": np.corrcoef(log_scale, log_size)[0, 1],
             "fit log(scale x size) error SD % (what the image fixes)": 100 * np.std(log_scale + log_size),
             "px/mm at the eyes / at the face centroid, mean": np.mean(eye_s / cen_s),
             "px/mm at the eyes / at the face centroid, SD": np.std(eye_s / cen_s)}
    md = report(rows, n, sd_fit, a, time.time() - t0, stats) + (real_photos(a.iris_bundle) if a.iris_bundle else "")
    a.out.write_text(md)
    print(md)
    return 0


def real_photos(bundle: Path) -> str:
    """The fixture photos through a 478-point bundle: the iris-implied px/mm (diameter / 11.7 mm) of each
    eye against the face fit's scale. No ground truth: a consistency check of the two on real faces."""
    from cranio import Predictor

    p = Predictor.from_bundle(bundle)
    lines = ["", "## Real photos: iris vs the fit's scale", "",
             f"The fixture photos through `{repo_relative(bundle)}` (478-point attention mesh, `Face.iris`: radius = "
             "mean of the horizontal and vertical half-extents of MediaPipe's 4 iris edge points). No ground truth: "
             "how the iris-implied px/mm (diameter / 11.7 mm) compares with the fit's scale on real faces.", "",
             "| photo | inter-ocular px | iris diameter px (right, left) | fit scale px/mm | iris px/mm (right, left) | iris / fit |",
             "|---|---|---|---|---|---|"]
    for photo in sorted((REPO / "tests" / "fixtures" / "photos").glob("*.png")):
        for face in p.predict(str(photo)):
            if face.iris is None:
                continue
            d = 2.0 * face.iris[:, 2].astype(np.float64)
            s = float(face.face_params["scale"][0])
            iod = float(np.linalg.norm(face.landmarks[33, :2] - face.landmarks[263, :2]))
            lines.append(f"| {photo.name} | {iod:.1f} | {d[0]:.2f}, {d[1]:.2f} | {s:.3f} | "
                         f"{d[0] / IRIS_MM:.3f}, {d[1] / IRIS_MM:.3f} | {d[0] / IRIS_MM / s:.2f}, {d[1] / IRIS_MM / s:.2f} |")
    lines += ["", "At these sizes (3-8 px irises) one pixel is 13-30 % of the diameter, far beyond the simulated "
              "noise levels, and the two eyes of one face can disagree by that much; the iris-implied scale also "
              "sits below the fit's on both photos. Whether the fit or the iris is off on a real face cannot be "
              "told without ground truth; a real-photo evaluation with measured head sizes would be needed before "
              "the iris could be trusted as a correction.", ""]
    return "\n".join(lines) + "\n"


def report(rows, n, sd_fit, a, secs, stats) -> str:
    f = lambda v: f"{v:.3f}"  # noqa: E731
    lines = [
        "# Metric scale from the iris (issue #15 item 2)", "",
        f"Generated by `python benchmarks/iris_scale_eval.py` in {secs:.0f} s. Bundle: `{repo_relative(a.bundle)}`"
        f"{'' if a.face_fit is None else f', face_fit `{repo_relative(a.face_fit)}`'}; {n} held-out test subjects "
        "(split 2), one synthetic photo each (skull.views.synthetic_landmarks, seed "
        f"{a.seed}: the views of skull_eval.md's end-to-end rows), sex known. Skull: symmetric Chamfer (mm) to the "
        "subject's true skull; face: mean distance (mm) of the identity face (mean + shape basis x fitted shape) "
        "to the subject's true face, head frame. Columns: raw; after the best translation; after the best "
        "uniform scale + translation; after the best similarity (scale + rotation + translation); each least "
        "squares over the vertex correspondence.", "",
        f"Face fit's own scale error on the validation split: SD of log(fitted / true px per mm) = "
        f"{sd_fit * 100:.2f} %. Iris: true diameter ~ N({IRIS_MM}, {IRIS_SD_MM}) mm per subject "
        f"({IRIS_SD_MM / IRIS_MM * 100:.1f} %; the figure MediaPipe Iris uses for depth from one image: Google AI "
        "Blog, \"MediaPipe Iris: Real-time Iris Tracking & Depth Estimation\", Aug 2020, "
        "https://ai.googleblog.com/2020/08/mediapipe-iris-real-time-iris-tracking.html, which reports depth "
        "errors under 10 %), measured as true mm x true px/mm at the eyes x (1 + SD x z), z ~ N(0, 1) per "
        "subject. Measurement SDs: the iris spans roughly 10-100 px in these views (24-70 mm lenses at "
        "30-100 cm); 1-2 px of contour error per eye on a 20-40 px iris, averaged over both eyes, is 2-7 %, "
        "so 3 % and 5 % are the realistic rows, 1 % an optimistic and 10 % a poor landmarker.", "",
        "| condition | skull raw | skull translated | skull scale-aligned | skull similarity | face raw | face translated | face scale-aligned | face similarity | scale error RMS % |",
        "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['condition']} | " + " | ".join(f(r[f'chamfer_{m}']) for m in MODES) + " | "
                     + " | ".join(f(r[f'face_{m}']) for m in MODES) + " | "
                     + (f"{r['scale_err_pct']:.2f}" if "scale_err_pct" in r else "") + " |")
    lines += ["", "Size statistics:", "", "| quantity | value |", "|---|---|"]
    lines += [f"| {k} | {v:.3f} |" for k, v in stats.items()]
    by = {r["condition"]: r for r in rows}
    today, perfect = by["without iris (today)"], by["perfect scale (true px/mm of the face centroid)"]
    iris_rows = [r for r in rows if r["condition"].startswith("iris")]
    best_iris = min(r["chamfer_raw"] for r in iris_rows)
    var_f, var_i = sd_fit ** 2, (IRIS_SD_MM / IRIS_MM) ** 2
    size_mm = today["chamfer_raw"] - today["chamfer_scale"]
    lines += [
        "", "## Reading", "",
        f"- **How much of the error is size**: the best uniform scale + translation takes the end-to-end skull "
        f"Chamfer from {today['chamfer_raw']:.3f} to {today['chamfer_scale']:.3f} mm ({size_mm:.3f} mm, "
        f"{100 * size_mm / today['chamfer_raw']:.1f} %), of which translation alone is "
        f"{today['chamfer_raw'] - today['chamfer_translation']:.3f} mm; the best similarity reaches "
        f"{today['chamfer_similarity']:.3f}. So at most ~{100 * size_mm / today['chamfer_raw']:.0f} % of today's "
        f"error could be removed by getting the skull's size and position right; the rest is shape. From true "
        f"shape coefficients the chain gives {by['true shape coefficients (no face fit error)']['chamfer_raw']:.3f}.",
        f"- **What the scale can fix**: even the true px/mm of the face (perfect scale) lowers the skull Chamfer "
        f"by only {today['chamfer_raw'] - perfect['chamfer_raw']:.3f} mm ({today['chamfer_raw']:.3f} -> "
        f"{perfect['chamfer_raw']:.3f}) and the face error by {today['face_raw'] - perfect['face_raw']:.3f} mm. The "
        "face fit's scale is already good on this population (log-scale SD above) and its scale and size "
        "errors are only partly the image's size/distance ambiguity (correlation above, not -1): the product "
        "scale x size, which the image fixes, is itself off by about 1 %, so a perfect scale still leaves the "
        "size about as wrong as before.",
        f"- **What the iris buys**: nothing measurable here (best iris row {best_iris:.3f} mm vs "
        f"{today['chamfer_raw']:.3f}). The iris's own floor is the population spread of the iris, "
        f"{IRIS_SD_MM / IRIS_MM * 100:.1f} %, three times the fit's {sd_fit * 100:.2f} %, so its precision weight "
        f"is at most {var_f / (var_f + var_i) * 100:.0f} % even with a perfect measurement; it lowers the scale "
        "error a little (last column) but not the skull error. Also, the eyes sit behind the face centroid: "
        "px/mm at the eyes is ~1.7 % below the face's on average, with a pose-dependent spread of the same size "
        "(statistics above), which a real iris measurement would carry too.",
        "- **Not shipped**: the brief's condition for the graph input (a real gain) is not met on this "
        "population, so face_fit.onnx keeps its one input. Caveats, not measured here: the synthetic "
        "population's face-size spread is small (above); on real faces both that spread and the fit's own "
        "scale error may be larger, and the iris would then weigh more. The per-vertex skull SD needs no change "
        "for the iris.", ""]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    raise SystemExit(main())
