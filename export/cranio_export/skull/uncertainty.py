"""Per-vertex uncertainty of the predicted skull: a linear-Gaussian model fitted on the validation split.

The face -> skull map is essentially linear on the synthetic population (the residual MLP ties
ridge/PLS, benchmarks/results/skull_eval.md), so the predictive spread of a vertex is modelled as an
isotropic 3D Gaussian around the prediction whose per-axis variance is the sum of two parts:

* ``reg``: what the regressor cannot know even from the TRUE face parameters: the residual covariance
  Σ_c of the predicted skull coefficients (validation split, true face coefficients), mapped to each
  vertex through the decoder basis (diag 3x3 blocks of Bᵀ Σ_c B, in mm²), plus the vertex's PCA
  truncation residual (true skull minus its 50-coefficient projection);
* ``fit``: what the face fit adds end to end: the mean squared displacement of the decoded skull when
  the regressor gets face_fit's estimate from a synthetic photo (views.synthetic_landmarks, fitted jaw
  included) instead of the true shape. It is one constant per vertex: on the validation subjects no
  quantity the runtime has (fitted shape's Mahalanobis distance, yaw, pitch, jaw, expression, scale,
  the landmark reprojection residual) predicts the size of that displacement (|Pearson r| <= 0.13,
  ``predictors``), so scaling it per face would only add noise.

Each 3x3 block is reduced to its isotropic per-axis variance trace/3, and the runtime does only
``sd = sqrt(sd_reg² + sd_fit²)`` per vertex (float32). The 90 % interval of a vertex is
``||error|| <= K90 · sd`` with K90 = sqrt(χ²₃ quantile 0.9) = 2.5003 (an isotropic 3D Gaussian).
Nothing here is fitted on the test split.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cranio.scan_fit import rotation_matrix

from ..bundle_writer import _session
from .decoder import decode_numpy
from .train import SkullData, load_data
from .views import synthetic_landmarks

K90 = 2.5002777108  # sqrt(scipy.stats.chi2.ppf(0.9, 3)): the 90 % radius of a unit isotropic 3D Gaussian
VERSION = 1


class Chain:
    """The bundle's shipped face_fit, regressor and decoder (ONNX) and the population they run on."""

    def __init__(self, anatomy: Path, face_model: Path, regressor: Path, decoder: Path, face_fit: Path | None):
        self.anatomy, self.face_model = Path(anatomy), Path(face_model)
        self.data: SkullData = load_data(anatomy, face_model)
        self.reg, self.dec = _session(Path(regressor)), _session(Path(decoder))
        self.takes_shape = "shape" in [i.name for i in self.dec.get_inputs()]
        self.fit = _session(Path(face_fit)) if face_fit is not None and Path(face_fit).is_file() else None

    def coeffs(self, shape: np.ndarray, sex: np.ndarray) -> np.ndarray:
        return self.reg.run(None, {"shape": shape.astype(np.float32), "sex": sex.astype(np.float32).reshape(-1, 1)})[0]

    def decode(self, c: np.ndarray, jaw: np.ndarray, shape: np.ndarray, batch: int = 100) -> np.ndarray:
        out = []
        for i in range(0, len(c), batch):
            feeds = {"skull_coeffs": c[i:i + batch], "jaw": jaw[i:i + batch].astype(np.float32)}
            if self.takes_shape:
                feeds["shape"] = shape[i:i + batch].astype(np.float32)
            out.append(self.dec.run(None, feeds)[0])
        return np.concatenate(out)

    def fitted(self, idx: np.ndarray, seed: int, batch: int = 256) -> dict:
        """face_fit on one synthetic photo of each subject in ``idx``; also the landmarks' reprojection
        residual (mm, RMS over the 468 points in x, y) through the fitted pose, expression-free jaw-free
        face model: a quantity a runtime could compute."""
        if self.fit is None:
            raise RuntimeError("the bundle has no face_fit model: the end-to-end part needs it")
        with np.load(self.anatomy / "population.npz", allow_pickle=False) as z:
            faces = z["face_vertices"][idx].astype(np.float64)
        lms = synthetic_landmarks(faces, np.random.default_rng(seed))
        names = [o.name for o in self.fit.get_outputs()]
        outs = [self.fit.run(None, {"landmarks": lms[i:i + batch]}) for i in range(0, len(lms), batch)]
        res = {n: np.concatenate([o[j] for o in outs]) for j, n in enumerate(names)}
        with np.load(self.face_model, allow_pickle=False) as z:
            mean, sb, eb = z["mean"], z["shape_basis"], z["expression_basis"]
        x = mean[None] + np.einsum("sk,kvd->svd", res["shape"], sb) + np.einsum("sk,kvd->svd", res["expression"], eb)
        rep = []
        for i in range(len(idx)):
            r = rotation_matrix(res["rotation"][i])
            p = res["scale"][i, 0] * x[i] @ r.T + res["translation"][i]
            rep.append(np.sqrt(np.mean(np.sum((p[:, :2] - lms[i, :, :2]) ** 2, 1))) / res["scale"][i, 0])
        res["reprojection_mm"] = np.array(rep)
        return res


def open_chain(anatomy: Path, face_model: Path, bundle: Path, face_fit: Path | None = None) -> Chain:
    """The chain of a written bundle's models (face_fit: the bundle's unless given)."""
    mf = json.loads((Path(bundle) / "manifest.json").read_text())["models"]
    if face_fit is None and "face_fit" in mf:
        face_fit = Path(bundle) / mf["face_fit"]["file"]
    return Chain(anatomy, face_model, Path(bundle) / mf["skull_regressor"]["file"],
                 Path(bundle) / mf["skull_decoder"]["file"], face_fit)


def shape_norm2(shape: np.ndarray) -> np.ndarray:
    """Squared Mahalanobis distance of shape coefficients (the face model's are in SD units)."""
    s = np.asarray(shape, np.float64)
    return np.sum(s * s, axis=-1)


def _euler(rotation: np.ndarray) -> np.ndarray:
    """|yaw|, |pitch| (deg) of axis-angle head->camera rotations relative to a frontal face (as Pose)."""
    out = []
    for rv in np.asarray(rotation, np.float64):
        r = np.diag([1.0, -1.0, -1.0]).T @ rotation_matrix(rv)
        out.append([np.degrees(np.arctan2(r[0, 2], r[2, 2])), np.degrees(np.arcsin(np.clip(-r[1, 2], -1, 1)))])
    return np.abs(np.array(out))


def run_split(ch: Chain, split: int, seed: int, max_subjects: int | None = None, sex_known: bool = False) -> dict:
    """Per-subject vertex errors of one split: from true parameters and end to end (float32 [S,V,3]).

    ``sex_known`` False feeds sex = 0.5 (unknown), the runtimes' default (PredictorOptions.sex None)."""
    d = ch.data
    idx = np.flatnonzero(d.split == split)
    if max_subjects:
        idx = idx[:max_subjects]
    shape = d.shape[idx].astype(np.float32)
    sex = d.sex[idx].astype(np.float32) if sex_known else np.full(len(idx), 0.5, np.float32)
    true = d.skull_vertices[idx].astype(np.float32)
    zeros = np.zeros((len(idx), 1), np.float32)
    c_true = ch.coeffs(shape, sex)
    pred_true = ch.decode(c_true, zeros, shape)
    out = {"idx": idx, "true": true, "err_true": pred_true - true, "c_err": c_true.astype(np.float64) - d.coeffs[idx]}
    if ch.fit is not None:
        res = ch.fitted(idx, seed)
        c_fit = ch.coeffs(res["shape"], sex)
        pred_fit = ch.decode(c_fit, res["jaw"], res["shape"])
        out.update(err_e2e=pred_fit - true, fit_delta=pred_fit - pred_true, q=shape_norm2(res["shape"]),
                   fitted=res, shape_err=np.sqrt(np.mean((res["shape"] - shape) ** 2, 1)))
    return out


def reg_variance(ch: Chain, val: dict) -> tuple[np.ndarray, dict]:
    """Per-vertex isotropic variance (mm², [V]) of the prediction from true parameters."""
    p = ch.data.pca
    e = val["c_err"] * np.asarray(p["sd"], np.float64)[None]  # [S,50] coefficient errors in mm units
    sigma = e.T @ e / len(e)  # about zero mean: the bias belongs in the spread too
    comps = np.asarray(p["components"], np.float64)  # [50,V,3]
    # diag blocks of Bᵀ Σ B, reduced to trace/3: sum over axes of b_vkᵀ Σ b_vk.
    lin = np.einsum("cvk,cd,dvk->v", comps, sigma, comps, optimize=True) / 3.0
    true = val["true"].astype(np.float64)
    c = ch.data.coeffs[val["idx"]]
    proj = decode_numpy(p["mean"], comps, p["sd"], ch.data.template["parts"], ch.data.hinge, c)
    trunc = np.mean(np.sum((true - proj) ** 2, -1), 0) / 3.0
    direct = np.mean(np.sum(val["err_true"].astype(np.float64) ** 2, -1), 0) / 3.0
    info = {"linear_rms_mm": float(np.sqrt(3 * lin.mean())), "truncation_rms_mm": float(np.sqrt(3 * trunc.mean())),
            "direct_rms_mm": float(np.sqrt(3 * direct.mean())),
            "model_rms_mm": float(np.sqrt(3 * (lin + trunc).mean()))}
    return lin + trunc, info


def predictors(val: dict) -> dict:
    """Pearson r over validation subjects between the face fit's extra error (per-subject mean squared
    displacement) and quantities the runtime has for a photo."""
    m = np.mean(np.sum(val["fit_delta"].astype(np.float64) ** 2, -1), 1)
    res = val["fitted"]
    ang = _euler(res["rotation"])
    cands = {"fitted shape Mahalanobis²": val["q"], "abs(yaw)": ang[:, 0], "abs(pitch)": ang[:, 1],
             "abs(jaw)": np.abs(res["jaw"][:, 0]), "expression norm²": shape_norm2(res["expression"]),
             "scale (px/mm)": res["scale"][:, 0]}
    cands["landmark reprojection residual"] = res["reprojection_mm"]
    out = {k: float(np.corrcoef(v, m)[0, 1]) for k, v in cands.items()}
    out["(reference, not known at run time) RMS error of the fitted shape"] = float(
        np.corrcoef(val["shape_err"], m)[0, 1])
    return out


def fit_variance(val: dict) -> np.ndarray:
    """Per-vertex isotropic variance ([V], mm²) the face fit adds: mean squared displacement of the
    decoded skull, fitted vs true shape, over the validation subjects (a constant per vertex: nothing the
    runtime knows predicts it per face, see ``predictors``)."""
    d2 = np.sum(val["fit_delta"].astype(np.float64) ** 2, -1)  # [S,V]
    return d2.mean(0) / 3.0


@dataclass
class UncertaintyModel:
    sd_reg: np.ndarray  # float32 [V] mm: from true face parameters
    sd_fit: np.ndarray  # float32 [V] mm: what the face fit adds (photo input)
    info: dict

    def sd(self, photo: bool) -> np.ndarray:
        """float32 [V] SD (mm): photo input (both parts) or true parameters (regressor part only)."""
        return combine(self.sd_reg, self.sd_fit if photo else None)

    def arrays(self) -> dict:
        """The bundle's optional arrays (docs/bundle.md): float32 [V] mm each."""
        return {"skull_sd_reg_mm": self.sd_reg.astype(np.float32), "skull_sd_fit_mm": self.sd_fit.astype(np.float32)}

    def manifest(self) -> dict:
        """The bundle manifest's ``skull_uncertainty`` entry (docs/bundle.md)."""
        sd = self.sd(True).astype(np.float64)
        return {"version": VERSION, "k90": K90, "arrays": ["skull_sd_reg_mm", "skull_sd_fit_mm"],
                "interval": "per vertex ||error|| <= k90 * sd (isotropic 3D Gaussian, 90 %)",
                "sd_rms_mm": float(np.sqrt(np.mean(sd * sd))),
                "fitted_on": f"validation split, {self.info['n_val']} subjects"}


def combine(sd_reg, sd_fit=None) -> np.ndarray:
    """sqrt(sd_reg² + sd_fit²) per vertex in float32 (the runtimes compute the same, element by element)."""
    reg = np.asarray(sd_reg, np.float32)
    if sd_fit is None:
        return reg.copy()
    fit = np.asarray(sd_fit, np.float32)
    return np.sqrt(reg * reg + fit * fit)


def build(ch: Chain, seed: int = 1, max_subjects: int | None = None, log=print) -> UncertaintyModel:
    """Fit the model on the validation split (split 1) of the population with the chain's models, sex
    unknown (the runtimes' default; a known sex gives a slightly smaller error, so the SD is then a little
    conservative: benchmarks/results/uncertainty.md)."""
    if ch.fit is None:
        raise RuntimeError("skull uncertainty: no face_fit model, the end-to-end part cannot be measured")
    val = run_split(ch, 1, seed, max_subjects)
    var_reg, info = reg_variance(ch, val)
    var_fit = fit_variance(val)
    d2m = np.mean(np.sum(val["fit_delta"].astype(np.float64) ** 2, -1), 1)
    info.update(predictors=predictors(val), fit_error_cv=float(d2m.std() / d2m.mean()), n_val=int(len(val["idx"])),
                fit_rms_mm=float(np.sqrt(3 * var_fit.mean())))
    log(f"[uncertainty] {len(val['idx'])} validation subjects: reg RMS {info['model_rms_mm']:.3f} mm "
        f"(linear {info['linear_rms_mm']:.3f}, truncation {info['truncation_rms_mm']:.3f}, direct "
        f"{info['direct_rms_mm']:.3f}); fit RMS {info['fit_rms_mm']:.3f} mm")
    return UncertaintyModel(np.sqrt(var_reg).astype(np.float32), np.sqrt(var_fit).astype(np.float32), info)
