"""The multi-view measurement shared by benchmarks/multiview_eval.py and the bundle build (person_model.measure).

Each subject gets NV synthetic photos (skull.views.synthetic_views: random yaw ±45°, pitch ±30°, roll ±45°,
phone camera 24-70 mm-equivalent at 30-100 cm, 1000 x 1333 px, 1 % IOD landmark noise), each with its own
random expression (the face model's one-sided actions, each active with probability 0.35, as face_fit's
training data; no jaw opening, since the truth skull has its mouth closed), through the bundle's face_fit.
``write_model`` fits the runtime's error model (sdk/cranio/person.py) on the validation split (split 1) and
writes sdk/cranio/person_data/<face_fit sha256[:16]>.npz.
"""
from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np

NV = 5  # views per subject
YAW_EDGES = np.array([15.0, 30.0])  # |yaw| bins of the per-view covariance (deg)
D2_QUANTILE = 0.995  # the threshold keeps this share of genuine (same-subject) views on split 1
IMAGE_SIZE = (1000, 1333)  # skull.views.synthetic_views' frame (w, h)


def make_views(ch, idx, seed):
    """face_fit outputs of NV synthetic photos per subject: dict of [S, NV, ...] plus abs yaw [S, NV], the
    landmarks [S, NV, 468, 3] and the true focal length (px) [S, NV] (for the known-focal rows only)."""
    from cranio.face import Pose
    from cranio_export.skull.views import synthetic_views

    with np.load(ch.anatomy / "population.npz", allow_pickle=False) as z:
        faces = z["face_vertices"][idx].astype(np.float64)
    with np.load(ch.face_model, allow_pickle=False) as z:
        eb = z["expression_basis"].astype(np.float64)
    names = [o.name for o in ch.fit.get_outputs()]
    per, lm, foc = [], [], []
    for v in range(NV):
        rng = np.random.default_rng([seed, v])
        e = np.where(rng.uniform(size=(len(idx), len(eb))) < 0.35, rng.uniform(size=(len(idx), len(eb))), 0.0)
        out = list(synthetic_views(faces + np.einsum("se,evd->svd", e, eb), rng))
        lms = np.stack([o[0] for o in out]).astype(np.float32)  # = synthetic_landmarks (same draws)
        per.append(dict(zip(names, ch.fit.run(None, {"landmarks": lms}))))
        lm.append(lms)
        foc.append([o[2] for o in out])
    out = {n: np.stack([p[n] for p in per], 1) for n in names}
    out["landmarks"] = np.stack(lm, 1)
    out["focal_px"] = np.array(foc).T
    out["abs_yaw"] = np.array([[abs(Pose(r, np.zeros(3), 1.0).euler_degrees()["yaw"]) for r in rs]
                               for rs in out["rotation"]])
    return out


def landmarker_errors(lm, rng):
    """Landmarker-like errors on clean landmarks [468, 3] (levels of face_fit/synthetic.py, from
    vision_eval.md §3): z scaled by U(0.9, 1.05), Gaussian jitter log-uniform 0.4-3 % IOD per coordinate, and a
    smooth systematic field (4 Gaussian bumps of radius 0.6 IOD on random landmarks) of RMS U(0.5, 3.5) % IOD."""
    lm = np.array(lm, np.float64)
    iod = np.linalg.norm(lm[33, :2] - lm[263, :2])
    lm[:, 2] *= rng.uniform(0.9, 1.05)
    err = rng.normal(size=lm.shape) * np.exp(rng.uniform(np.log(0.004), np.log(0.03))) * iod
    cen = lm[rng.integers(0, len(lm), 4), :2]
    field = np.exp(-((lm[:, None, :2] - cen[None]) ** 2).sum(-1) / (2 * (0.6 * iod) ** 2)) @ rng.normal(size=(4, 3))
    field -= field.mean(0)
    field *= rng.uniform(0.005, 0.035) * iod / np.sqrt((field ** 2).sum(-1).mean() / 3)
    return lm + err + field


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


def joint(views, sel, model, face_model=None, known_focal=False, config=None, fused=False):
    """Combined shape, jaw and used mask per subject from the views ``sel`` (list of view indices), as
    predict_person: combine_shapes' rejection, then (``face_model`` given) cranio.joint_fit.joint_fit of the
    kept views, else the precision-weighted mean of their face_fit shapes."""
    from cranio.person import combine_shapes

    from cranio.joint_fit import JOINT, joint_distance, joint_fit

    s = len(views["shape"])
    names = ("shape", "expression", "jaw", "rotation", "translation", "scale")
    shape = np.empty((s, views["shape"].shape[2]))
    jaw = np.empty((s, 1))
    used = np.zeros((s, len(sel)), bool)
    for i in range(s):
        shp = views["shape"][i, sel].astype(np.float64)
        covs = np.stack([model.view_cov(y) for y in views["abs_yaw"][i, sel]])
        shape[i], used[i], _ = combine_shapes(shp, covs, model.d2_threshold)
        kept = [v for v, u in zip(sel, used[i]) if u]
        if face_model is None or len(kept) < JOINT["min_views"]:  # as predict_person
            jaw[i] = views["jaw"][i, kept].mean(0)
            continue
        r = joint_fit(face_model, [views["landmarks"][i, v] for v in kept],
                      [{n: views[n][i, v] for n in names} for v in kept], [IMAGE_SIZE] * len(kept),
                      [views["focal_px"][i, v] for v in kept] if known_focal else None, config,
                      (shape[i], model.cov_sys + np.mean([model.view_cov(y) for y in views["abs_yaw"][i, kept]], 0)
                       / len(kept)) if fused else None)
        if joint_distance(model, r.shape, shape[i], views["abs_yaw"][i, kept]) <= JOINT["max_d2"]:  # as predict_person
            shape[i], jaw[i] = r.shape, np.mean(r.jaw)
        else:
            jaw[i] = views["jaw"][i, kept].mean(0)
    return shape, jaw, used


def skulls(ch, shape, jaw):
    sex = np.full(len(shape), 0.5, np.float32)
    return ch.decode(ch.coeffs(shape.astype(np.float32), sex), jaw.astype(np.float32), shape.astype(np.float32))


def face_model_arrays(bundle_dir: Path) -> dict:
    from cranio import Predictor

    return Predictor.from_bundle(bundle_dir)._face_model("the joint multi-view fit")


def face_fit_sha(bundle_dir: Path) -> str:
    mf = json.loads((Path(bundle_dir) / "manifest.json").read_text())["models"]["face_fit"]
    return hashlib.sha256((Path(bundle_dir) / mf["file"]).read_bytes()).hexdigest()


def joint_ratio(ch, bundle_dir: Path, vv: dict, model, ref: np.ndarray, joint_subjects: int):
    """(``joint_fit_sd_ratio`` [NV+1, V], subjects used): per skull vertex, the RMS displacement (vs the
    true-shape skull ``ref``) of the joint fit with n views over that of ONE view's face_fit, on the first
    ``joint_subjects`` subjects of the views ``vv`` (skull_sd_fit_mm is face_fit's one-view spread). Per vertex
    because the joint fit's error is spread unlike face_fit's: one ratio for the whole skull left the teeth at
    79-84 % inside their 90 % interval and the vault at 91.5 % (300 test subjects, multiview.md)."""
    fm = face_model_arrays(bundle_dir)
    js = min(joint_subjects, len(ref))
    sub = {n: a[:js] for n, a in vv.items()}
    shp1, jaw1, _ = joint(sub, [0], model)
    msd_f1 = np.mean(np.sum((skulls(ch, shp1, jaw1) - ref[:js]) ** 2, -1), 0)  # [V]
    jratio = np.ones((NV + 1, ref.shape[1]))
    for n in range(2, NV + 1):  # one view: the joint fit is face_fit's (min_views 2), ratio 1
        shp, jaw, _ = joint(sub, list(range(n)), model, fm)
        jratio[n] = np.sqrt(np.mean(np.sum((skulls(ch, shp, jaw) - ref[:js]) ** 2, -1), 0) / msd_f1)
    return jratio, js


def add_joint_ratio(ch, bundle_dir: Path, joint_subjects=300, log=print) -> Path:
    """Measure ``joint_fit_sd_ratio`` for the bundle's SHIPPED error model (its covariances, threshold and
    ratios kept as they are: re-fitting them moves their last digits with the machine's BLAS) on the same
    validation photos as write_model, and add it to sdk/cranio/person_data/<sha16>.npz."""
    from cranio.bundle import Bundle
    from cranio.person import DATA_DIR, PersonModel

    d = ch.data
    path = DATA_DIR / f"{face_fit_sha(bundle_dir)[:16]}.npz"
    with np.load(path, allow_pickle=False) as z:
        keep = {k: z[k] for k in z.files if k not in ("joint_fit_sd_ratio", "joint_subjects")}
    model = PersonModel.for_bundle(Bundle.load(bundle_dir))
    val = np.flatnonzero(d.split == 1)
    vv = make_views(ch, val, seed=11)
    ref = skulls(ch, d.shape[val].astype(np.float64), np.zeros((len(val), 1)))
    jratio, js = joint_ratio(ch, bundle_dir, vv, model, ref, joint_subjects)
    np.savez(path, **keep, joint_fit_sd_ratio=jratio.astype(np.float32), joint_subjects=np.int32(js))
    log(f"[multiview] added the joint fit's per-vertex sd ratio (RMS over vertices {np.round(np.sqrt(np.mean(jratio[1:] ** 2, 1)), 3)}, "
        f"{js} subjects) to {path}")
    return path


def write_model(ch, bundle_dir: Path, max_subjects=None, joint_subjects=300, log=print) -> Path:
    """Fit the error model on the validation split and write sdk/cranio/person_data/<sha16>.npz.

    ``joint_fit_sd_ratio`` [NV+1, V]: :func:`joint_ratio` on the first ``joint_subjects`` validation subjects.
    The threshold written is the synthetic one; real photos need more (benchmarks/person_real_views.py
    --write-threshold raises it, run it after this and before building the bundle)."""
    from cranio.person import DATA_DIR, MODEL_VERSION, PersonModel, combine_shapes

    d = ch.data
    k = d.shape.shape[1]
    sha = face_fit_sha(bundle_dir)
    path = DATA_DIR / f"{sha[:16]}.npz"
    val = np.flatnonzero(d.split == 1)[:max_subjects]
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
    jratio, js = joint_ratio(ch, bundle_dir, vv, model, ref, joint_subjects)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(path, version=np.int32(MODEL_VERSION), cov_ind=cov_ind.astype(np.float32),
             yaw_edges=YAW_EDGES.astype(np.float32), cov_sys=cov_sys.astype(np.float32),
             d2_threshold=np.float64(thr), d2_quantile=np.float64(D2_QUANTILE),
             fit_sd_ratio=ratio.astype(np.float32), joint_fit_sd_ratio=jratio.astype(np.float32),
             joint_subjects=np.int32(js), face_fit_sha256=np.str_(sha))
    log(f"[multiview] wrote {path}: shared share {np.trace(cov_sys) / np.trace(cov_tot):.3f}, "
        f"sd ratio {np.round(ratio[1:], 3)}, joint (RMS over vertices) {np.round(np.sqrt(np.mean(jratio[1:] ** 2, 1)), 3)} "
        f"({js} subjects)")
    return path
