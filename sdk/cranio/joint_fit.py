"""The joint multi-view fit (issue #15 item 3): one identity shape fitted to the landmarks of several photos
of one person in full perspective; ``predict_person(..., joint=True)`` runs it (opt-in, Python and C++ alike:
cpp_runtime/src/joint_fit.cc is a port).

On synthetic photos it beats the precision-weighted mean of the views' face_fit shapes (300 held-out subjects,
benchmarks/results/multiview.md: 0.778 of the mean skull's Chamfer with 3 views against 0.899). On the real
photos and videos tried so far its shape lands far outside face_fit's error model (Mahalanobis² 233-606 against
<= 130 on synthetic photos), so the plausibility gate (JOINT["max_d2"]) keeps the mean there: on real input it
is a no-op until it is measured on real multi-view photos of known heads.
"""
from __future__ import annotations

import dataclasses
import math
from typing import Any, Dict, Optional, Sequence, Union

import numpy as np

from .face import rotation_matrix
from .person import DATA_DIR, PersonModel

#: optional bundle array (models measured since the joint fit): the joint fit's sd_fit ratio [N+1] or per skull
#: vertex [N+1, V], relative to ONE view's face_fit (cranio_export.person_eval.joint_ratio)
JOINT_ARRAY = "person_joint_fit_sd_ratio"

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
    dropped. Float64 throughout. predict_person_joint runs it for ``min_views`` or more kept views (with one
    view it did not beat face_fit under landmarker-like errors)."""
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
    error covariance for that mean (cov_sys + mean cov_ind / n); predict_person_joint keeps the mean above JOINT['max_d2']."""
    covs = np.stack([model.view_cov(y) for y in abs_yaws])
    d = np.asarray(joint_shape, np.float64) - np.asarray(mean_shape, np.float64)
    return float(d @ np.linalg.solve(model.cov_sys + covs.mean(0) / len(covs), d))


def joint_sd_ratios(bundle: Any) -> Optional[np.ndarray]:
    """The joint fit's sd_fit ratios for this bundle's face_fit, [N+1] (one per view count) or [N+1, V] (per
    skull vertex: the joint fit's error is spread over the skull unlike face_fit's, measured on the validation
    split by cranio_export.person_eval.joint_ratio): the bundle's ``person_joint_fit_sd_ratio``; for bundles
    from before the person model was bundled, ``joint_fit_sd_ratio`` of the runtime's person_data npz of its
    face_fit; else None (not measured; C++ reads bundles only, and so agrees)."""
    ratio = bundle.arrays.get(JOINT_ARRAY)
    if ratio is None and "person_model" not in bundle.manifest:
        sha = bundle.files[bundle.manifest["models"]["face_fit"]["file"]].sha256
        path = DATA_DIR / f"{sha[:16]}.npz"
        if path.is_file():
            with np.load(path, allow_pickle=False) as z:
                ratio = z["joint_fit_sd_ratio"] if "joint_fit_sd_ratio" in z.files else None
    if ratio is None:
        return None
    ratio = np.asarray(ratio, np.float64)
    nv = len(bundle.arrays["skull_parts"]) if "skull_parts" in bundle.arrays else None
    if (ratio.ndim not in (1, 2) or len(ratio) < 2 or (ratio.ndim == 2 and ratio.shape[1] != nv)
            or not np.all(np.isfinite(ratio)) or np.any(ratio[1:] <= 0)):
        raise ValueError(f"{bundle.source}: {JOINT_ARRAY} must be positive finite numbers [N+1] or [N+1, {nv}] "
                         f"(skull vertices), got shape {list(ratio.shape)}")
    return ratio


def joint_sd_ratio(model: PersonModel, ratios: Optional[np.ndarray], n: int) -> Union[float, np.ndarray]:
    """sd_fit scale of the joint fit with n views (``ratios`` from :func:`joint_sd_ratios`, relative to ONE view's
    face_fit): a number, or one per skull vertex [V]; measured for n <= len-1, beyond that the last. Without
    them: the mean's ratio (conservative: the joint fit is measured to be at least as good,
    benchmarks/results/multiview.md)."""
    if ratios is None:
        return model.sd_ratio(n)
    row = ratios[min(n, len(ratios) - 1)]
    return float(row) if np.ndim(row) == 0 else row
