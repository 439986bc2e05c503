"""Face-fit accuracy: closed form vs learned on held-out synthetic faces, and landmark residuals on
real photos. Prints markdown tables and records them in benchmarks/results/face_fit.md.

    python benchmarks/face_fit_eval.py [--checkpoints export/checkpoints] [--population build/anatomy/population.npz]
        [--face-model build/anatomy/face_model.npz] [--vision build/vision] [--n 1000]

Synthetic faces use test-split identities of the population when --population/--face-model are
given (the same split the trainer held out); otherwise identities are drawn from the shape prior.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

import torch

from recorded import REPO, repo_relative  # benchmarks/recorded.py (the script's own folder)

sys.path[:0] = [str(REPO / "export"), str(REPO / "sdk")]

from cranio_export.face_fit import checkpoint  # noqa: E402
from cranio_export.face_fit.evaluate import errors, residual_px, summarise  # noqa: E402
from cranio_export.face_fit.face_model_arrays import FaceDecoder, inter_ocular_px  # noqa: E402
from cranio_export.face_fit.synthetic import SyntheticConfig, SyntheticFaces  # noqa: E402
from cranio_export.face_fit.train import load_inputs, run_fit  # noqa: E402

BASE = SyntheticConfig()
CONDITIONS = [
    ("all (training mix)", BASE),
    ("jitter 0.5% IOD, no systematic", replace(BASE, noise_iod=(0.005, 0.005), systematic_iod=(0.0, 0.0),
                                               p_occluder=0.0, p_drop=0.0)),
    ("jitter 1.8% + systematic 2.3% IOD", replace(BASE, noise_iod=(0.018, 0.018), systematic_iod=(0.023, 0.023),
                                                  p_occluder=0.0, p_drop=0.0)),
    ("jitter 3% + systematic 3.5% IOD", replace(BASE, noise_iod=(0.03, 0.03), systematic_iod=(0.035, 0.035),
                                                p_occluder=0.0, p_drop=0.0)),
    ("frontal |yaw|<=10, |pitch|,|roll|<=10", replace(BASE, yaw_deg=10, pitch_deg=10, roll_deg=10)),
    ("|yaw| 30-45 deg", replace(BASE, yaw_min_deg=30.0)),
    ("near: 25-40 cm", replace(BASE, distance_mm=(250.0, 400.0))),
    ("far: 1-1.5 m", replace(BASE, distance_mm=(1000.0, 1500.0))),
    ("occluder on every face", replace(BASE, p_occluder=1.0)),
    ("5-20% points dropped (NaN)", replace(BASE, p_drop=1.0, drop_fraction=(0.05, 0.2))),
]
COLUMNS = [("shape_rmse", "shape coef RMSE (SD)", 1.0, "{:.3f}"), ("vertex_mm", "face vertex mm", 1.0, "{:.2f}"),
           ("neutral_vertex_mm", "identity vertex mm", 1.0, "{:.2f}"), ("jaw_deg", "jaw deg", 1.0, "{:.2f}"),
           ("rotation_deg", "rotation deg", 1.0, "{:.2f}"), ("scale_rel", "scale err %", 100.0, "{:.2f}"),
           ("residual_iod", "landmark residual % IOD", 100.0, "{:.2f}")]


def synthetic_tables(ck, identities, n, seed):
    dec = FaceDecoder(ck.arrays)
    rows = []
    for i, (name, cfg) in enumerate(CONDITIONS):
        syn = SyntheticFaces(dec, replace(cfg, p_pool=1.0) if identities is not None else cfg,
                             identities, ck.normals)
        b = syn.sample(n, torch.Generator().manual_seed(seed + i))
        for method, fitter in (("closed form", ck.closed_form), ("learned", ck.learned)):
            t0 = time.time()
            out = run_fit(fitter, b["landmarks"])
            ms = (time.time() - t0) / n * 1e3
            rows.append((name, method, summarise(errors(dec, out, b)), ms))
    return rows


def real_photo_rows(ck, vision: Path, photos: list[Path]):
    from cranio_export.nets.onnx_pipeline import OnnxFacePipeline
    import cv2

    dec = FaceDecoder(ck.arrays)
    pipe = OnnxFacePipeline(vision)
    rows = []
    for path in photos:
        img = cv2.cvtColor(cv2.imread(str(path), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
        d = pipe(img)
        if len(d["landmarks"]) == 0:
            rows.append((path.name, None, None, None, None))
            continue
        lm = torch.as_tensor(d["landmarks"][:1])
        iod = float(inter_ocular_px(lm)[0])
        for method, fitter in (("closed form", ck.closed_form), ("learned", ck.learned)):
            out = run_fit(fitter, lm)
            r = float(residual_px(dec, out, lm)[0])
            rows.append((path.name, method, iod, r, r / iod))
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoints", type=Path, default=checkpoint.CHECKPOINT_DIR)
    ap.add_argument("--face-model", type=Path, default=REPO / "build" / "anatomy" / "face_model.npz")
    ap.add_argument("--population", type=Path, default=REPO / "build" / "anatomy" / "population.npz")
    ap.add_argument("--vision", type=Path, default=REPO / "build" / "vision")
    ap.add_argument("--photos", type=Path, nargs="*",
                    default=sorted((REPO / "tests" / "fixtures" / "photos").glob("*.png")))
    ap.add_argument("--n", type=int, default=500, help="synthetic faces per condition")
    ap.add_argument("--seed", type=int, default=7000)
    ap.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results" / "face_fit.md")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    ck = checkpoint.load(args.checkpoints)
    identities, id_note = None, "identities drawn from the shape prior N(0, I) (no population given)"
    if args.face_model.is_file() and args.population.is_file():
        _, _, splits = load_inputs(args.face_model, args.population)
        identities = splits["test"]
        id_note = f"{len(identities)} test-split identities of {args.population.name} (never seen in training)"
    ev_path = args.checkpoints / "face_fit_eval.json"
    ev = json.loads(ev_path.read_text()) if ev_path.is_file() else {}

    lines = ["# Face fit: closed form vs learned", "",
             f"Default exported to face_fit.onnx: **{ev.get('method', '?')}** — {ev.get('selection', '')}", "",
             f"Face model the checkpoint was trained on: {repo_relative(ev.get('face_model', '?'))} "
             f"(K={ev.get('regressor_config', {}).get('num_shape', '?')}, "
             f"E={ev.get('regressor_config', {}).get('num_expression', '?')}; population "
             f"{repo_relative(ev.get('population', '?'))}).", "",
             f"Held-out synthetic set: {args.n} faces per condition, {id_note}; true perspective phone "
             "cameras (22-80 mm equivalent, 25-150 cm), yaw ±45°, pitch ±30°, roll ±45°; landmark errors "
             "from the landmarker's measured jitter (benchmarks/results/vision_eval.md §3). Errors are "
             "means over faces. *face vertex*: mean distance of the 468 fitted vs true face vertices with "
             "pose removed (shape + expression + jaw, head frame); *identity vertex*: the same with "
             "expression and jaw zeroed (what the skull regressor sees); *residual*: image-plane distance "
             "between landmarks and the fitted model, % of the inter-ocular distance (outer eye corners).", "",
             "| condition | method | " + " | ".join(c[1] for c in COLUMNS) + " | ms/face (torch, 1 thread) |",
             "|---|---|" + "---|" * (len(COLUMNS) + 1)]
    for name, method, s, ms in synthetic_tables(ck, identities, args.n, args.seed):
        lines.append(f"| {name} | {method} | " + " | ".join(f.format(s[k] * m) for k, _, m, f in COLUMNS)
                     + f" | {ms:.1f} |")
    lines += ["", "## Real photos (detector.onnx → landmarker.onnx → fit)", ""]
    if (args.vision / "landmarker.onnx").is_file() and args.photos:
        lines += ["Residual = mean image-plane distance between the 468 landmarks and the fitted model "
                  "reprojected (no ground truth exists for these photos; a residual far above the "
                  "landmarker's own jitter would mean the model or the fit cannot explain real faces).", "",
                  "| photo | method | IOD px | residual px | residual % IOD |", "|---|---|---|---|---|"]
        for name, method, iod, r, frac in real_photo_rows(ck, args.vision, args.photos):
            if method is None:
                lines.append(f"| {name} | (no face detected) | | | |")
            else:
                lines.append(f"| {name} | {method} | {iod:.1f} | {r:.2f} | {100 * frac:.2f} |")
    else:
        lines.append(f"(skipped: no {args.vision / 'landmarker.onnx'} or no photos)")
    lines += ["", "## How the numbers come about", "",
              "- **Closed form** (`closed_form.py`): weak-perspective similarity Procrustes to initialise, then "
              f"{ck.closed_form.cfg.rounds} joint Gauss-Newton rounds on pose + (shape, expression, jaw) with Gaussian "
              "priors (MAP; pose eliminated by a Schur complement), Cauchy-reweighted landmarks, NaN = dropped; "
              f"prior strength tuned on val identities: `{json.dumps(ev.get('closed_form_config', {}))}`. "
              "Fixed iteration counts (CG, Newton polar), so it exports to plain ONNX.",
              "- **Learned** (`regressor.py`): in-graph robust Procrustes alignment to the mean face (float64), "
              "then an MLP on the aligned deviation (mm), validity mask, alignment rotation and the ridge "
              f"projection on the face basis; config `{json.dumps(ev.get('regressor_config', {}))}`, trained on "
              f"{ev.get('samples', '?')} synthetic samples generated on the fly from train-split identities "
              "(half) and prior draws (half).",
              "- **Landmark noise model**: from benchmarks/results/vision_eval.md §3 (jitter 0.47-3.1 % IOD per "
              "coordinate measured on the fixture photos, z similar, systematic ≈2.3 % IOD); per face the jitter "
              "is drawn log-uniformly in 0.4-3 % IOD, a smooth systematic field of 0.5-3.5 % IOD RMS is added, "
              "self-occluded points get 2× jitter, 20 % of faces get an occluder (8 % IOD gross errors in a disc), "
              "5 % get 2-20 % of points dropped (NaN). z / x scale ratio 0.9-1.05 (0.93-1.0 measured on the "
              "fixture photos by fitting).",
              ("- **Why the closed form loses**" if ev.get("method") == "learned" else
               "- **Where the closed form is limited**") + ": probable cause, not isolated: a weak-perspective model cannot represent the perspective "
              "foreshortening of a phone camera at 25-150 cm (the face's depth is 10-40 % of the distance), so "
              "it explains that distortion with shape and expression; the learned fit has seen the camera "
              "statistics and undoes it. The flip side shows in the landmark residual: the learned fit returns "
              "the (closer to) true parameters, whose weak-perspective reprojection cannot match a perspective "
              "image as tightly as the residual-minimising closed form does, so its residual is higher on "
              "synthetic and real photos alike. The residual measures fit consistency, not accuracy.",
              "- **What is not observable**: under weak perspective the overall face size and the camera scale "
              "are confounded; both fits resolve the size component of the shape basis only through the prior "
              "and (learned) perspective cues. How much that costs, and what an iris measurement would buy, is "
              "measured in benchmarks/results/iris_scale.md.",
              "- **Export graph** (#13): the Newton polar steps of the in-graph alignments are one ONNX Loop each and "
              "cross products, cofactors and the quaternion conversion are index Gathers: 312 nodes instead of "
              "2,040, outputs bitwise those of the unrolled export (benchmarks/results/speed.md).",
              f"- torch ↔ ONNX parity of the exported default (max |Δ| / max(1, max |output|)): "
              f"`{json.dumps(ev.get('parity', {}))}`."]
    text = "\n".join(lines) + "\n"
    print(text)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
