"""Per-face prediction results: :class:`Pose` (weak perspective) and :class:`Face`."""
from __future__ import annotations

import dataclasses
import math
from typing import Any, Dict, List, Optional

import numpy as np

from .mesh import Mesh

FACE_PARAM_KEYS = ("shape", "expression", "jaw", "rotation", "translation", "scale")
#: the face fit's landmarks: the 468-point Face Mesh (the first 468 of the attention mesh's 478)
FACE_MESH_POINTS = 468
#: attention-mesh (478-point) landmarks of each iris, MediaPipe's order: centre, then the right, top,
#: left and bottom edge; the subject's right eye (around points 33-133) first, then the left eye
IRIS_POINTS = {"right": 468, "left": 473}


def iris_from_landmarks(landmarks: np.ndarray) -> Optional[np.ndarray]:
    """float32 [2, 3]: (x, y, radius) in px of the subject's right and left iris from 478 landmarks, None
    for 468. Centre = the iris centre point; radius = (|right - left edge| + |top - bottom edge|) / 4,
    half of MediaPipe's iris diameter (mean of the two, iris_to_depth_calculator). float32 arithmetic in
    this order, as the C++ and web runtimes compute it."""
    lm = np.asarray(landmarks, np.float32)
    if lm.shape[0] <= FACE_MESH_POINTS:
        return None
    out = np.empty((2, 3), np.float32)
    for row, start in enumerate(IRIS_POINTS.values()):
        c, r, t, l, b = lm[start:start + 5, :2]
        dh, dv = r - l, t - b
        h = np.sqrt(dh[0] * dh[0] + dh[1] * dh[1])
        v = np.sqrt(dv[0] * dv[0] + dv[1] * dv[1])
        out[row] = (c[0], c[1], (h + v) * np.float32(0.25))
    return out


def rotation_matrix(axis_angle: np.ndarray) -> np.ndarray:
    """Rodrigues: axis-angle vector (rad) -> 3x3 rotation matrix (float64)."""
    r = np.asarray(axis_angle, np.float64).reshape(3)
    theta = float(np.linalg.norm(r))
    if theta < 1e-12:
        return np.eye(3)
    k = r / theta
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(theta) * kx + (1 - np.cos(theta)) * (kx @ kx)


def sd_summary(sd: Optional[np.ndarray]) -> Optional[float]:
    """RMS over vertices of a per-vertex SD array (mm), or None without one."""
    if sd is None or len(sd) == 0:
        return None
    s = sd.astype(np.float64)
    # a left-to-right float64 sum (cumsum) of exact squares: the C++ runtime gets the same bits
    return math.sqrt(float(np.cumsum(s * s)[-1]) / len(s))


@dataclasses.dataclass
class Pose:
    """Weak-perspective pose, head frame (mm) -> image (contract): ``p = scale * R(rotation) @ X + translation``.

    rotation: axis-angle (rad, head -> OpenCV camera); translation: pixels (u, v, MediaPipe z);
    scale: pixels per mm. ``p = (u, v, z)``: image pixels and MediaPipe-style relative depth.
    """

    rotation: np.ndarray
    translation: np.ndarray
    scale: float

    @property
    def matrix(self) -> np.ndarray:
        return rotation_matrix(self.rotation)

    def project(self, points_mm: np.ndarray) -> np.ndarray:
        """[P, 3] head-frame mm -> [P, 3] (u, v, z) image pixels, float32."""
        x = np.asarray(points_mm, np.float64).reshape(-1, 3)
        p = self.scale * (x @ self.matrix.T) + np.asarray(self.translation, np.float64).reshape(1, 3)
        return p.astype(np.float32)

    def euler_degrees(self) -> Dict[str, float]:
        """Yaw / pitch / roll (deg) of the head relative to a frontal face (for display only)."""
        frontal = np.diag([1.0, -1.0, -1.0])
        r = frontal.T @ self.matrix  # rotation in the head frame, identity when frontal
        yaw = np.degrees(np.arctan2(r[0, 2], r[2, 2]))
        pitch = np.degrees(np.arcsin(np.clip(-r[1, 2], -1, 1)))
        roll = np.degrees(np.arctan2(r[1, 0], r[1, 1]))
        return {"yaw": float(yaw), "pitch": float(pitch), "roll": float(roll)}


def _floats(a: np.ndarray) -> List[Any]:
    return np.asarray(a, np.float32).tolist()  # float32 -> Python float keeps the exact value


@dataclasses.dataclass
class Face:
    """One predicted face. Image-space quantities are in original-image pixels.

    box: float32 [4] xmin, ymin, xmax, ymax; score: detector score; keypoints: float32 [6, 2];
    landmarks: float32 [468, 3] (x, y px, z MediaPipe depth), [478, 3] with an attention-mesh bundle
    (the same 468, then the 10 iris points); iris: float32 [2, 3] (x, y, radius px) of the subject's right
    and left iris (``iris_from_landmarks``), None for 468-point bundles; presence: landmarker probability;
    face_params: {shape [K], expression [E], jaw [1], rotation [3], translation [3], scale [1]} float32;
    skull_coeffs: float32 [50]; skull: :class:`Mesh` in mm, head frame; pose: :class:`Pose`
    (face_params and pose None when the predictor skips the face fit, skull and skull_coeffs None when it
    skips the skull: PredictorOptions.output_face_params / output_skull).
    detector: model key of the detector that found the face ("detector" short range, "detector_full");
    recropped: the landmarks come from a second crop around the first landmarks (the detector's crop
    was off); in_image: fraction of the 468 landmarks inside the image (< 1: the face is cut by the
    border, see ``truncated``; None for bundles whose landmarker predates it).
    For scan input (``Predictor.predict_scan``) box/keypoints/landmarks are None and the skull is in the
    scan's frame (see ``skull_frame``).
    """

    box: Optional[np.ndarray]
    score: Optional[float]
    keypoints: Optional[np.ndarray]
    landmarks: Optional[np.ndarray]
    presence: Optional[float]
    face_params: Optional[Dict[str, np.ndarray]]  # None: PredictorOptions.output_face_params False
    skull_coeffs: Optional[np.ndarray]             # None: PredictorOptions.output_skull False
    skull: Optional[Mesh]                          # None: PredictorOptions.output_skull False
    pose: Optional[Pose]
    skull_frame: str = "head"
    scan_fit: Optional[Dict[str, Any]] = None  # residual_mm, inlier_fraction, plausible, mahalanobis(_limit) (scans)
    detector: Optional[str] = None
    recropped: bool = False
    in_image: Optional[float] = None
    iris: Optional[np.ndarray] = None

    @property
    def skull_sd(self) -> Optional[np.ndarray]:
        """float32 [V]: per-vertex SD (mm, per axis) of the predicted skull, or None (bundle without it,
        scan input). The spread of the model on its synthetic population, not a clinical error bar: a
        true vertex lies within 2.5003 * sd of the predicted one with 90 % probability (isotropic 3D
        Gaussian; calibration in benchmarks/results/uncertainty.md)."""
        return None if self.skull is None else self.skull.sd_mm

    @property
    def skull_sd_summary(self) -> Optional[float]:
        """RMS over vertices of :attr:`skull_sd` (mm), or None: JSON ``skull_sd_mm``."""
        return sd_summary(self.skull_sd)

    @property
    def truncated(self) -> bool:
        """True when some landmarks lie outside the image (the face is cut by the image border)."""
        return self.in_image is not None and self.in_image < 1.0

    def skull_in_image(self) -> np.ndarray:
        """Skull vertices projected into the image through the fitted pose: float32 [V, 3] (u, v, z)."""
        if self.skull is None:
            raise ValueError("this face has no skull (PredictorOptions.output_skull False)")
        if self.pose is None:
            raise ValueError("this face has no image pose (scan input)")
        return self.pose.project(self.skull.vertices)

    def to_dict(self) -> Dict[str, Any]:
        """The face entry of the JSON result (schema cranio.result v1, docs/result_schema.md)."""
        d: Dict[str, Any] = {}
        if self.box is not None:
            d["box"] = _floats(self.box)
            d["score"] = float(self.score)
            d["keypoints"] = _floats(self.keypoints)
            d["landmarks"] = _floats(self.landmarks)
            d["presence"] = float(self.presence)
            if self.detector is not None:
                d["detector"] = self.detector
            d["recropped"] = bool(self.recropped)
            if self.iris is not None:
                d["iris"] = {eye: _floats(self.iris[k]) for k, eye in enumerate(IRIS_POINTS)}
            if self.in_image is not None:
                d["in_image"] = float(self.in_image)
                d["truncated"] = self.truncated
        if self.face_params is not None:  # omitted when not computed (output_face_params False)
            d["face_params"] = {k: _floats(self.face_params[k]) for k in FACE_PARAM_KEYS if k in self.face_params}
        if self.skull_coeffs is not None:  # omitted when not computed (output_skull False)
            d["skull_coeffs"] = _floats(self.skull_coeffs)
        sd_rms = self.skull_sd_summary  # once: an RMS over the 13k vertices
        if sd_rms is not None:
            d["skull_sd_mm"] = sd_rms
        if self.skull_frame != "head":
            d["skull_frame"] = self.skull_frame
        if self.scan_fit is not None:
            d["scan_fit"] = dict(self.scan_fit)
        return d
