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
  cancels in the difference) above ``d2_threshold`` (stored with the model: the 99.5th percentile of that
  distance for genuine views, of validation subjects or, larger, of real videos of one person:
  benchmarks/results/person_real_views.md; on real faces it catches gross misfits, not strangers); the worst
  view goes first, then the test is repeated. With two views that disagree, the first image is kept;
* combination: the precision-weighted mean of the kept face_fit shapes (weights cov_ind⁻¹), what every
  runtime (Python, C++, C, Java) runs by default. Opt-in (``joint=True``; Python and C++/C ABI): the joint
  perspective fit of one shape to all kept views' landmarks (cranio/joint_fit.py), kept when its shape is
  plausible under face_fit's error model; it beats the mean on synthetic photos but on the real photos
  tried so far the gate keeps the mean (benchmarks/results/multiview.md);
* uncertainty: the face-fit part of the skull SD is scaled by the measured ratio ``fit_sd_ratio[n]``
  (RMS skull displacement from n views / from one view, validation split); the regressor part stays.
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
from .face import Face, Pose, sd_summary
from .mesh import Mesh

DATA_DIR = Path(__file__).resolve().parent / "person_data"
MODEL_VERSION = 1
#: the bundle arrays of the model (float32; manifest ``person_model`` holds version and threshold)
PERSON_ARRAYS = ("person_cov_ind", "person_yaw_edges", "person_cov_sys", "person_fit_sd_ratio")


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
                       z["fit_sd_ratio"].astype(np.float64))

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
        return cls(a["person_cov_ind"], a["person_yaw_edges"], a["person_cov_sys"], float(thr), float(q),
                   a["person_fit_sd_ratio"])

    def view_cov(self, abs_yaw: float) -> np.ndarray:
        return self.cov_ind[int(np.searchsorted(self.yaw_edges, abs_yaw))]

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
    combination: str = "mean"  # "mean" or "joint": what gave the shape
    joint_mahalanobis2: Optional[float] = None  # the joint shape's d2 from the mean (None: the joint fit did not run)
    joint_max_mahalanobis2: Optional[float] = None  # the gate it was compared with (JOINT["max_d2"])

    @property
    def num_used(self) -> int:
        return sum(v.used for v in self.views)

    @property
    def skull_sd_summary(self) -> Optional[float]:
        return sd_summary(self.skull.sd_mm)

    def to_dict(self) -> Dict[str, Any]:
        d: Dict[str, Any] = {"num_views": len(self.views), "num_used": self.num_used, "combination": self.combination}
        if self.joint_mahalanobis2 is not None:
            d["joint_mahalanobis2"] = self.joint_mahalanobis2
            d["joint_max_mahalanobis2"] = self.joint_max_mahalanobis2
        d.update({"mahalanobis2_threshold": self.d2_threshold, "shape": np.asarray(self.shape, np.float32).tolist(),
                  "jaw": np.asarray(self.jaw, np.float32).tolist(),
                  "skull_coeffs": np.asarray(self.skull_coeffs, np.float32).tolist()})
        if self.skull_sd_summary is not None:
            d["skull_sd_mm"] = self.skull_sd_summary
        d["views"] = [v.to_dict() for v in self.views]
        return d


def select_views(model: PersonModel, faces: Sequence[Optional[Face]], no_face_reasons: Sequence[str]):
    """The kept views and their combined shape: (shape float64 [K], indices of the used views, [PersonView])."""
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
    return shape, [have[j] for j in np.flatnonzero(used_sub)], views


def person_skull(predictor: Any, model: PersonModel, shape: np.ndarray, jaw: np.ndarray, views: List[PersonView],
                 sd_ratio: Any) -> PersonResult:
    """The skull of one identity ``shape`` [K] and ``jaw`` [1]; the face-fit part of its SD scaled by ``sd_ratio``
    (a number, or one per skull vertex)."""
    s32 = np.asarray(shape, np.float64).astype(np.float32)[None]
    j32 = np.asarray(jaw, np.float64).astype(np.float32)[None]
    coeffs = predictor.skull_regressor.run(s32, predictor.options.sex_value)
    verts = predictor.skull_decoder.run(coeffs, j32, s32)[0]
    sd = None
    arrays = predictor.bundle.arrays
    if predictor.skull_sd is not None:
        reg, fit = arrays["skull_sd_reg_mm"], arrays["skull_sd_fit_mm"] * np.float32(sd_ratio)
        sd = np.sqrt(reg * reg + fit * fit).astype(np.float32)
    skull = Mesh(verts, predictor.skull_faces, predictor.skull_parts, predictor.part_names, sd)
    return PersonResult(s32[0], j32[0], np.asarray(coeffs[0], np.float32), skull, views, model.d2_threshold)


def predict_person(predictor: Any, faces: Sequence[Optional[Face]], no_face_reasons: Sequence[str],
                   image_sizes: Optional[Sequence[Optional[Sequence[int]]]] = None, joint: bool = False) -> PersonResult:
    """Combine the best face of each view (None where a view has none; ``no_face_reasons`` says why): the
    precision-weighted mean of the kept face_fit shapes; the skull's jaw is the mean over the used views
    (the mandible of a closed-mouth view if all are closed).

    ``joint``: with at least JOINT["min_views"] kept views, each with landmarks and an image size ((width,
    height) px; the principal point is the image centre, the focal length a 35 mm-equivalent prior), the
    joint perspective fit of the kept views (cranio.joint_fit) gives the shape and jaw instead, when its shape
    lies within JOINT["max_d2"] (squared Mahalanobis under face_fit's error model) of the mean; otherwise the
    mean is kept. ``combination`` and ``joint_mahalanobis2`` say which and why."""
    if image_sizes is not None and len(image_sizes) != len(faces):
        raise ValueError(f"predict_person: image_sizes has {len(image_sizes)} entries for {len(faces)} views")
    model = PersonModel.for_bundle(predictor.bundle)
    shape, used_idx, views = select_views(model, faces, no_face_reasons)
    used = [faces[i] for i in used_idx]
    gate: Dict[str, Any] = {}
    if joint:
        from .face import FACE_MESH_POINTS
        from .joint_fit import JOINT, joint_distance, joint_fit, joint_sd_ratio, joint_sd_ratios

        if len(used) >= JOINT["min_views"] and image_sizes is not None and all(
                f.landmarks is not None and image_sizes[i] is not None for i, f in zip(used_idx, used)):
            fit = joint_fit(predictor._face_model("the joint multi-view fit"),
                            [np.asarray(f.landmarks)[:FACE_MESH_POINTS] for f in used], [f.face_params for f in used],
                            [image_sizes[i] for i in used_idx])
            # plausibility: on synthetic photos d2 <= 130 (landmarker-like errors), on the real photos and videos
            # tried 233-606 (benchmarks/results/multiview.md): there the model's camera does not explain the landmarks
            d2 = joint_distance(model, fit.shape, shape, [abs(f.pose.euler_degrees()["yaw"]) for f in used])
            gate = {"joint_mahalanobis2": d2, "joint_max_mahalanobis2": float(JOINT["max_d2"])}
            if d2 <= JOINT["max_d2"]:
                res = person_skull(predictor, model, fit.shape, np.array([np.mean(fit.jaw)]), views,
                                   joint_sd_ratio(model, joint_sd_ratios(predictor.bundle), len(used)))
                return dataclasses.replace(res, combination="joint", **gate)
    jaw = np.mean([np.asarray(f.face_params["jaw"], np.float64) for f in used], 0)
    return dataclasses.replace(person_skull(predictor, model, shape, jaw, views, model.sd_ratio(len(used_idx))), **gate)


__all__ = ["PersonModel", "PersonResult", "PersonView", "NoUsableView", "combine_shapes", "select_views", "person_skull",
           "predict_person", "Pose"]
