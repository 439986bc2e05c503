"""The iris-scale reference arithmetic (cranio_export.face_fit.iris, used by benchmarks/iris_scale_eval.py):
NaN = not measured leaves the fit alone, the log-scale combination is precision-weighted, and the identity
rescale reproduces a uniformly scaled face the basis can represent."""
import numpy as np

from cranio_export.face_fit.iris import IRIS_MM, IRIS_SD_MM, combine_scale, rescale_identity
from cranio_export.face_fit.stand_in import build_stand_in


def test_nan_or_missing_iris_keeps_the_fit_scale_bitwise():
    s_fit = np.array([3.1, 2.7, 5.0])
    out = combine_scale(s_fit, 0.013, np.array([np.nan, 0.0, -1.0]), 0.03)
    assert np.array_equal(out, s_fit)


def test_combination_is_precision_weighted_in_log_scale():
    s_fit, sd_fit, sd_meas = np.array([4.0]), 0.02, 0.03
    iris_px = np.array([4.4 * IRIS_MM])  # the iris says 4.4 px/mm
    var_f, var_i = sd_fit ** 2, (IRIS_SD_MM / IRIS_MM) ** 2 + sd_meas ** 2
    w = var_f / (var_f + var_i)
    expected = np.exp((1 - w) * np.log(s_fit) + w * np.log(4.4))
    assert np.allclose(combine_scale(s_fit, sd_fit, iris_px, sd_meas), expected, rtol=1e-12)
    assert 4.0 < expected[0] < 4.4
    # a far better measurement than the fit wins almost entirely
    assert abs(combine_scale(s_fit, 0.5, iris_px, 0.0)[0] - 4.4) < 0.01


def test_rescale_identity_follows_the_scale_change():
    arrays = build_stand_in(num_shape=10, num_expression=2)
    mean, basis = arrays.mean.astype(np.float64), arrays.shape_basis.astype(np.float64)
    rng = np.random.default_rng(0)
    shape = rng.normal(size=(4, 10))
    same = rescale_identity(shape, np.full(4, 3.0), np.full(4, 3.0), mean, basis)
    assert np.allclose(same, shape)
    grown = rescale_identity(shape, np.full(4, 3.0), np.full(4, 3.0 / 1.05), mean, basis)  # 5 % bigger face
    face = lambda b: mean[None] + np.einsum("sk,kvd->svd", b, basis)  # noqa: E731
    radius = lambda x: np.sqrt(((x - x.mean(1, keepdims=True)) ** 2).sum(-1).mean(1))  # noqa: E731
    ratio = radius(face(grown)) / radius(face(shape))
    assert np.all(ratio > 1.0) and np.all(ratio < 1.06), ratio
