"""One skull from several photos of one person (issue #15 item 3): the joint identity estimate.

Each view goes through the single-photo chain up to face_fit (best face per image); the per-view
identity shapes are then combined into ONE shape:

* per-view error model: the shape error of face_fit on one synthetic photo (fitted minus true shape
  coefficients) splits into a part SHARED by all photos of one subject (``cov_sys``: the cross-view
  covariance) and an independent per-view part (``cov_ind``, by |yaw| bin). On the synthetic
  population about 99 % of the error is shared (benchmarks/results/multiview.md): face_fit's shape error
  is mostly a per-subject bias, so averaging views removes little of it.
  Both are measured on the validation split by ``benchmarks/multiview_eval.py --write-model`` into
  ``cranio/person_data/<face_fit sha256[:16]>.npz``; build_bundle copies the one of the bundle's face_fit
  into the bundle (``person_*`` arrays, manifest ``person_model``), which is what both runtimes read;
  for older bundles without them Python falls back to the npz keyed by the bundle's face_fit bytes;
* consistency: a view is rejected when its shape is far from the mean of the other kept views:
  squared Mahalanobis distance under ``cov_ind_i + mean(cov_ind_others) / (n-1)`` (the shared part
  cancels in the difference) above ``d2_threshold`` (the 99.5th percentile of that distance for genuine
  views of validation subjects, stored with the model); the worst
  view goes first, then the test is repeated. With two views that disagree, the first image is kept;
* combination: with each view's landmarks and image size, :func:`joint_fit`: one identity shape fitted
  jointly to the landmarks of all kept views in full perspective (per-view pose, focal length, expression
  and jaw), started from the views' face_fit outputs; what one photo cannot say about depth, the
  perspective and the other views' angles do (benchmarks/results/multiview_proxy.md: 0.721 of the mean
  skull's Chamfer with 3 views against 0.891 for the mean on photos with independent landmark noise, 0.883
  vs 0.906 under landmarker-like errors). Its shape is kept only when it stays within face_fit's error model
  (``joint_distance`` <= JOINT['max_d2']); on the real test photos it does not, so there the mean is kept.
  Without landmarks or image sizes (Predictor.predict_person does not pass them yet: opt-in), or with one
  view: the precision-weighted mean of the kept face_fit shapes (weights cov_ind⁻¹);
* uncertainty: the face-fit part of the skull SD is scaled by the measured ratio ``fit_sd_ratio[n]``
  (RMS skull displacement from n views / from one view, validation split; the joint fit's own ratio
  ``joint_fit_sd_ratio`` when the model has it, else the mean's, which over-covers); the regressor part stays.
"""
from __future__ import annotations

import dataclasses
import io
import math
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence

import numpy as np

from .bundle import Bundle
from .errors import CranioError
from .face import Face, Pose, rotation_matrix, sd_summary
from .mesh import Mesh

DATA_DIR = Path(__file__).resolve().parent / "person_data"
MODEL_VERSION = 1
#: the bundle arrays of the model (float32; manifest ``person_model`` holds version and threshold)
PERSON_ARRAYS = ("person_cov_ind", "person_yaw_edges", "person_cov_sys", "person_fit_sd_ratio")
#: optional (bundles since the joint fit): the joint fit's sd_fit ratio [N+1]
JOINT_ARRAY = "person_joint_fit_sd_ratio"


class NoUsableView(CranioError, ValueError):
    """predict_person found no face in any of its images (the CLI exits as for no face)."""


@dataclasses.dataclass
class PersonModel:
    cov_ind: np.ndarray  # float64 [B, K, K]: independent per-view shape error covariance, by |yaw| bin
    yaw_edges: np.ndarray  # float64 [B-1]: |yaw| bin edges (deg)
    cov_sys: np.ndarray  # float64 [K, K]: the part shared by all views of one subject
    d2_threshold: float  # squared Mahalanobis distance above which a view is rejected
    d2_quantile: float  # the share of genuine validation views whose distance is below d2_threshold
    fit_sd_ratio: np.ndarray  # float64 [N+1]: sd_fit scale with n views (index n; [0] unused)
    joint_fit_sd_ratio: Optional[np.ndarray] = None  # the same for joint_fit (vs one view's face_fit); optional

    @classmethod
    def for_bundle(cls, bundle: Bundle) -> "PersonModel":
        entry = bundle.manifest.get("models", {}).get("face_fit")
        if entry is None:
            raise CranioError(f"{bundle.source}: predict_person needs a face_fit model, the bundle has none")
        if "person_model" in bundle.manifest:  # bundles built since #15: the model is in the bundle
            return cls.from_arrays(bundle)
        # older bundles: the model shipped with the runtime, keyed by the bundle's face_fit bytes
        sha = bundle.files[entry["file"]].sha256
        path = DATA_DIR / f"{sha[:16]}.npz"
        if not path.is_file():
            raise CranioError(f"{bundle.source}: no multi-view error model for this bundle's face_fit "
                              f"(sha256 {sha[:16]}…); build one with benchmarks/multiview_eval.py --write-model")
        with np.load(io.BytesIO(path.read_bytes()), allow_pickle=False) as z:
            if int(z["version"]) != MODEL_VERSION:
                raise CranioError(f"{path}: multi-view model version {int(z['version'])}, expected {MODEL_VERSION}")
            return cls(z["cov_ind"].astype(np.float64), z["yaw_edges"].astype(np.float64),
                       z["cov_sys"].astype(np.float64), float(z["d2_threshold"]), float(z["d2_quantile"]),
                       z["fit_sd_ratio"].astype(np.float64),
                       z["joint_fit_sd_ratio"].astype(np.float64) if "joint_fit_sd_ratio" in z.files else None)

    @classmethod
    def from_arrays(cls, bundle: Bundle) -> "PersonModel":
        """The manifest's ``person_model`` entry and its float32 arrays (export/cranio_export/person_model.py)."""
        e = bundle.manifest["person_model"]
        where = f"{bundle.source}: manifest.json person_model"
        if not isinstance(e, dict) or e.get("version") != MODEL_VERSION:
            raise CranioError(f"{where}: version {e.get('version') if isinstance(e, dict) else e!r}, "
                              f"expected {MODEL_VERSION}")
        missing = [k for k in PERSON_ARRAYS if k not in bundle.arrays]
        if missing:
            raise CranioError(f"{where}: arrays {missing} missing")
        a = {k: bundle.arrays[k].astype(np.float64) for k in PERSON_ARRAYS}
        k = bundle.manifest.get("num_shape")
        b = a["person_cov_ind"].shape[0] if a["person_cov_ind"].ndim == 3 else 0
        if (b < 1 or a["person_cov_ind"].shape != (b, k, k) or a["person_cov_sys"].shape != (k, k)
                or a["person_yaw_edges"].shape != (b - 1,) or a["person_fit_sd_ratio"].ndim != 1
                or len(a["person_fit_sd_ratio"]) < 2):
            raise CranioError(f"{where}: array shapes {[list(a[n].shape) for n in PERSON_ARRAYS]} do not fit "
                              f"num_shape {k} (cov_ind [B,K,K], yaw_edges [B-1], cov_sys [K,K], fit_sd_ratio [N+1])")
        thr, q = e.get("d2_threshold"), e.get("d2_quantile")
        if not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and v > 0
                   for v in (thr, q)):
            raise CranioError(f"{where}: d2_threshold / d2_quantile must be positive numbers, got {thr!r} / {q!r}")
        joint = bundle.arrays.get(JOINT_ARRAY)
        if joint is not None:
            joint = np.asarray(joint, np.float64)
            if joint.ndim != 1 or len(joint) < 2 or not np.all(np.isfinite(joint)) or np.any(joint[1:] <= 0):
                raise CranioError(f"{where}: {JOINT_ARRAY} must be positive finite numbers [N+1], "
                                  f"got shape {list(joint.shape)}")
        return cls(a["person_cov_ind"], a["person_yaw_edges"], a["person_cov_sys"], float(thr), float(q),
                   a["person_fit_sd_ratio"], joint)

    def view_cov(self, abs_yaw: float) -> np.ndarray:
        return self.cov_ind[int(np.searchsorted(self.yaw_edges, abs_yaw))]

    def joint_sd_ratio(self, n: int) -> float:
        """sd_fit scale of the joint fit with n views (``joint_fit_sd_ratio``, relative to ONE view's face_fit),
        measured for n <= len-1; beyond, the last. Bundles without it: the mean's ratio (conservative: the
        joint fit is measured to be at least as good, benchmarks/results/multiview.md)."""
        if self.joint_fit_sd_ratio is None:
            return self.sd_ratio(n)
        return float(self.joint_fit_sd_ratio[min(n, len(self.joint_fit_sd_ratio) - 1)])

    def sd_ratio(self, n: int) -> float:
        """Measured for n <= len-1; beyond, the shared part alone (the last ratio, conservatively)."""
        return float(self.fit_sd_ratio[min(n, len(self.fit_sd_ratio) - 1)])


def combine_shapes(shapes: np.ndarray, covs: np.ndarray, d2_threshold: float):
    """shapes [n, K], covs [n, K, K] -> (combined shape float64 [K], used bool [n], d2 [n]).

    d2[i]: squared Mahalanobis distance of view i from the precision-weighted mean of the other kept
    views (nan for a single view). Rejects the worst view while it exceeds the threshold and >= 2 stay;
    with two views left that disagree, the later one (index order) is rejected."""
    s = np.asarray(shapes, np.float64)
    c = np.asarray(covs, np.float64)
    n = len(s)
    prec = np.linalg.inv(c)
    used = np.ones(n, bool)
    d2 = np.full(n, np.nan)

    def wmean(mask):
        p = prec[mask].sum(0)
        return np.linalg.solve(p, np.einsum("nij,nj->i", prec[mask], s[mask])), np.linalg.inv(p)

    rejected_d2 = np.full(n, np.nan)  # a rejected view keeps its distance at the time it was rejected
    while used.sum() >= 2:
        idx = np.flatnonzero(used)
        d2[:] = np.nan
        for i in idx:
            others = used.copy()
            others[i] = False
            m, cm = wmean(others)
            d = s[i] - m
            d2[i] = float(d @ np.linalg.solve(c[i] + cm, d))
        worst = idx[np.argmax(d2[idx])]
        if d2[worst] <= d2_threshold:
            break
        if len(idx) == 2:
            worst = idx[1]  # two disagreeing views: nothing says which is right; keep the first image
        used[worst] = False
        rejected_d2[worst] = d2[worst]
    if used.sum() == 1:
        d2[:] = np.nan  # a lone kept view has no others to be compared with
    d2 = np.where(used, d2, rejected_d2)
    return wmean(used)[0], used, d2


# ----------------------------------------------------------------------------- joint multi-view fit

#: the joint fit's settings (benchmarks/results/multiview.md): priors, noise floor, robust scale, iterations
JOINT = {"focal_35mm": 35.0, "focal_log_sd": 0.5, "expression_sd": 0.5, "jaw_mean": 0.0, "jaw_sd": 0.2,
         "z_weight": 0.5, "z_scale_log_sd": 0.1, "data_weight": 0.1, "min_views": 2, "max_d2": 200.0, "noise_floor_iod": 0.003,
         "huber": 3.0, "iterations": 15, "damping_tries": 8}
FULL_FRAME_DIAGONAL_MM = 43.2666  # 35 mm film: the 35 mm-equivalent focal length's reference diagonal


def default_focal_px(width: float, height: float) -> float:
    """Focal length (px) of a JOINT['focal_35mm'] 35 mm-equivalent lens on a width x height photo."""
    return JOINT["focal_35mm"] / FULL_FRAME_DIAGONAL_MM * math.hypot(width, height)


@dataclasses.dataclass
class JointFit:
    """The joint fit's result: the shared identity ``shape`` [K] and per view (index order of the input)
    expression [n,E], jaw [n], head->camera rotation [n,3,3], scale [n] (px per mm at the face),
    translation [n,3] (px, relative to the principal point), focal length [n] (px), landmark noise [n] (px)
    and the number of iterations run."""
    shape: np.ndarray
    expression: np.ndarray
    jaw: np.ndarray
    rotation: np.ndarray
    scale: np.ndarray
    translation: np.ndarray
    focal_px: np.ndarray
    noise_px: np.ndarray
    iterations: int


def joint_fit(face_model: Dict[str, np.ndarray], landmarks: Sequence[np.ndarray], inits: Sequence[Dict[str, np.ndarray]],
              image_sizes: Sequence[Sequence[float]], focal_px: Optional[Sequence[Optional[float]]] = None,
              config: Optional[Dict[str, Any]] = None, shape_prior: Optional[Any] = None) -> JointFit:
    """One identity shape fitted jointly to the landmarks of several photos of one person, in full perspective.

    Model of view v: camera point C = s_v R_v V(shape, expr_v, jaw_v) + t_v (V the face model in mm, s_v px per
    mm, t_v px relative to the principal point = the image centre), observed landmark x = C_x / (1 + C_z / f_v),
    y = C_y / (1 + C_z / f_v), z = k_v C_z (the landmarker's depth, in the pixel scale at the face: exactly how
    a pinhole camera of focal f_v at depth f_v / s_v sees it; views.synthetic_views). Unknowns: the shared shape
    (prior N(0, I)), per view rotation, scale, translation, expression (prior N(0, expression_sd²)), jaw
    (N(jaw_mean, jaw_sd²)) and log focal length (N(log f_default or the given f, focal_log_sd²); a given focal
    length, e.g. from EXIF, only moves the prior's centre) and log z scale (the landmarker's depth scale relative
    to x, y, N(0, z_scale_log_sd²); a real landmarker's is 0.9-1.05). The data term is down-weighted by
    ``data_weight``: landmarker errors are smooth fields, not independent per point (face_fit/synthetic.py's
    model), so 468 points carry far less information than independent noise would; 0.1 was chosen on the
    proxy set under such errors (benchmarks/results/multiview.md). Levenberg-Marquardt on the whitened reprojection
    residuals (x, y weight 1, z ``z_weight``; per-view noise re-estimated from the residuals each iteration,
    floor noise_floor_iod x inter-ocular distance; Huber weights at ``huber`` noise), analytic Jacobian
    (numerical in jaw only), started from the views' face_fit outputs (their mean shape). NaN landmarks are
    dropped. Float64 throughout. predict_person runs it for ``min_views`` or more kept views (with one view
    it did not beat face_fit under landmarker-like errors)."""
    cfg = {**JOINT, **(config or {})}
    if shape_prior is None:
        pm, pp = None, None
    else:  # (mean [K], covariance [K,K]) instead of N(0, I)
        pm, pp = np.asarray(shape_prior[0], np.float64), np.linalg.inv(np.asarray(shape_prior[1], np.float64))
    dw = float(cfg["data_weight"])

    def shape_cost(x):
        return float(x @ x) if pm is None else float((x - pm) @ pp @ (x - pm))
    n = len(landmarks)
    mean = np.asarray(face_model["mean"], np.float64)
    sb = np.asarray(face_model["shape_basis"], np.float64)
    eb = np.asarray(face_model["expression_basis"], np.float64)
    jw = np.asarray(face_model["jaw_weights"], np.float64)
    hinge, axis = np.asarray(face_model["jaw_hinge"], np.float64)
    k, e, nvert = sb.shape[0], eb.shape[0], mean.shape[0]
    sbt = np.ascontiguousarray(sb.transpose(1, 2, 0))  # [V,3,K]
    ebt = np.ascontiguousarray(eb.transpose(1, 2, 0))
    nv = 10 + e  # per view: rotation 3, log scale 1, translation 3, expression E, jaw 1, log focal 1, log z scale 1
    npar = k + n * nv
    obs = np.empty((n, nvert, 3))
    u0 = np.empty(n)
    for v in range(n):
        lm = np.asarray(landmarks[v], np.float64)[:nvert]
        w, h = float(image_sizes[v][0]), float(image_sizes[v][1])
        obs[v] = lm - np.array([w / 2, h / 2, 0.0])
        f = None if focal_px is None else focal_px[v]
        u0[v] = math.log(float(f) if f is not None else default_focal_px(w, h))
    valid = np.all(np.isfinite(obs), -1)
    obs = np.where(valid[..., None], obs, 0.0)
    iod = np.array([math.hypot(*(obs[v, 33, :2] - obs[v, 263, :2])) if valid[v, 33] and valid[v, 263] else 0.0
                    for v in range(n)])
    iod = np.where(iod > 0, iod, 1.0)
    zw = np.array([1.0, 1.0, cfg["z_weight"]])

    shape = np.mean([np.asarray(i["shape"], np.float64).reshape(k) for i in inits], 0)
    rot = np.stack([rotation_matrix(np.asarray(i["rotation"], np.float64).reshape(3)) for i in inits])
    logs = np.array([math.log(float(np.ravel(i["scale"])[0])) for i in inits])
    trans = np.stack([np.asarray(i["translation"], np.float64).reshape(3) - np.array(
        [float(image_sizes[v][0]) / 2, float(image_sizes[v][1]) / 2, 0.0]) for v, i in enumerate(inits)])
    expr = np.stack([np.asarray(i["expression"], np.float64).reshape(e) for i in inits])
    jaw = np.array([float(np.ravel(i["jaw"])[0]) for i in inits])
    u = u0.copy()
    lz = np.zeros(n)  # log of the landmarker's z scale relative to x, y

    def jaw_affine(j):
        rj = rotation_matrix(axis * j)
        return np.eye(3)[None] + jw[:, None, None] * (rj - np.eye(3))[None], jw[:, None] * ((np.eye(3) - rj) @ hinge)[None]

    def forward(shape, rot, logs, trans, expr, jaw, u, lz, jac):
        preds, jacs = np.empty((n, nvert, 3)), []
        base = mean + np.tensordot(shape, sb, 1)
        for v in range(n):
            v0 = base + np.tensordot(expr[v], eb, 1)
            m, c = jaw_affine(jaw[v])
            vert = np.einsum("pij,pj->pi", m, v0) + c
            su = math.exp(logs[v]) * (vert @ rot[v].T)
            cam = su + trans[v]
            q = math.exp(-u[v])
            den = 1.0 + q * cam[:, 2]
            kap = math.exp(lz[v])
            preds[v] = np.stack([cam[:, 0] / den, cam[:, 1] / den, kap * cam[:, 2]], 1)
            if not jac:
                continue
            d = np.zeros((nvert, 3, 3))  # d pred / d cam
            d[:, 0, 0] = d[:, 1, 1] = 1.0 / den
            d[:, 0, 2] = -q * cam[:, 0] / den ** 2
            d[:, 1, 2] = -q * cam[:, 1] / den ** 2
            d[:, 2, 2] = kap
            a = np.matmul(d @ (math.exp(logs[v]) * rot[v]), m)  # d pred / d V0
            sk = np.zeros((nvert, 3, 3))  # d cam / d omega (rotation update exp(omega) R) = -[s R V]x
            sk[:, 0, 1], sk[:, 0, 2], sk[:, 1, 2] = su[:, 2], -su[:, 1], su[:, 0]
            sk[:, 1, 0], sk[:, 2, 0], sk[:, 2, 1] = -su[:, 2], su[:, 1], -su[:, 0]
            eps = 1e-4
            mp, cp = jaw_affine(jaw[v] + eps)
            mm, cm = jaw_affine(jaw[v] - eps)
            dvert = (np.einsum("pij,pj->pi", mp - mm, v0) + cp - cm) / (2 * eps)
            ju = np.zeros((nvert, 3, 1))
            ju[:, 0, 0] = q * cam[:, 0] * cam[:, 2] / den ** 2
            ju[:, 1, 0] = q * cam[:, 1] * cam[:, 2] / den ** 2
            jz = np.zeros((nvert, 3, 1))
            jz[:, 2, 0] = kap * cam[:, 2]
            jacs.append(np.concatenate([np.matmul(a, sbt), np.matmul(d, sk), np.matmul(d, su[..., None]), d,
                                        np.matmul(a, ebt), np.matmul(d, (dvert @ (math.exp(logs[v]) * rot[v]).T)[..., None]),
                                        ju, jz], 2).reshape(nvert * 3, k + nv))
        return preds, jacs

    def cost(pred, shape, expr, jaw, u, lz, wgt, sig):
        r = (obs - pred) * zw / sig[:, None, None]
        return float(dw * np.sum(wgt[..., None] * r * r) + shape_cost(shape) + np.sum((expr / cfg["expression_sd"]) ** 2)
                     + np.sum(((jaw - cfg["jaw_mean"]) / cfg["jaw_sd"]) ** 2)
                     + np.sum(((u - u0) / cfg["focal_log_sd"]) ** 2) + np.sum((lz / cfg["z_scale_log_sd"]) ** 2))

    lam = 1e-3
    it = 0
    for it in range(1, cfg["iterations"] + 1):
        pred, jacs = forward(shape, rot, logs, trans, expr, jaw, u, lz, True)
        r = (obs - pred) * zw
        sig = np.empty(n)
        for v in range(n):
            cnt = 3.0 * valid[v].sum()
            sig[v] = max(math.sqrt(float(np.sum(r[v][valid[v]] ** 2)) / max(cnt, 1.0)), cfg["noise_floor_iod"] * iod[v])
        enorm = np.sqrt(np.sum(r * r, -1))
        cut = cfg["huber"] * sig[:, None]
        wgt = valid * np.where(enorm <= cut, 1.0, cut / np.maximum(enorm, 1e-300))
        c0 = cost(pred, shape, expr, jaw, u, lz, wgt, sig)
        hess = np.zeros((npar, npar))
        grad = np.zeros(npar)
        for v in range(n):
            sw = (np.sqrt(dw * wgt[v])[:, None] * zw[None] / sig[v]).reshape(-1, 1)
            jv = jacs[v] * sw
            rv = (obs[v] - pred[v]).reshape(-1) * sw[:, 0]
            hb, gb = jv.T @ jv, jv.T @ rv
            idx = np.r_[0:k, k + v * nv:k + (v + 1) * nv]
            hess[np.ix_(idx, idx)] += hb
            grad[idx] += gb
        prior_h = np.zeros(npar)
        if pm is None:
            prior_h[:k] = 1.0
            grad[:k] -= shape
        else:
            hess[:k, :k] += pp
            grad[:k] -= pp @ (shape - pm)
        for v in range(n):
            b = k + v * nv
            prior_h[b + 7:b + 7 + e] = cfg["expression_sd"] ** -2
            grad[b + 7:b + 7 + e] -= expr[v] * cfg["expression_sd"] ** -2
            prior_h[b + 7 + e] = cfg["jaw_sd"] ** -2
            grad[b + 7 + e] -= (jaw[v] - cfg["jaw_mean"]) * cfg["jaw_sd"] ** -2
            prior_h[b + 8 + e] = cfg["focal_log_sd"] ** -2
            grad[b + 8 + e] -= (u[v] - u0[v]) * cfg["focal_log_sd"] ** -2
            prior_h[b + 9 + e] = cfg["z_scale_log_sd"] ** -2
            grad[b + 9 + e] -= lz[v] * cfg["z_scale_log_sd"] ** -2
        hess[np.diag_indices(npar)] += prior_h
        diag = np.diag(hess).copy()
        step = None
        for _ in range(cfg["damping_tries"]):
            dx = np.linalg.solve(hess + np.diag(lam * diag), grad)
            cand = (shape + dx[:k], np.stack([rotation_matrix(dx[k + v * nv:k + v * nv + 3]) @ rot[v] for v in range(n)]),
                    logs + dx[k + 3::nv][:n], trans + np.stack([dx[k + v * nv + 4:k + v * nv + 7] for v in range(n)]),
                    expr + np.stack([dx[k + v * nv + 7:k + v * nv + 7 + e] for v in range(n)]),
                    jaw + dx[k + 7 + e::nv][:n], u + dx[k + 8 + e::nv][:n], lz + dx[k + 9 + e::nv][:n])
            c1 = cost(forward(*cand, False)[0], cand[0], cand[4], cand[5], cand[6], cand[7], wgt, sig)
            if c1 < c0:
                step = cand
                lam = max(lam / 3.0, 1e-7)
                break
            lam *= 10.0
        if step is None:
            break
        shape, rot, logs, trans, expr, jaw, u, lz = step
        if c0 - c1 <= 1e-9 * c0:
            break
    pred = forward(shape, rot, logs, trans, expr, jaw, u, lz, False)[0]
    r = (obs - pred) * zw
    noise = np.array([math.sqrt(float(np.sum(r[v][valid[v]] ** 2)) / max(3.0 * valid[v].sum(), 1.0)) for v in range(n)])
    return JointFit(shape, expr, jaw, rot, np.exp(logs), trans, np.exp(u), noise, it)


def joint_distance(model: PersonModel, joint_shape: np.ndarray, mean_shape: np.ndarray, abs_yaws: Sequence[float]) -> float:
    """Squared Mahalanobis distance of the joint fit's shape from the kept views' face_fit mean under face_fit's
    error covariance for that mean (cov_sys + mean cov_ind / n); predict_person keeps the mean above JOINT['max_d2']."""
    covs = np.stack([model.view_cov(y) for y in abs_yaws])
    d = np.asarray(joint_shape, np.float64) - np.asarray(mean_shape, np.float64)
    return float(d @ np.linalg.solve(model.cov_sys + covs.mean(0) / len(covs), d))


@dataclasses.dataclass
class PersonView:
    """One input of :meth:`Predictor.predict_person`: its best face (None when none) and its verdict."""
    index: int
    face: Optional[Face]
    used: bool
    reason: Optional[str]  # why it is not used (None when used)
    mahalanobis2: Optional[float]  # squared distance of its shape from the other views (None: n/a)

    def to_dict(self) -> Dict[str, Any]:
        d: Dict[str, Any] = {"index": self.index, "used": self.used}
        if self.reason is not None:
            d["reason"] = self.reason
        if self.face is not None:
            d["pose"] = {"rotation": np.asarray(self.face.pose.rotation, np.float32).tolist(),
                         "translation": np.asarray(self.face.pose.translation, np.float32).tolist(),
                         "scale": float(self.face.pose.scale), **self.face.pose.euler_degrees()}
            d["score"] = float(self.face.score)
            d["face_params"] = {k: np.asarray(self.face.face_params[k], np.float32).tolist()
                                for k in ("expression", "jaw")}
        if self.mahalanobis2 is not None:
            d["mahalanobis2"] = self.mahalanobis2
        return d


@dataclasses.dataclass
class PersonResult:
    """The joint result: one identity ``shape`` [K], one ``skull`` (Mesh, head frame, with sd_mm scaled for
    the number of used views), and every input as a :class:`PersonView`."""
    shape: np.ndarray
    jaw: np.ndarray
    skull_coeffs: np.ndarray
    skull: Mesh
    views: List[PersonView]
    d2_threshold: float
    method: str = "mean"  # "joint": joint_fit of the kept views; "mean": weighted mean of their face_fit shapes
    joint_d2: Optional[float] = None  # the joint shape's distance from the mean (None: not fitted); > max_d2: mean kept

    @property
    def num_used(self) -> int:
        return sum(v.used for v in self.views)

    @property
    def skull_sd_summary(self) -> Optional[float]:
        return sd_summary(self.skull.sd_mm)

    def to_dict(self) -> Dict[str, Any]:
        d: Dict[str, Any] = {"num_views": len(self.views), "num_used": self.num_used,
                             "mahalanobis2_threshold": self.d2_threshold,
                             "shape": np.asarray(self.shape, np.float32).tolist(),
                             "jaw": np.asarray(self.jaw, np.float32).tolist(),
                             "skull_coeffs": np.asarray(self.skull_coeffs, np.float32).tolist()}
        if self.skull_sd_summary is not None:
            d["skull_sd_mm"] = self.skull_sd_summary
        d["views"] = [v.to_dict() for v in self.views]
        return d


def predict_person(predictor: Any, faces: Sequence[Optional[Face]], no_face_reasons: Sequence[str],
                   image_sizes: Optional[Sequence[Optional[Sequence[int]]]] = None,
                   focal_px: Optional[Sequence[Optional[float]]] = None) -> PersonResult:
    """Combine the best face of each view (None where a view has none; ``no_face_reasons`` says why).

    With ``image_sizes`` ((width, height) px of each input; the principal point is the image centre) and
    landmarks on every kept face, the identity is the :func:`joint_fit` of the kept views (``focal_px``: a
    known focal length per view, e.g. from EXIF, else None: the default 35 mm-equivalent); otherwise the
    precision-weighted mean of the kept face_fit shapes (the runtime before the joint fit)."""
    model = PersonModel.for_bundle(predictor.bundle)
    for name, seq in (("image_sizes", image_sizes), ("focal_px", focal_px)):
        if seq is not None and len(seq) != len(faces):
            raise ValueError(f"predict_person: {name} has {len(seq)} entries for {len(faces)} views")
    have = [i for i, f in enumerate(faces) if f is not None]
    if not have:
        raise NoUsableView("no face found in any of the %d images: %s" % (
            len(faces), "; ".join(f"image {i}: {r}" for i, r in enumerate(no_face_reasons))))
    shapes = np.stack([np.asarray(faces[i].face_params["shape"], np.float64) for i in have])
    covs = np.stack([model.view_cov(abs(faces[i].pose.euler_degrees()["yaw"])) for i in have])
    shape, used_sub, d2 = combine_shapes(shapes, covs, model.d2_threshold)
    views = []
    for i, f in enumerate(faces):
        if f is None:
            views.append(PersonView(i, None, False, no_face_reasons[i], None))
            continue
        j = have.index(i)
        m2 = None if math.isnan(d2[j]) else float(d2[j])
        reason = None if used_sub[j] else (
            f"face does not match the other views (Mahalanobis² {m2:.1f} > {model.d2_threshold:.1f})")
        views.append(PersonView(i, f, bool(used_sub[j]), reason, m2))
    joint_d2 = None
    used_idx = [have[j] for j in np.flatnonzero(used_sub)]
    used = [faces[i] for i in used_idx]
    joint = None
    if image_sizes is not None and len(used) >= JOINT["min_views"] and all(
            f.landmarks is not None and image_sizes[i] is not None for i, f in zip(used_idx, used)):
        joint = joint_fit(predictor._face_model("the joint multi-view fit"), [np.asarray(f.landmarks)[:FACE_POINTS] for f in used],
                          [f.face_params for f in used], [image_sizes[i] for i in used_idx],
                          None if focal_px is None else [focal_px[i] for i in used_idx])
        # plausibility: the joint shape's squared Mahalanobis distance from the face_fit mean under face_fit's
        # own error covariance; on synthetic photos <= 130 (landmarker-like errors), on real photos 420-560
        # (benchmarks/results/multiview.md): there the model's camera does not explain the landmarks, keep the mean
        joint_d2 = joint_distance(model, joint.shape, shape, [abs(f.pose.euler_degrees()["yaw"]) for f in used])
        if joint_d2 <= JOINT["max_d2"]:
            shape = joint.shape
            jaw = np.array([np.mean(joint.jaw)])
        else:
            joint = None
    if joint is None:
        # the skull's jaw: the mean over the used views (the mandible of a closed-mouth view if all are closed)
        jaw = np.mean([np.asarray(f.face_params["jaw"], np.float64) for f in used], 0)
    s32 = shape.astype(np.float32)[None]
    j32 = jaw.astype(np.float32)[None]
    coeffs = predictor.skull_regressor.run(s32, predictor.options.sex_value)
    verts = predictor.skull_decoder.run(coeffs, j32, s32)[0]
    sd = None
    arrays = predictor.bundle.arrays
    if predictor.skull_sd is not None:
        ratio = model.joint_sd_ratio(len(used)) if joint is not None else model.sd_ratio(len(used))
        reg, fit = arrays["skull_sd_reg_mm"], arrays["skull_sd_fit_mm"] * np.float32(ratio)
        sd = np.sqrt(reg * reg + fit * fit).astype(np.float32)
    skull = Mesh(verts, predictor.skull_faces, predictor.skull_parts, predictor.part_names, sd)
    return PersonResult(shape.astype(np.float32), jaw.astype(np.float32), np.asarray(coeffs[0], np.float32),
                        skull, views, model.d2_threshold, "joint" if joint is not None else "mean", joint_d2)


FACE_POINTS = 468


__all__ = ["PersonModel", "PersonResult", "PersonView", "NoUsableView", "JointFit", "combine_shapes", "joint_fit",
           "joint_distance", "predict_person", "Pose"]
