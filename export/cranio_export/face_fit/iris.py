"""Metric scale from the iris (issue #15 item 2): reference arithmetic (numpy), used by the benchmark
(benchmarks/iris_scale_eval.py) and mirrored in torch by the ONNX graph's optional iris input.

The horizontal visible iris diameter of adults is nearly constant: 11.7 +- 0.5 mm (the figure MediaPipe
Iris uses for depth from a single image: Google AI Blog, "MediaPipe Iris: Real-time Iris Tracking &
Depth Estimation", Aug 2020). A measured iris diameter in px therefore gives px per mm at the eyes with
a relative SD of 0.5 / 11.7 = 4.3 % (population spread) (+) the measurement's own relative error.

Combination (log-scale, precision-weighted): the face fit's weak-perspective scale s_fit (px/mm) with
its own log-SD, and s_iris = d_px / 11.7 mm; the result s_new replaces the scale. A photo only fixes
s * size, so the face is rescaled about its centroid by s_fit / s_new and the identity shape becomes
the least-squares projection of that rescaled face onto the shape basis; the translation is moved so
the reprojected centroid stays where it was.
"""
from __future__ import annotations

import numpy as np

IRIS_MM = 11.7
IRIS_SD_MM = 0.5
PROJECTION_RIDGE = 1.0  # mm^2: negligible against the basis' own norms (keeps the solve well posed)


def combine_scale(s_fit, sd_fit: float, iris_px, sd_meas: float):
    """Precision-weighted log-scale of the fit and the iris; NaN iris -> s_fit unchanged."""
    s_fit = np.asarray(s_fit, np.float64)
    iris_px = np.asarray(iris_px, np.float64)
    var_f = sd_fit ** 2
    var_i = (IRIS_SD_MM / IRIS_MM) ** 2 + sd_meas ** 2
    w = var_f / (var_f + var_i)  # weight of the iris
    with np.errstate(invalid="ignore", divide="ignore"):
        log_s = (1 - w) * np.log(s_fit) + w * np.log(iris_px / IRIS_MM)
    return np.where(np.isfinite(iris_px) & (iris_px > 0), np.exp(log_s), s_fit)


def projection_matrix(basis: np.ndarray, ridge: float = PROJECTION_RIDGE) -> np.ndarray:
    """[K, 3V] ridge least-squares projection onto the shape basis [K, V, 3]."""
    b = np.asarray(basis, np.float64).reshape(len(basis), -1)
    return np.linalg.solve(b @ b.T + ridge * np.eye(len(b)), b)


def rescale_identity(shape, s_fit, s_new, mean, basis, ridge: float = PROJECTION_RIDGE):
    """Identity shape [S,K] whose face is the fitted face [S,V,3] scaled by s_fit / s_new about its
    centroid (least squares on the basis)."""
    shape = np.asarray(shape, np.float64)
    f = np.asarray(s_fit, np.float64) / np.asarray(s_new, np.float64)
    x = mean[None] + np.einsum("sk,kvd->svd", shape, basis)
    delta = (f[:, None, None] - 1.0) * (x - x.mean(1, keepdims=True))
    return shape + delta.reshape(len(shape), -1) @ projection_matrix(basis, ridge).T
