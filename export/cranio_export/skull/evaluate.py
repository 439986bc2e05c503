"""Held-out evaluation of the skull prediction: predicted vs mean vs template vs ridge vs PLS.

Symmetric Chamfer and point-to-surface distances (mm) against each test subject's true synthetic
skull (not its PCA projection), overall and per region (metrics.py), mean ± SD over subjects.
The "predicted" rows run the exported ONNX models of the bundle (skull_regressor, skull_decoder), so
the table measures what ships. Two routes:

* from true face parameters: the subject's identity coefficients (face model projection) → skull;
* end to end: the subject's face (population face_vertices) projected with a random weak-perspective
  pose and landmark noise → face_fit.onnx → skull_regressor.onnx → skull_decoder.onnx (with the
  fitted jaw), i.e. everything after the landmarker.

Also the skin–skull penetration check on the decoded outputs: decoded skull vs the face model's face
(cranio_export.anatomy.face_model) of the same (true or fitted) parameters, after the decoder's skin clearance and, for reference,
before it (the same coefficients decoded without it).
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from ..anatomy.face_model import FaceModel
from ..bundle_writer import _session
from .decoder import decode_numpy
from .metrics import REGION_NAMES, SkullMetrics, region_labels, skin_penetration
from .train import load_baselines, load_data
from .views import synthetic_landmarks

COLUMNS = ("overall",) + REGION_NAMES


def _summary(per_subject: list[dict]) -> dict:
    out = {}
    for col in COLUMNS:
        for m in ("chamfer", "p2s"):
            v = np.array([s[col][m] for s in per_subject])
            out[f"{col}.{m}"] = (float(v.mean()), float(v.std(ddof=1)) if len(v) > 1 else 0.0)
    return out


def evaluate(anatomy: Path, face_model: Path, skull_dir: Path, bundle: Path, face_fit: Path | None = None,
             max_subjects: int | None = None, seed: int = 0, p2s_stride: int = 3, log=print) -> dict:
    data = load_data(anatomy, face_model)
    tpl = data.template
    reg = region_labels(tpl["vertices"], tpl["parts"], tpl["landmark_names"], tpl["landmark_ids"])
    metrics = SkullMetrics(tpl["faces"], reg, p2s_stride=p2s_stride)
    test = np.flatnonzero(data.split == 2)
    if max_subjects:
        test = test[:max_subjects]
    shape, sex = data.shape[test].astype(np.float32), data.sex[test].astype(np.float32)
    true = data.skull_vertices[test].astype(np.float64)
    mf = json.loads((bundle / "manifest.json").read_text())["models"]
    reg_s, dec_s = _session(bundle / mf["skull_regressor"]["file"]), _session(bundle / mf["skull_decoder"]["file"])
    zeros_jaw = np.zeros((len(test), 1), np.float32)
    takes_shape = "shape" in [i.name for i in dec_s.get_inputs()]

    def decode(c, jaw, shp):
        feeds = {"skull_coeffs": c, "jaw": jaw, **({"shape": shp} if takes_shape else {})}
        return dec_s.run(None, feeds)[0].astype(np.float64)

    def unclear(c, jaw):  # the same coefficients without the skin clearance (float64 reference)
        p = data.pca
        return decode_numpy(p["mean"], p["components"], p["sd"], tpl["parts"], data.hinge, c, jaw)

    def run_chain(shp, sx, jaw):
        c = reg_s.run(None, {"shape": shp, "sex": sx.reshape(-1, 1)})[0]
        return decode(c, jaw, shp), c

    preds = {}
    preds["predicted (MLP)"], coeff_mlp = run_chain(shape, sex, zeros_jaw)
    preds["predicted, sex unknown"], _ = run_chain(shape, np.full_like(sex, 0.5), zeros_jaw)
    lin = load_baselines(skull_dir / "baselines.npz")
    for name in ("ridge", "pls"):
        c = lin[name](shape.astype(np.float64), sex.astype(np.float64)).astype(np.float32)
        # Decoded by the same shipped decoder, so only the coefficients differ between rows.
        preds[name.upper() if name == "pls" else "ridge"] = decode(c, zeros_jaw, shape)
    # The mean skull as it is, not cleared against each subject's face (it uses no face information).
    preds["mean skull"] = np.broadcast_to(data.pca["mean"].astype(np.float64), true.shape)
    preds["template skull"] = np.broadcast_to(tpl["vertices"].astype(np.float64), true.shape)

    # Penetration on decoded outputs (true parameters): skull vs the face model's face (shape, 0, 0).
    pen = {}
    fm = FaceModel.from_npz(face_model).eval()

    def fdec(sh, ex, jaw):
        with torch.no_grad():
            return fm(*(torch.from_numpy(np.asarray(a, np.float32)) for a in (sh, ex, jaw))).numpy()

    faces_true = fdec(shape, np.zeros((len(test), fm.num_expression)), zeros_jaw)
    with np.load(face_model, allow_pickle=False) as z:
        ff_faces = z["faces"].astype(np.int64)
    pen["from true parameters"] = _penetration(preds["predicted (MLP)"], faces_true, ff_faces)
    pen["from true parameters, before skin clearance"] = _penetration(unclear(coeff_mlp, zeros_jaw), faces_true,
                                                                      ff_faces)
    with np.load(anatomy / "population.npz", allow_pickle=False) as z:
        pen["ground truth pair (reference)"] = _penetration(true, z["face_vertices"][test], ff_faces)

    if face_fit is not None and face_fit.is_file():
        with np.load(anatomy / "population.npz", allow_pickle=False) as z:
            faces = z["face_vertices"][test].astype(np.float64)
        lms = synthetic_landmarks(faces, np.random.default_rng(seed))
        fit = _session(face_fit)
        names = [o.name for o in fit.get_outputs()]
        res = dict(zip(names, fit.run(None, {"landmarks": lms})))
        preds["end to end (landmarks → face_fit → MLP)"], coeff_e2e = run_chain(res["shape"], sex, res["jaw"])
        preds["end to end, sex unknown"], _ = run_chain(res["shape"], np.full_like(sex, 0.5), res["jaw"])
        for name in ("ridge", "pls"):  # the linear baselines on the same fitted shapes
            c = lin[name](res["shape"].astype(np.float64), sex.astype(np.float64)).astype(np.float32)
            preds[f"end to end → {name.upper() if name == 'pls' else name}"] = decode(c, res["jaw"], res["shape"])
        log(f"face_fit on synthetic landmarks: shape coeff RMS error {np.sqrt(np.mean((res['shape'] - shape) ** 2)):.3f}, "
            f"jaw mean |.| {np.abs(res['jaw']).mean():.4f} rad")
        e2e = preds["end to end (landmarks → face_fit → MLP)"]
        # The decoder clears against the fitted identity face (neutral expression, fitted jaw);
        # the fitted expression moves lips and cheeks too, so that face is checked as well.
        neutral = fdec(res["shape"], np.zeros_like(res["expression"]), res["jaw"])
        faces_fit = fdec(res["shape"], res["expression"], res["jaw"])
        pen["end to end"] = _penetration(e2e, neutral, ff_faces)
        pen["end to end, before skin clearance"] = _penetration(unclear(coeff_e2e, res["jaw"]), neutral, ff_faces)
        pen["end to end, face with the fitted expression"] = _penetration(e2e, faces_fit, ff_faces)

    rows = {}
    for name, p in preds.items():
        per = [metrics.evaluate(p[i], true[i]) for i in range(len(test))]
        rows[name] = {"summary": _summary(per), "overall_chamfer": [s["overall"]["chamfer"] for s in per]}
        log(f"{name}: chamfer {rows[name]['summary']['overall.chamfer'][0]:.3f} mm, "
            f"p2s {rows[name]['summary']['overall.p2s'][0]:.3f} mm")
    return {"rows": rows, "penetration": pen, "n_test": int(len(test)), "p2s_stride": p2s_stride, "num_vertices": int(true.shape[1]),
            "region_vertices": {n: int((reg == i).sum()) for i, n in enumerate(REGION_NAMES)},
            "coeff_rms_mlp": float(np.sqrt(np.mean((coeff_mlp - data.coeffs[test]) ** 2)))}


def _penetration(skulls, faces, face_faces) -> dict:
    per = [skin_penetration(s, f, face_faces) for s, f in zip(skulls, faces)]
    judged = sum(p["judged"] for p in per)
    pen = sum(p["penetrating"] for p in per)
    return {"subjects": len(per), "subjects_with_penetration": int(sum(p["penetrating"] > 0 for p in per)),
            "vertex_rate": pen / max(judged, 1), "judged_vertices_per_subject": judged / max(len(per), 1),
            "max_depth_mm": max((p["max_depth"] for p in per), default=0.0)}


def _margins(rows: dict, ref: str, others) -> list[str]:
    """Table rows: how much closer `ref` is to the truth than each other method (overall)."""
    lines = ["| vs | Chamfer Δ mm (%) | point-to-surface Δ mm (%) | subjects where MLP better (Chamfer) |",
             "|---|---|---|---|"]
    r = rows[ref]["summary"]
    r_ch = np.array(rows[ref]["overall_chamfer"])
    for other in others:
        if other not in rows:
            continue
        o = rows[other]["summary"]
        dc = o["overall.chamfer"][0] - r["overall.chamfer"][0]
        dp = o["overall.p2s"][0] - r["overall.p2s"][0]
        better = float(np.mean(r_ch < np.array(rows[other]["overall_chamfer"])))
        lines.append(f"| {other} | {dc:+.3f} ({100 * dc / o['overall.chamfer'][0]:+.1f}%) | "
                     f"{dp:+.3f} ({100 * dp / o['overall.p2s'][0]:+.1f}%) | {100 * better:.0f}% |")
    return lines


def to_markdown(result: dict) -> str:
    rows = result["rows"]
    lines = []
    for metric, title in (("chamfer", "Symmetric Chamfer distance (mm)"), ("p2s", "Point-to-surface distance (mm)")):
        lines += [f"### {title}, mean ± SD over {result['n_test']} held-out subjects", "",
                  "| method | " + " | ".join(COLUMNS) + " |", "|---" * (len(COLUMNS) + 1) + "|"]
        for name, r in rows.items():
            cells = [f"{r['summary'][f'{c}.{metric}'][0]:.3f} ± {r['summary'][f'{c}.{metric}'][1]:.3f}" for c in COLUMNS]
            lines.append(f"| {name} | " + " | ".join(cells) + " |")
        lines.append("")
    lines += ["### Margins of the predicted skull (overall, from true face parameters)", ""]
    lines += _margins(rows, "predicted (MLP)", ("mean skull", "template skull", "ridge", "PLS"))
    e2e = "end to end (landmarks → face_fit → MLP)"
    if e2e in rows:
        lines += ["", "### Margins end to end (synthetic landmarks → face_fit → regressor, same fitted shapes)", ""]
        lines += _margins(rows, e2e, ("end to end → ridge", "end to end → PLS", "mean skull"))
    lines += ["", "Positive Δ = the predicted skull is closer to the truth than the other method.", ""]
    if result["penetration"]:
        lines += ["### Skin–skull penetration (skull vertices outside the face surface)", "",
                  "| skull / face pair | subjects | subjects with penetration | vertex rate | judged vertices per subject | max depth mm |",
                  "|---|---|---|---|---|---|"]
        for name, p in result["penetration"].items():
            lines.append(f"| {name} | {p['subjects']} | {p['subjects_with_penetration']} | {p['vertex_rate']:.2e} | "
                         f"{p['judged_vertices_per_subject']:.0f} | {p['max_depth_mm']:.2f} |")
        lines.append("")
    return "\n".join(lines)
