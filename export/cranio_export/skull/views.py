"""Synthetic photos of population faces -> MediaPipe-style landmarks, for the end-to-end chain.

Used by the evaluation (test subjects) and, optionally, by training (train/val subjects), so the
skull regressor can learn from the face fit's real output rather than only from true coefficients.
"""
from __future__ import annotations

import numpy as np


def _axis_angle(rv: np.ndarray) -> np.ndarray:
    t = np.linalg.norm(rv)
    if t < 1e-12:
        return np.eye(3)
    k = rv / t
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(t) * kx + (1 - np.cos(t)) * kx @ kx


def synthetic_landmarks(faces: np.ndarray, rng: np.random.Generator, noise_iod: float = 0.01,
                        yaw_deg: float = 45, pitch_deg: float = 30, roll_deg: float = 45) -> np.ndarray:
    """Perspective photos of head-frame faces [S,468,3] mm -> MediaPipe-style landmarks (image px).

    Frontal head→camera rotation diag(1,-1,-1) composed with uniform random yaw/pitch/roll; a phone
    camera (35 mm-equivalent focal 24–70 mm, 1000×1333 px portrait frame) at 30–100 cm; z = relative
    depth in the pixel scale (f/depth); Gaussian landmark noise of ``noise_iod`` × inter-ocular
    distance in x and y, twice that in z. Outer eye corners are MediaPipe landmarks 33 and 263.
    """
    out = np.empty(faces.shape, np.float64)
    for i, (p, _, _, _) in enumerate(synthetic_views(faces, rng, noise_iod, yaw_deg, pitch_deg, roll_deg)):
        out[i] = p
    return out.astype(np.float32)


def synthetic_views(faces: np.ndarray, rng: np.random.Generator, noise_iod: float = 0.01,
                    yaw_deg: float = 45, pitch_deg: float = 30, roll_deg: float = 45):
    """synthetic_landmarks one face at a time, with its camera: yields (landmarks [468,3] float64 px,
    camera-frame vertices [468,3] mm, focal px, depth mm of the face centroid)."""
    front = np.diag([1.0, -1.0, -1.0])
    w, h = 1000.0, 1333.0
    for f in faces:
        yaw, pitch, roll = np.deg2rad(rng.uniform(-1, 1, 3) * [yaw_deg, pitch_deg, roll_deg])
        r = front @ _axis_angle(np.array([0, yaw, 0])) @ _axis_angle(np.array([pitch, 0, 0])) @ _axis_angle(
            np.array([0, 0, roll]))
        focal = np.exp(rng.uniform(np.log(24), np.log(70))) / 43.27 * np.hypot(w, h)
        depth = rng.uniform(300, 1000)
        centre = f.mean(0)
        cam = (f - centre) @ r.T + np.array([rng.uniform(-0.1, 0.1) * depth, rng.uniform(-0.1, 0.1) * depth, depth])
        p = np.stack([focal * cam[:, 0] / cam[:, 2] + w / 2, focal * cam[:, 1] / cam[:, 2] + h / 2,
                      focal / depth * (cam[:, 2] - depth)], 1)
        iod = np.linalg.norm(p[33, :2] - p[263, :2])
        yield p + rng.normal(0, noise_iod * iod, size=p.shape) * np.array([1.0, 1.0, 2.0]), cam, focal, depth


def fitted_shapes(face_fit_path, faces: np.ndarray, rng: np.random.Generator, batch: int = 256) -> dict:
    """Run face_fit.onnx on synthetic views of ``faces`` [S,468,3]; returns its outputs by name."""
    from ..bundle_writer import _session

    sess = _session(face_fit_path)
    names = [o.name for o in sess.get_outputs()]
    lms = synthetic_landmarks(faces, rng)
    outs = [sess.run(None, {"landmarks": lms[i:i + batch]}) for i in range(0, len(lms), batch)]
    return {n: np.concatenate([o[j] for o in outs]) for j, n in enumerate(names)}
